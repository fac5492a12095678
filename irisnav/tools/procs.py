"""Start and stop irisnav processes on loopback (tests, benchmarks, `track --mode pipeline`)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def free_port() -> int:
    """An unused TCP port on 127.0.0.1 (bound and released; loopback only)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def spawn(args: Sequence[str], log_path: Path | None = None,
          env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """``python args...`` in its own process group, output to ``log_path`` (or inherited)."""
    out = open(log_path, "ab") if log_path else None  # noqa: SIM115 - handed to the child
    full_env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), **(env or {}))
    return subprocess.Popen([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT if out else None,
                            env=full_env, start_new_session=True)


def stop(procs: Sequence[subprocess.Popen[bytes]], grace_s: float = 5.0) -> list[int]:
    """SIGTERM the processes we started, SIGKILL those still alive after ``grace_s``; return codes."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(0.1, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes


def child_processes(ppid: int) -> dict[int, list[str]]:
    """The live (not zombie) children of process ``ppid``: pid -> command line, read from /proc."""
    out: dict[int, list[str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            args = [a.decode() for a in (d / "cmdline").read_bytes().split(b"\0")]
        except OSError:
            continue
        if int(fields[1]) == ppid and fields[0] != "Z":
            out[int(d.name)] = args
    return out


def wait_for_lines(path: Path, n: int, timeout_s: float, proc: subprocess.Popen[bytes] | None = None) -> int:
    """Wait until ``path`` has ``n`` lines (or ``proc`` exits, or time runs out); return the count."""
    deadline = time.monotonic() + timeout_s
    count = 0
    while time.monotonic() < deadline:
        count = sum(1 for _ in path.open()) if path.exists() else 0
        if count >= n or (proc is not None and proc.poll() is not None):
            break
        time.sleep(0.05)
    return count


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    with path.open() as f:
        return [json.loads(line) for line in f if line.strip()]
