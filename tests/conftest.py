"""Shared fixtures: loopback ports, process cleanup, small media files."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
cv2.setNumThreads(1)

from irisnav.tools.procs import free_port, stop  # noqa: E402

#: test modules that start process graphs, network namespaces or training, or track whole real sequences:
#: ``make test-fast`` (``-m "not slow"``) leaves them out
SLOW_MODULES = ("test_distributed_", "test_closed_loop_e2e", "test_recorder_e2e", "test_e2e_arm",
                "test_detect_training", "test_real_eval", "test_redteam_deploy", "test_e2e_foundation")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.name.startswith(SLOW_MODULES):
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Processes a test starts; every one still running is stopped (by PID) afterwards."""
    started: list[subprocess.Popen[bytes]] = []
    yield started
    stop(started, grace_s=5.0)


def write_numbered_video(path: Path, n: int, size: tuple[int, int] = (320, 240), fps: float = 30.0) -> Path:
    """A small MJPG video whose frame i shows the number i (for order checks)."""
    w, h = size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened(), "cannot write test video"
    for i in range(n):
        img = np.full((h, w, 3), 40, np.uint8)
        cv2.putText(img, str(i), (20, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 2.0, (255, 255, 255), 3)
        vw.write(img)
    vw.release()
    return path


@pytest.fixture
def numbered_video(tmp_path: Path) -> Path:
    return write_numbered_video(tmp_path / "numbered.avi", 40)
