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
                 exit_after_s: float | None = None, rate_hz: float | None = None,
                 config: Path = SITL_CONFIG):
        cmd = [sys.executable, str(PEER_SCRIPT), "--config", str(config), "--fleet", fleet,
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


class PartitionProxy:
    """A TCP relay 127.0.0.1:port -> 127.0.0.1:upstream that can cut the network between
    the two sides without root: while cut it forwards nothing and accepts no new links, but
    keeps the old sockets open (a radio partition, not a reset: only the lease can tell)."""

    def __init__(self, upstream_port: int):
        self.upstream_port = upstream_port
        self._server = socket.socket()
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind(("127.0.0.1", 0))
        self._server.listen()
        self._server.settimeout(0.05)
        self.port = self._server.getsockname()[1]
        self._cut = threading.Event()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._links: list[tuple[socket.socket, socket.socket]] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._server.accept()
            except (TimeoutError, OSError):
                continue
            if self._cut.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port), 2.0)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._links.append((client, upstream))
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        src.settimeout(0.05)
        while not self._closed.is_set():
            if self._cut.is_set():
                time.sleep(0.02)   # hold the bytes back: nothing crosses while cut
                continue
            try:
                data = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            try:
                dst.sendall(data)
            except OSError:
                break
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass

    def cut(self) -> None:
        self._cut.set()

    def heal(self) -> None:
        """Forward again; the links that were cut are dropped (their peers gave up on them
        when the lease ran out) and new ones are accepted."""
        with self._lock:
            stale, self._links = self._links, []
        for pair in stale:
            for s in pair:
                try:
                    s.close()
                except OSError:
                    pass
        self._cut.clear()

    def close(self) -> None:
        self._closed.set()
        self.heal()
        self._server.close()
