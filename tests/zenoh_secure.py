"""Helpers for the zenoh security tests: the shipped deploy/zenoh/ files rendered with a
test PKI and loopback endpoints, plain sessions that can put anything, routers and peer
processes on tls/ endpoints."""

from __future__ import annotations

import json
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from busnet import PEER_SCRIPT, REPO, free_port

DEPLOY_ZENOH = REPO / "deploy" / "zenoh"
# Where the shipped files expect their credentials (systemd LoadCredential= or /etc).
_CREDENTIAL_DIR = re.compile(r'(/run/credentials/[^/"]+/zenoh-|/etc/sunpatrol/zenoh/)')
_USRPWD = re.compile(r'user: "[^"]*", password: "[^"]*"')


def tls_endpoint(port: int | None = None) -> str:
    return f"tls/127.0.0.1:{port if port is not None else free_port()}"


def render(name: str, host_dir: Path, out: Path, *, user: str | None = None,
           password: str | None = None) -> Path:
    """deploy/zenoh/<name> with its credential paths pointing into `host_dir` (a
    make-certs.sh host directory: ca.pem, host.pem, host.key, users.txt) and, for the
    user/password client, these credentials."""
    text = _CREDENTIAL_DIR.sub(lambda _: f"{host_dir}/", (DEPLOY_ZENOH / name).read_text())
    if user is not None:
        text, n = _USRPWD.subn(f"user: {json.dumps(user)}, password: {json.dumps(password)}",
                               text)
        assert n == 1, f"{name} has no user/password line"
    out.write_text(text)
    return out


def raw_session(config_file: Path, *, listen: tuple[str, ...] = (),
                connect: tuple[str, ...] = (),
                overrides: dict[str, object] | None = None) -> zenoh.Session:
    """A plain zenoh session (not a FleetBus) from a config file, so a test can put any key
    and see what zenoh itself delivers, before the bus's own checks. `overrides`: config
    paths (`connect/timeout_ms`) to values."""
    config = zenoh.Config.from_file(str(config_file))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for path, value in (overrides or {}).items():
        config.insert_json5(path, json.dumps(value))
    return zenoh.open(config)


class Collector:
    """Every sample (key, payload) from another session that a subscriber on `key_expr` of
    `session` received (its own session's puts are delivered locally, past any ACL)."""

    def __init__(self, session: zenoh.Session, key_expr: str):
        self._lock = threading.Lock()
        self._samples: list[tuple[str, bytes]] = []
        self._subscriber = session.declare_subscriber(
            key_expr, self._add, allowed_origin=zenoh.Locality.REMOTE)

    def _add(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> set[str]:
        with self._lock:
            return {key for key, _ in self._samples}


class Process:
    """A child process that prints READY when it is up (a stand-in UAV), or that logs
    `ready_in_stderr` when it is (`sunpatrol router`: event=ready)."""

    def __init__(self, argv: list[str], ready_in_stderr: str | None = None):
        self._ready_in_stderr = ready_in_stderr
        # stderr to a file: zenoh logs every refused link, which could fill a pipe.
        self._stderr = tempfile.TemporaryFile("w+")
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._stderr,
                                     text=True)
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line.strip())

    def wait_ready(self, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self._ready_in_stderr is not None:
            if self._ready_in_stderr in self.stderr(tail=None):
                return
            if time.monotonic() > deadline or self.proc.poll() is not None:
                text = self.stderr()
                self.stop()
                raise AssertionError(f"{self.proc.args} not ready: {text}")
            time.sleep(0.05)
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.stop()
                raise AssertionError(f"{self.proc.args[1]} not ready: {self.stderr()}") from None
            if line == "READY":
                return

    def stderr(self, tail: int | None = 2000) -> str:
        if self._stderr.closed:
            return ""
        self._stderr.seek(0)
        text = self._stderr.read()
        return text[-tail:] if tail else text

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()


def router(config_file: Path, listen: str) -> Process:
    """`sunpatrol router --config config_file --listen listen` (fleet/router.py), ready once
    it logged event=ready. Its stderr has the logfmt lines (login_refused, tls_refused)."""
    p = Process([sys.executable, "-m", "fleet.cli", "router", "--config", str(config_file),
                 "--listen", listen], ready_in_stderr="event=ready")
    p.wait_ready()
    return p


def uav_peer(config_file: Path, fleet: str, uav_id: int, epoch: float, *,
             listen: tuple[str, ...] = (), connect: tuple[str, ...] = (),
             visits: tuple[str, ...] = ()) -> Process:
    """tests/bus_peer.py as UAV `uav_id`: a FleetBus publishing state, claim and visits."""
    argv = [sys.executable, str(PEER_SCRIPT), "--config", str(config_file), "--fleet", fleet,
            "--uav-id", str(uav_id), "--epoch", repr(epoch)]
    for ep in listen:
        argv += ["--listen", ep]
    for ep in connect:
        argv += ["--connect", ep]
    for v in visits:
        argv += ["--visit", v]
    p = Process(argv)
    p.wait_ready()
    return p
