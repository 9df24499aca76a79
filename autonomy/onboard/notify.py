"""systemd's sd_notify protocol (Type=notify, WatchdogSec=), without libsystemd.

Datagrams of `KEY=VALUE` lines to the AF_UNIX socket named by $NOTIFY_SOCKET (a path, or an
abstract name written with a leading '@'). Without NOTIFY_SOCKET every call is a no-op, so
the service runs the same under systemd, in SITL and in tests.

The watchdog is fed from progress, not from a timer: `Watchdog.feed_if_alive` sends WATCHDOG=1
only when every registered loop (the control loop and the planner) has reported progress
within the watchdog interval, so a stalled planner stops the pings and systemd restarts the
service.
"""

from __future__ import annotations

import os
import socket
import threading
from dataclasses import dataclass
from typing import Callable, Mapping


class Notifier:
    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self.sent = 0
        self.dropped = 0
        self._sock: socket.socket | None = None
        self._address: str | bytes | None = None
        if address:
            self._address = ("\0" + address[1:]) if address.startswith("@") else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            # Never wait on the manager: a full receive queue drops the message instead of
            # stalling the control loop (the next WATCHDOG/STATUS comes soon enough).
            self._sock.setblocking(False)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_usec = int(usec) if usec.isdigit() and int(usec) > 0 else None
        if pid.isdigit() and int(pid) != os.getpid():
            self.watchdog_usec = None      # the watchdog is meant for another process

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *lines: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(lines).encode("utf-8"), self._address)
        except OSError:
            self.dropped += 1   # systemd gone or its queue full: nothing useful to do about it
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> bool:
        return self.send("READY=1", f"STATUS={status}")

    def status(self, status: str) -> bool:
        return self.send(f"STATUS={status}")

    def stopping(self, status: str) -> bool:
        return self.send("STOPPING=1", f"STATUS={status}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


@dataclass
class _Beat:
    at_s: float


class Watchdog:
    """WATCHDOG=1 at half of WATCHDOG_USEC while every named loop shows progress.

    `beat(name)` is called by each loop when it completes an iteration; `feed_if_alive()` from
    the control loop. Times are monotonic wall seconds (systemd's watchdog is wall time)."""

    def __init__(self, notifier: Notifier, clock: Callable[[], float]) -> None:
        self.notifier = notifier
        self.clock = clock
        self.interval_s = (notifier.watchdog_usec / 1e6 / 2.0
                           if notifier.watchdog_usec else None)
        self._beats: dict[str, _Beat] = {}
        self._lock = threading.Lock()
        self._last_fed_s = -1e18
        self.fed = 0
        self.withheld = 0

    def beat(self, name: str) -> None:
        with self._lock:
            self._beats[name] = _Beat(self.clock())

    def stalled(self, limit_s: float) -> list[str]:
        now = self.clock()
        with self._lock:
            return [n for n, b in self._beats.items() if now - b.at_s > limit_s]

    def feed_if_alive(self) -> bool:
        if self.interval_s is None:
            return False
        now = self.clock()
        if now - self._last_fed_s < self.interval_s:
            return False
        if self.stalled(self.interval_s):
            self.withheld += 1
            return False
        self._last_fed_s = now
        self.fed += 1
        return self.notifier.watchdog()
