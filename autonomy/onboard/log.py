"""One structured line per event on stderr: `level=info event=ready uav=1 t=12.300 k=v ...`.

logfmt, because journald stores the line as it is and both people and `grep`/`awk` read it.
Values with spaces, quotes or `=` are quoted. The level threshold comes from the config.
"""

from __future__ import annotations

import sys
import threading
from enum import IntEnum
from typing import TextIO


class Level(IntEnum):
    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40

    @classmethod
    def parse(cls, text: str) -> "Level":
        return cls[text.strip().upper()]


def _value(v: object) -> str:
    if isinstance(v, float):
        text = f"{v:.3f}" if abs(v) < 1e9 else repr(v)
    else:
        text = str(v)
    if text == "" or any(c in text for c in ' ="\n\t'):
        text = '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return text


class EventLog:
    """Thread-safe: the service's threads share one."""

    def __init__(self, level: Level = Level.INFO, *, stream: TextIO | None = None,
                 **context: object) -> None:
        self.level = level
        self.stream = stream if stream is not None else sys.stderr
        self.context = context
        self._lock = threading.Lock()

    def log(self, level: Level, event: str, **fields: object) -> None:
        if level < self.level:
            return
        parts = [f"level={level.name.lower()}", f"event={_value(event)}"]
        parts += [f"{k}={_value(v)}" for k, v in {**self.context, **fields}.items()
                  if v is not None]
        line = " ".join(parts) + "\n"
        with self._lock:
            try:
                self.stream.write(line)
                self.stream.flush()
            except (OSError, ValueError):
                pass    # stderr gone (closed pipe): logging must never stop the service

    def debug(self, event: str, **fields: object) -> None:
        self.log(Level.DEBUG, event, **fields)

    def info(self, event: str, **fields: object) -> None:
        self.log(Level.INFO, event, **fields)

    def warning(self, event: str, **fields: object) -> None:
        self.log(Level.WARNING, event, **fields)

    def error(self, event: str, **fields: object) -> None:
        self.log(Level.ERROR, event, **fields)
