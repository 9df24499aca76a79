"""A one-line progress indicator on stderr for long batch runs (tqdm is not a dependency).

On a terminal the line is redrawn in place at most every 1 %; otherwise (a log file, CI) a
plain line is printed at every 10 % so logs stay short.
"""

from __future__ import annotations

import sys
from typing import TextIO


class Progress:
    def __init__(self, label: str, stream: TextIO | None = None, *, width: int = 30):
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._step = 1 if self.tty else 10    # percent between redraws
        self._shown = -1

    def __call__(self, fraction: float, detail: str = "") -> None:
        pct = int(max(0.0, min(1.0, fraction)) * 100)
        bucket = pct - pct % self._step
        if bucket <= self._shown:
            return
        self._shown = bucket
        if self.tty:
            filled = int(self.width * pct / 100)
            bar = "#" * filled + "." * (self.width - filled)
            self.stream.write(f"\r{self.label} [{bar}] {pct:3d}% {detail}\033[K")
            if pct >= 100:
                self.stream.write("\n")
        else:
            self.stream.write(f"{self.label}: {pct}% {detail}\n")
        self.stream.flush()

    def close(self) -> None:
        """End the line on a terminal if the run stopped before 100 %."""
        if self.tty and 0 <= self._shown < 100:
            self.stream.write("\n")
            self.stream.flush()
