"""Helpers for fleet-bus tests: free loopback ports, peer processes, waiting."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parent.parent
SITL_CONFIG = REPO / "config" / "zenoh" / "sitl-peer.json5"
PEER_SCRIPT = Path(__file__).resolve().parent / "bus_peer.py"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def fleet_name() -> str:
    # A fresh fleet per test: even if two runs ever met on one port they would not mix.
    return "t" + uuid.uuid4().hex[:10]


def wait_for(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.02) -> float:
    """Seconds until predicate() held; raises AssertionError on timeout."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)
    return time.monotonic() - start


class Peer:
    """One bus_peer.py process (a stand-in UAV service)."""

    def __init__(self, fleet: str, uav_id: int, epoch: float, *, listen: int | None = None,
                 connect: int | None = None, visits: tuple[str, ...] = (),
                 exit_after_s: float | None = None, rate_hz: float | None = None):
        cmd = [sys.executable, str(PEER_SCRIPT), "--config", str(SITL_CONFIG), "--fleet", fleet,
               "--uav-id", str(uav_id), "--epoch", repr(epoch)]
        # An empty list overrides the file's defaults, so pass both, possibly empty.
        cmd += ["--listen", endpoint(listen)] if listen else ["--listen", "tcp/127.0.0.1:0"]
        if connect:
            cmd += ["--connect", endpoint(connect)]
        for v in visits:
            cmd += ["--visit", v]
        if exit_after_s is not None:
            cmd += ["--exit-after", str(exit_after_s)]
        if rate_hz is not None:
            cmd += ["--rate-hz", str(rate_hz)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True)
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line.strip())

    def wait_line(self, predicate: Callable[[str], bool], timeout_s: float) -> str:
        """The first stdout line (from now on) that satisfies predicate."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"peer printed no matching line in {timeout_s} s") from None
            if predicate(line):
                return line

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        self.wait_line(lambda line: line == "READY", timeout_s)

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
                self.proc.kill()
            except ProcessLookupError:
                pass
        self.proc.wait(timeout=10)
