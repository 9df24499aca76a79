"""`sunpatrol router`: the fleet's zenoh router, from zenoh-python's router mode (the same
core as `zenohd`, which is neither on PyPI nor in Debian). docs/deploy.md, section 3.

    with open_session(config) as session:  READY=1 ... SIGTERM ... STOPPING=1

A systemd service as systemd's own example: signal handlers only set a flag, READY=1 once
the router's session is open (its listeners bound), STATUS= lines, a no-op notifier without
NOTIFY_SOCKET.

zenoh logs only through its Rust `tracing` output to stdout, in its own format. The router
routes that stdout (fd 1) into a pipe read by a thread, which logs zenoh's warnings and
errors as logfmt lines on stderr, and turns the two kinds of refusal zenoh reports into
warnings of their own: `login_refused` (usrpwd; zenoh logs it at debug level without the
address, which is taken from zenoh's "Accepted TLS connection" line of the same accept task)
and `tls_refused` (zenoh logs no peer address for a failed handshake).
"""

from __future__ import annotations

import json
import os
import re
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import zenoh

from autonomy.errors import UserError
from autonomy.onboard.lifecycle import stop_on_signals
from autonomy.onboard.log import EventLog, Level
from autonomy.onboard.notify import Notifier
from fleet.bus_open import BusWait, OpenStopped, open_session

# zenoh's filter (RUST_LOG syntax) unless RUST_LOG is set: warnings, plus the two debug
# targets that name accepted TLS links and refused user/password logins.
ZENOH_LOG_FILTER = ("warn,zenoh_link_tls::unicast=debug,"
                    "zenoh_transport::unicast::establishment::accept=debug")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:(?P<span>\S+)\s+)?"
                   r"ThreadId\(\d+\)\s+(?P<target>[\w:]+):\s(?P<text>.*)$")
_ACCEPTED = re.compile(r"Accepted TLS connection on (?P<local>\S+): (?P<peer>\S+?)\.?"
                       r"\s+Common Name: (?P<cn>.*?)\.?$")
_SOURCE = re.compile(r" at /\S+\.rs:\d+\.?$")
# zenoh appends this to every TLS accept failure: it is not the cause of a refused handshake.
_HINT = " Hint: increase the system open file limit."


@dataclass(frozen=True)
class RouterConfig:
    zenoh_config_file: Path
    listen: tuple[str, ...] | None = None
    log_level: str = "info"


def zenoh_config(config: RouterConfig) -> zenoh.Config:
    path = config.zenoh_config_file
    if not path.is_file():
        raise UserError(f"{path}: zenoh config file not found")
    try:
        zconfig = zenoh.Config.from_file(str(path))
        if config.listen is not None:
            zconfig.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
        mode = json.loads(zconfig.get_json("mode"))
    except zenoh.ZError as exc:
        raise UserError(f"{path}: not a valid zenoh configuration: "
                        f"{_SOURCE.sub('', str(exc))}") from None
    if mode != "router":
        raise UserError(f"{path}: mode must be \"router\" for sunpatrol router, got {mode!r}")
    return zconfig


class ZenohLogRelay:
    """zenoh's log lines (fd 1) -> logfmt events on `log`. Started once, before zenoh logs."""

    def __init__(self, log: EventLog) -> None:
        self.log = log
        self._peers: dict[str, tuple[str, str]] = {}   # accept task -> (peer address, CN)
        read_fd, write_fd = os.pipe()
        sys.stdout.flush()
        os.dup2(write_fd, 1)
        os.close(write_fd)
        self._thread = threading.Thread(target=self._read, args=(read_fd,), name="zenoh-log",
                                        daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(ZENOH_LOG_FILTER)

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "r", errors="replace") as stream:
            for line in stream:
                self.line(_ANSI.sub("", line.rstrip("\n")))

    def line(self, raw: str) -> None:
        m = _LINE.match(raw)
        if m is None:
            if raw.strip():
                self.log.info("zenoh", text=raw[:500])
            return
        level, span, target = m["level"], m["span"] or "-", m["target"]
        text = _SOURCE.sub("", m["text"]).replace(_HINT, "").strip()
        accepted = _ACCEPTED.search(text)
        if accepted is not None:
            self._peers[span] = (accepted["peer"], accepted["cn"])
            self.log.info("link_accepted", peer=accepted["peer"], common_name=accepted["cn"])
        elif "UsrPwd" in text and "Invalid" in text:
            peer, _ = self._peers.get(span, ("-", "-"))
            self.log.warning("login_refused", peer=peer, reason=text.rsplit(". ", 1)[-1]
                             .rstrip(".").strip() or text)
        elif target.startswith("zenoh_link_tls") and level in ("WARN", "ERROR"):
            # zenoh gives no address for a failed handshake: peer unknown.
            self.log.warning("tls_refused", peer="-", reason=text)
        elif level in ("WARN", "ERROR"):
            self.log.log(Level.WARNING if level == "WARN" else Level.ERROR, "zenoh",
                         target=target, text=text[:500])


def _listeners(session: zenoh.Session, zconfig: zenoh.Config) -> str:
    try:
        return ",".join(json.loads(zconfig.get_json("listen/endpoints")) or []) or "-"
    except (zenoh.ZError, ValueError, TypeError):
        return "-"


def main(config: RouterConfig) -> int:
    log = EventLog(Level.parse(config.log_level), role="router")
    zconfig = zenoh_config(config)
    ZenohLogRelay(log)
    stop = threading.Event()
    notifier = Notifier()

    def waiting(wait: BusWait) -> None:
        # A router with connect endpoints (other routers) opens only once one answers.
        log.warning("waiting_for_router_link", endpoint=wait.endpoint,
                    waited_s=round(wait.waited_s, 1), reason=wait.reason)
        notifier.status(f"waiting for {wait.endpoint}: {wait.reason}")

    try:
        with stop_on_signals(stop):
            notifier.status("opening the router session")
            try:
                session = open_session(zconfig, stop=stop, on_wait=waiting,
                                       need_neighbour=False)
            except OpenStopped:
                notifier.stopping("stopped before the router session was open")
                log.info("exit", why="signal")
                return 0
            except zenoh.ZError as exc:
                raise UserError(f"{config.zenoh_config_file}: cannot open the zenoh router: "
                                f"{_SOURCE.sub('', str(exc))}") from None
            with session:
                listen = _listeners(session, zconfig)
                log.info("ready", zid=str(session.zid()), listen=listen)
                notifier.ready(f"zenoh router {session.zid()} listening on {listen}")
                while not stop.wait(5.0):
                    links = sum(1 for _ in session.info.peers_zid())
                    routers = sum(1 for _ in session.info.routers_zid())
                    notifier.status(f"routing on {listen}: {links} peers/clients linked, "
                                    f"{routers} routers")
                notifier.stopping("closing the router session")
            log.info("exit", why="signal")
            return 0
    finally:
        notifier.close()
