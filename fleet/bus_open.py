"""Opening a zenoh session without hanging the process (docs/onboard.md, "Waiting states").

`zenoh.open` blocks inside zenoh's Rust core: a client whose router is unreachable, refuses
its TLS certificate or its password retries there for ever (`connect/timeout_ms: -1`), and a
Python signal handler cannot run while the main thread is in that call. So the open runs in a
daemon thread and the caller's thread waits on it together with its stop flag:

- on stop the wait gives up at once (`OpenStopped`); the thread is left in zenoh, which cannot
  be interrupted, and the process exits without joining it (a daemon thread). Should the
  session open after all, the thread closes it itself;
- while it waits, `on_wait(BusWait)` is called at growing intervals (the first after
  `FIRST_REPORT_S`) with what it is waiting for and why: zenoh tells the reason of a refused
  link only in its own debug log, so `probe` tries each connect endpoint itself (TCP connect,
  TLS handshake with the configured CA and certificate) and says what it found.

A peer's `zenoh.open` returns at once even when none of its connect endpoints answers (zenoh
retries in the background): with connect endpoints configured, the session counts as open
only once it has a peer or a router, so a service is never ready on a bus nobody hears.
"""

from __future__ import annotations

import json
import socket
import ssl
import threading
import time
from dataclasses import dataclass
from typing import Callable

import zenoh

FIRST_REPORT_S = 3.0     # the first "waiting" report (well within systemd's view of a start)
MAX_REPORT_S = 60.0      # reports back off to one a minute
PROBE_TIMEOUT_S = 1.0    # per endpoint and step; the probe runs off the waiting thread
MAX_PROBED = 3           # endpoints probed per report


class OpenStopped(Exception):
    """The stop flag was set while the session was opening."""


@dataclass(frozen=True)
class BusWait:
    """One report of a wait: the endpoint tried (the first, when several), since when, why."""

    endpoint: str
    waited_s: float
    reason: str
    attempt: int


def _get(config: zenoh.Config, key: str):
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError, TypeError):
        return None


def connect_endpoints(config: zenoh.Config) -> list[str]:
    endpoints = _get(config, "connect/endpoints")
    if isinstance(endpoints, dict):      # per-mode lists: {router: [...], peer: [...], ...}
        endpoints = endpoints.get(_get(config, "mode") or "peer", [])
    return [str(e) for e in endpoints or []]


def _host_port(endpoint: str) -> tuple[str, str, int] | None:
    proto, _, rest = endpoint.partition("/")
    address = rest.split("#")[0].split("?")[0]
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        return None
    return proto, host, int(port)


def _tls_context(config: zenoh.Config) -> ssl.SSLContext:
    tls = "transport/link/tls/"
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ca = _get(config, tls + "root_ca_certificate")
    if ca:
        context.load_verify_locations(cafile=ca)
    else:
        context.load_default_certs()
    context.check_hostname = bool(_get(config, tls + "verify_name_on_connect"))
    if _get(config, tls + "enable_mtls"):
        cert, key = (_get(config, tls + "connect_certificate"),
                     _get(config, tls + "connect_private_key"))
        if cert and key:
            context.load_cert_chain(cert, key)
    return context


def probe(config: zenoh.Config, endpoint: str) -> str:
    """What happens at `endpoint` when this host dials it, in a few words. Bounded by a few
    PROBE_TIMEOUT_S. The router may log the probe as a connection that sent no zenoh
    handshake."""
    parsed = _host_port(endpoint)
    if parsed is None or parsed[0] not in ("tcp", "tls"):
        return f"no answer from {endpoint} yet (not probed: {endpoint.partition('/')[0]})"
    proto, host, port = parsed
    try:
        raw = socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S)
    except ConnectionRefusedError:
        return "connection refused: nothing listens there"
    except socket.timeout:
        return f"no answer within {PROBE_TIMEOUT_S:.0f} s (host down or filtered)"
    except OSError as exc:
        return f"cannot connect: {exc.strerror or exc}"
    with raw:
        if proto == "tcp":
            return "TCP connects, but zenoh opened no session there (not a zenoh " \
                   "router/peer, or it refused this host's mode or credentials)"
        try:
            context = _tls_context(config)
        except (OSError, ssl.SSLError) as exc:
            return f"cannot load this host's TLS files: {exc}"
        try:
            with context.wrap_socket(raw, server_hostname=host) as tls:
                # TLS 1.3: a refused client certificate shows only at the first read.
                tls.settimeout(PROBE_TIMEOUT_S)
                try:
                    tls.recv(1)
                except socket.timeout:
                    pass
        except ssl.SSLCertVerificationError as exc:
            return f"TLS handshake failed: the router's certificate is not trusted " \
                   f"({exc.verify_message}): certificate from another CA, or wrong root_ca_certificate"
        except ssl.SSLError as exc:
            return f"TLS handshake refused by the other end ({exc.reason or exc}): " \
                   f"this host's certificate is not from the fleet CA, or none was shown"
        except (OSError, socket.timeout) as exc:
            return f"TLS handshake did not complete: {exc}"
    if _get(config, "transport/auth/usrpwd/user"):
        return "TLS handshake ok, but zenoh opened no session: user/password refused " \
               "(or not allowed by the router)"
    return "TLS handshake ok, but zenoh opened no session there"


def _reason(config: zenoh.Config, endpoints: list[str]) -> str:
    if not endpoints:
        return "zenoh.open has not returned"
    found = [f"{e}: {probe(config, e)}" for e in endpoints[:MAX_PROBED]]
    return "; ".join(found)


class _Background:
    """`work()` in a daemon thread; its result or exception is picked up by `poll`."""

    def __init__(self, name: str, work: Callable[[], object],
                 abandoned: Callable[[object], None] = lambda _: None) -> None:
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._abandoned = False
        self._result: object = None
        self._error: BaseException | None = None
        self._on_abandoned = abandoned
        self._work = work
        threading.Thread(target=self._run, name=name, daemon=True).start()

    def _run(self) -> None:
        try:
            result = self._work()
        except Exception as exc:  # noqa: BLE001 - handed to the waiting thread as it is
            with self._lock:
                self._error = exc
            self._done.set()
            return
        with self._lock:
            self._result = result
            late = self._abandoned
        if late:
            self._on_abandoned(result)
        self._done.set()

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)

    def result(self) -> object:
        if self._error is not None:
            raise self._error
        return self._result

    def abandon(self) -> None:
        with self._lock:
            self._abandoned = True
            done = self._done.is_set() and self._error is None
        if done:
            self._on_abandoned(self._result)


def _close_quietly(session: object) -> None:
    try:
        session.close()
    except zenoh.ZError:
        pass   # closing a session nobody uses: nothing to report


def open_session(config: zenoh.Config, *, stop: threading.Event,
                 on_wait: Callable[[BusWait], None] = lambda _: None,
                 tick: Callable[[], None] = lambda: None,
                 need_neighbour: bool | None = None,
                 wall_s: Callable[[], float] = time.monotonic) -> zenoh.Session:
    """A zenoh session from `config`, waited for with `stop` (raises OpenStopped). zenoh's
    own errors (a port taken, a bad file) raise zenoh.ZError as `zenoh.open` does. `tick`
    is called every 0.2 s of the wait (a watchdog). `need_neighbour`: wait until the session
    has a peer or router (default: when connect endpoints are configured)."""
    endpoints = connect_endpoints(config)
    if need_neighbour is None:
        need_neighbour = bool(endpoints)
    began = wall_s()
    next_report, period, attempt = began + FIRST_REPORT_S, FIRST_REPORT_S, 0
    opening = _Background("zenoh-open", lambda: zenoh.open(config), _close_quietly)
    session: zenoh.Session | None = None
    diagnosis: _Background | None = None
    while True:
        if stop.is_set():
            opening.abandon()
            if session is not None:
                _close_quietly(session)
            raise OpenStopped()
        if session is None and opening.wait(0.0):
            session = opening.result()
        if session is not None and (not need_neighbour or _has_neighbour(session)):
            return session
        tick()
        now = wall_s()
        if diagnosis is None and now >= next_report:
            # The probe's sockets have timeouts, but run it off this thread all the same:
            # this thread must see the stop flag within a fraction of a second.
            diagnosis = _Background("zenoh-probe", lambda: _reason(config, endpoints))
        if diagnosis is not None and diagnosis.wait(0.0):
            attempt += 1
            try:
                reason = str(diagnosis.result())
            except Exception as exc:  # noqa: BLE001 - a failed diagnosis is still a report
                reason = f"could not probe: {type(exc).__name__}: {exc}"
            if session is not None:
                reason = "session open, no peer or router connected yet; " + reason
            on_wait(BusWait(endpoints[0] if endpoints else "-", wall_s() - began, reason,
                            attempt))
            diagnosis = None
            period = min(period * 2.0, MAX_REPORT_S)
            next_report = wall_s() + period
        stop.wait(0.2)


def _has_neighbour(session: zenoh.Session) -> bool:
    info = session.info
    return any(True for _ in info.routers_zid()) or any(True for _ in info.peers_zid())
