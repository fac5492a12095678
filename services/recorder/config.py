"""Recorder settings (defaults < TOML ``[recorder]`` < flags)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import msgspec

from services.common.anatomy import STANDOFF_MM
from services.common.errors import BadInput
from services.common.settings import check_numbers


class RecorderConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    #: Rerun recording to write ("" = none)
    rrd: str = ""
    #: end the .rrd with Rerun's footer (a manifest of every chunk, for random access). Off by default: the SDK
    #: keeps that manifest in memory until the file is closed, ~2 KB per chunk, about 30 MB a minute at 60
    #: frames/s, without bound over a long operation. The file without it is the same recording, read by the viewer
    #: and ``rerun rrd``; ``irisnav log repair FILE.rrd`` writes an indexed copy afterwards.
    rrd_footer: bool = False
    #: replayable log of every message's exact bytes ("" = none)
    mcap: str = ""
    #: > 0: start a Rerun gRPC server (the Rerun CLI, no window) on this port and stream to it
    serve_port: int = 0
    #: address that server binds; loopback unless you choose otherwise
    serve_bind: str = "127.0.0.1"
    #: memory the server keeps for late-joining viewers
    serve_memory_limit: str = "512MiB"
    #: stream to a viewer that is already running, e.g. rerun+http://127.0.0.1:9876/proxy ("" = none)
    viewer_url: str = ""
    #: log every Nth frame (by seq) to Rerun; the MCAP log always gets every frame
    image_every: int = 1
    jpeg_quality: int = 75
    #: bound (MiB) on received messages waiting for the MCAP writer; beyond it messages are dropped and counted
    queue_mib: int = 1024
    #: bound on non-frame messages waiting for Rerun
    rerun_queue: int = 4096
    #: seconds between explicit flushes of the MCAP log and the Rerun sinks (about what a SIGKILL can lose)
    flush_period_s: float = 0.5
    #: the stand-off distance drawn on the gaze axis (where the arm puts the camera), mm
    standoff_mm: float = STANDOFF_MM
    #: length of the drawn gaze arrow, mm
    gaze_arrow_mm: float = 25.0
    #: where the Rerun CLI server keeps its config and data (analytics off); "" = $XDG_CACHE_HOME/irisnav/rerun
    rerun_home: str = ""

    def validate(self) -> None:
        if not (self.rrd or self.mcap or self.serve_port or self.viewer_url):
            raise ValueError("nothing to record to: give rrd, mcap, serve_port or viewer_url")
        if self.rrd and self.mcap and self.rrd == self.mcap:
            raise ValueError(f"rrd and mcap are the same file {self.rrd!r}")
        if not 0 <= self.serve_port <= 65535:
            raise ValueError(f"serve_port {self.serve_port} must be in 0..65535")
        if self.viewer_url and not self.viewer_url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(f"viewer_url {self.viewer_url!r} must start with rerun://, rerun+http:// or "
                             "rerun+https://")
        if self.image_every < 1:
            raise ValueError(f"image_every {self.image_every} must be >= 1")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality {self.jpeg_quality} must be in 1..100")
        check_numbers(self, ("queue_mib", "rerun_queue"), lambda v: v >= 1, "{name} {value} must be >= 1")
        check_numbers(self, ("flush_period_s", "standoff_mm", "gaze_arrow_mm"), lambda v: v > 0,
                      "{name} {value} must be > 0")


def keep_aside(path: str | Path, now_s: float | None = None) -> Path | None:
    """Never overwrite a log: an existing ``NAME.EXT`` is renamed ``NAME.<local time>[.<n>].EXT`` first (a
    restarted recorder keeps the record of the run before it); returns the new name, or None if there was none.
    The rename is a hard link that fails if the name is taken, then the old name is removed."""
    p = Path(path)
    if not p.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(p.stat().st_mtime if now_s is None else now_s))
    for n in range(1000):
        dest = p.with_name(f"{p.stem}.{stamp}{'' if n == 0 else f'.{n}'}{p.suffix}")
        try:
            os.link(p, dest)
        except FileExistsError:
            continue
        except OSError as exc:
            raise BadInput(f"cannot keep the existing log {p} (renaming it to {dest}): {exc.strerror}") from None
        p.unlink()
        return dest
    raise BadInput(f"cannot keep the existing log {p}: too many logs named {p.stem}.{stamp}.*")


def check_writable(path: str, what: str) -> Path:
    """``path`` as an output file: its folder exists and is writable (BadInput naming it otherwise)."""
    p = Path(path)
    if p.is_dir():
        raise BadInput(f"{what} {p} is a directory")
    if not p.parent.is_dir():
        raise BadInput(f"{what} {p}: folder {p.parent} does not exist")
    if not os.access(p.parent, os.W_OK):
        raise BadInput(f"{what} {p}: folder {p.parent} is not writable")
    return p
