"""A small progress bar on stderr (a redrawn line on a terminal, a line per 10 % otherwise)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int | None, label: str, stream: TextIO | None = None) -> None:
        self.total = total if total and total > 0 else None
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.n = 0
        self.t0 = time.monotonic()
        self._last_decile = -1

    def update(self, n: int = 1) -> None:
        self.n += n
        rate = self.n / max(1e-9, time.monotonic() - self.t0)
        if self.total:
            frac = min(1.0, self.n / self.total)
            if self.tty:
                bar = "#" * int(frac * 30)
                self.stream.write(f"\r{self.label} [{bar:<30}] {self.n}/{self.total} {rate:5.1f}/s")
                self.stream.flush()
            elif int(frac * 10) > self._last_decile:
                self._last_decile = int(frac * 10)
                self.stream.write(f"{self.label}: {self.n}/{self.total} ({frac:.0%}, {rate:.1f}/s)\n")
        elif self.tty:
            self.stream.write(f"\r{self.label}: {self.n} ({rate:5.1f}/s)")
            self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
        dt = time.monotonic() - self.t0
        self.stream.write(f"{self.label}: {self.n} done in {dt:.1f} s\n")
        self.stream.flush()
