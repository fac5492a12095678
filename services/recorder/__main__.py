"""recorder: tap every message of the cell (irisnav/<cell>/**); write their exact bytes to a
replayable MCAP log and draw them in Rerun (an .rrd file, a live loopback-bound server, or a
running viewer). ``python -m services.recorder --rrd run.rrd --mcap run.mcap [--serve [PORT]]``

Watch a live run: start the recorder with ``--serve 9876``, then ``rerun --connect
rerun+http://127.0.0.1:9876/proxy``. Open a recording: ``rerun run.rrd``. Replay a log:
``irisnav replay run.mcap``."""

from __future__ import annotations

import argparse
import logging
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import rerun as rr

from services.common.errors import BadInput
from services.common.run import open_service, service_main
from services.common.stage import stage_parser, stage_settings
from services.recorder.config import RecorderConfig, check_writable, keep_aside
from services.recorder.mcaplog import LogFileError, McapLog
from services.recorder.recorder import Recorder
from services.recorder.rerun_tool import start_server, stop_server
from services.recorder.viewer import close_recording, open_recording

log = logging.getLogger("irisnav.recorder")

DEFAULT_PORT = 9876
FLAGS = ("rrd", "mcap", "serve_port", "serve_bind", "viewer_url", "image_every", "jpeg_quality", "queue_mib")


def build_parser() -> argparse.ArgumentParser:
    p = stage_parser("python -m services.recorder", __doc__)
    p.add_argument("--rrd", metavar="FILE.rrd", help="write a Rerun recording")
    p.add_argument("--mcap", metavar="FILE.mcap", help="write the replayable log (every message's exact bytes)")
    p.add_argument("--serve", dest="serve_port", type=int, nargs="?", const=DEFAULT_PORT, metavar="PORT",
                   help=f"serve the recording live on a Rerun gRPC server (default port {DEFAULT_PORT})")
    p.add_argument("--serve-bind", dest="serve_bind", metavar="ADDR",
                   help="address the live server binds (default 127.0.0.1: this machine only)")
    p.add_argument("--viewer", dest="viewer_url", metavar="URL",
                   help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--image-every", dest="image_every", type=int, metavar="N",
                   help="draw every Nth frame in Rerun (the MCAP log keeps all)")
    p.add_argument("--jpeg-quality", dest="jpeg_quality", type=int, help="JPEG quality of frames in Rerun")
    p.add_argument("--queue-mib", dest="queue_mib", type=int, help="bound on messages waiting for the MCAP writer")
    return p


@dataclass
class Outputs:
    mcap: McapLog | None
    rec: rr.RecordingStream | None


@contextmanager
def open_outputs(cfg: RecorderConfig) -> Iterator[Outputs]:
    """Open every output before the first message (a bad path fails at once, naming it)."""
    server: subprocess.Popen[bytes] | None = None
    mcap: McapLog | None = None
    rec: rr.RecordingStream | None = None
    try:
        for path in (cfg.mcap, cfg.rrd):
            kept = keep_aside(check_writable(path, "log file")) if path else None
            if kept is not None:
                log.warning("%s exists: kept as %s (a log is never overwritten)", path, kept)
        if cfg.mcap:
            try:
                mcap = McapLog(check_writable(cfg.mcap, "mcap file"))
            except LogFileError as exc:
                raise BadInput(str(exc)) from None
        if cfg.serve_port:
            server = start_server(cfg)
        rec = open_recording(cfg, server)
        yield Outputs(mcap, rec)
    finally:
        if mcap is not None:
            mcap.close()
        if rec is not None:
            close_recording(rec)
        if server is not None:
            stop_server(server)


#: exit status when the recording failed (systemd and ``irisnav up`` restart the recorder)
EXIT_FAILED = 3


def body(args: argparse.Namespace) -> int:
    cfg = stage_settings(RecorderConfig, args, "recorder", {k: getattr(args, k) for k in FLAGS})
    with open_outputs(cfg) as out, open_service("recorder", args) as svc:
        ok = Recorder(cfg, svc.keys, out.mcap, out.rec).run(svc)
    return 0 if ok else EXIT_FAILED


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("recorder", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
