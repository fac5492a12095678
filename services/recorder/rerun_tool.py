"""The Rerun CLI as a child process: the loopback-bound live server, and recording repair.

``rr.serve_grpc`` binds 0.0.0.0, so the live server is the CLI's own (``rerun --serve-grpc --bind
127.0.0.1``), with no window; viewers connect to it with ``rerun --connect
rerun+http://127.0.0.1:PORT/proxy``. The CLI turns analytics on at its first run and keeps its
state in the user's folders: every child gets XDG folders of its own with analytics switched off
before it starts (the server: ``rerun_home``, by default ``$XDG_CACHE_HOME/irisnav/rerun``; a repair:
a temporary folder).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import tempfile
import time
import urllib.parse
import uuid
from pathlib import Path

import rerun_cli

from services.common.errors import BadInput
from services.recorder.config import RecorderConfig

log = logging.getLogger("irisnav.recorder")

SERVER_START_TIMEOUT_S = 15.0


def user_cache_dir() -> Path:
    """irisnav's folder in the user's cache: ``$XDG_CACHE_HOME/irisnav``, by default ``~/.cache/irisnav``."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "irisnav"


def rerun_home(setting: str = "") -> Path:
    """Where Rerun CLI children keep their state: ``setting`` or ``$XDG_CACHE_HOME/irisnav/rerun``."""
    return Path(setting) if setting else user_cache_dir() / "rerun"


def cli_env(home: Path) -> dict[str, str]:
    """The environment of a Rerun CLI child: its config, data and cache folders inside ``home``."""
    return dict(os.environ, XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data"),
                XDG_CACHE_HOME=str(home / "cache"))


def disable_analytics(home: Path) -> Path:
    """Write the CLI's analytics config (rerun 0.41 format) with analytics off, before its first run
    (``rerun analytics disable`` would itself be a first run: a welcome banner and a queued event)."""
    path = home / "config" / "rerun" / "analytics.json"
    try:
        current = json.loads(path.read_text())
    except (OSError, ValueError):
        current = {}
    if current.get("analytics_enabled") is False:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({
        "analytics_enabled": False,
        "analytics_id": current.get("analytics_id") or uuid.uuid4().hex,
        "metadata": {},
        "config_file_path": str(path),
        "data_dir_path": str(home / "data" / "rerun" / "analytics"),
    }))
    return path


def cli_path() -> Path:
    return Path(rerun_cli.__file__).resolve().parent / "rerun"


def _listening(bind: str, port: int) -> bool:
    """Does something accept TCP connections on ``bind``:``port`` (any address: try loopback)?"""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def start_server(cfg: RecorderConfig) -> subprocess.Popen[bytes]:
    """``rerun --serve-grpc --bind <serve_bind> --port <serve_port>``, once it accepts connections."""
    home = rerun_home(cfg.rerun_home)
    disable_analytics(home)
    home.mkdir(parents=True, exist_ok=True)
    if _listening(cfg.serve_bind, cfg.serve_port):
        raise BadInput(f"port {cfg.serve_port} on {cfg.serve_bind} is already in use; choose another --serve PORT")
    server_log = home / "rerun-server.log"
    argv = [str(cli_path()), "--serve-grpc", "--bind", cfg.serve_bind, "--port", str(cfg.serve_port),
            "--server-memory-limit", cfg.serve_memory_limit]
    with open(server_log, "ab") as out:
        proc = subprocess.Popen(argv, env=cli_env(home), stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while not _listening(cfg.serve_bind, cfg.serve_port):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_server(proc)
            raise BadInput(f"the Rerun server did not start on {cfg.serve_bind}:{cfg.serve_port} "
                           f"(see {server_log})")
        time.sleep(0.05)
    log.info("Rerun server on %s:%d; watch with: rerun --connect %s", cfg.serve_bind, cfg.serve_port,
             server_url(cfg))
    return proc


def check_viewer(url: str) -> None:
    """A viewer (or server) must already listen at ``url``; otherwise say so now, not after a timeout."""
    where = urllib.parse.urlsplit(url)
    port = where.port or (443 if where.scheme == "rerun+https" else 9876)
    if not _listening(where.hostname or "127.0.0.1", port):
        raise BadInput(f"no Rerun viewer is listening at {url}; start one first (`rerun`), or use --serve")


def server_url(cfg: RecorderConfig) -> str:
    host = "127.0.0.1" if cfg.serve_bind in ("0.0.0.0", "::") else cfg.serve_bind
    return f"rerun+http://{host}:{cfg.serve_port}/proxy"


def repair_rrd(src: Path, dst: Path, home: Path | None = None) -> None:
    """Rewrite a recording a killed recorder left (no footer, maybe a cut-off last message) as a
    complete one. The viewer and ``rerun rrd`` read such a file as it is; ``rerun.chunk.RrdReader``
    refuses a cut-off message, hence ``rerun rrd merge``, whose decoder stops at it. The CLI child
    keeps its state in ``home``, by default a temporary folder removed afterwards (it writes nothing else)."""
    if home is None:
        with tempfile.TemporaryDirectory(prefix="irisnav-rerun-") as tmp:
            return repair_rrd(src, dst, Path(tmp))
    disable_analytics(home)
    r = subprocess.run([str(cli_path()), "rrd", "merge", str(src), "-o", str(dst)], env=cli_env(home),
                       capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=600)
    if r.returncode != 0:
        why = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit status {r.returncode}"
        raise BadInput(f"cannot repair {src}: {why}")


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
