"""The fleet bus: one zenoh session per process carrying UAV state, claims, visits and target
state between the onboard services, the target emulator and observers (see docs/fleet.md).

    with FleetBus(config, UavRole(3), now_s=clock.now_s, handlers=Handlers(...)) as bus:
        bus.sync()                       # late joiner: fetch the fleet's current state
        bus.publish_state(state)
        ...  bus.alive_uavs(), bus.ledger, bus.rejections()

Inbound samples are decoded and checked by `fleet.codec.admit`; a refused one is counted by
reason and dropped, so nothing a peer sends can raise inside a zenoh callback. Application
callbacks run on zenoh's threads: keep them short and thread-safe; one that raises is counted
(`handler_error`) and the bus carries on.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import zenoh

from autonomy.errors import UserError
from fleet import codec, keys
from fleet.claims import ClaimResolution, resolve_claims
from fleet.bus_open import BusWait, OpenStopped, open_session
from fleet.codec import DecodeError, Freshness, RejectReason
from fleet.schema import Claim, Payload, TargetState, UavState, VisitEvent, VisitLog
from fleet.visits import VisitLedger

_ENCODING = zenoh.Encoding.APPLICATION_JSON.with_schema("sunpatrol.fleet.v1")
_MAX_DETAIL_CHARS = 200
# One FleetBus per process: several sessions in one process would each hold a liveliness
# token and a queryable, and the peers would see the process twice.
_one_per_process = threading.Lock()


class BusConfigError(UserError):
    """The zenoh configuration file or the bus settings are unusable."""


@dataclass(frozen=True)
class BusConfig:
    """Where and how to join. `listen`/`connect`, when given, replace the endpoint lists of
    the zenoh file (the SITL launcher and the tests hand out free ports this way)."""

    zenoh_config_file: Path
    fleet: str = "default"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    freshness: Freshness = field(default_factory=Freshness)
    visit_merge_gap_s: float = 0.0
    sync_timeout_s: float = 2.0
    # Bounded memory whatever peers send: at most this many distinct UAV ids and target ids
    # are tracked; samples introducing more are refused (`over_capacity`).
    max_uavs: int = 256
    max_targets: int = 4096

    def zenoh_config(self) -> zenoh.Config:
        path = Path(self.zenoh_config_file)
        if not path.is_file():
            raise BusConfigError(f"{path}: zenoh config file not found")
        try:
            config = zenoh.Config.from_file(str(path))
            if self.listen is not None:
                config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            if self.connect is not None:
                config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        except zenoh.ZError as exc:
            raise BusConfigError(f"{path}: not a valid zenoh configuration: {exc}") from None
        return config


@dataclass(frozen=True)
class UavRole:
    """An onboard service: publishes under its own key space and holds a liveliness token."""

    uav_id: int


@dataclass(frozen=True)
class TargetEmulatorRole:
    """The ground-target emulator: publishes target state and serves it to late joiners."""


@dataclass(frozen=True)
class ObserverRole:
    """Listens only (recorder, ground station, tests)."""


Role = UavRole | TargetEmulatorRole | ObserverRole


@dataclass(frozen=True)
class Handlers:
    """Optional application callbacks. `on_visit` is called only for reports that added
    something to the ledger; `on_presence(uav_id, alive)` on every join and leave."""

    on_uav_state: Callable[[UavState], None] | None = None
    on_claim: Callable[[Claim], None] | None = None
    on_visit: Callable[[VisitEvent], None] | None = None
    on_target_state: Callable[[TargetState], None] | None = None
    on_presence: Callable[[int, bool], None] | None = None
    # Called with the new ledger whenever the visit record grew, by a live report or by a
    # peer's history (late join, healed partition).
    on_ledger: Callable[[VisitLedger], None] | None = None


class RejectionCounter:
    """Counts of refused inbound samples by reason (thread-safe), with the last detail."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[RejectReason, int] = {reason: 0 for reason in RejectReason}
        self._last: dict[RejectReason, str] = {}

    def add(self, reason: RejectReason, detail: str) -> None:
        with self._lock:
            self._counts[reason] += 1
            self._last[reason] = detail[:_MAX_DETAIL_CHARS]

    def snapshot(self) -> Mapping[RejectReason, int]:
        with self._lock:
            return dict(self._counts)

    def last_detail(self, reason: RejectReason) -> str | None:
        with self._lock:
            return self._last.get(reason)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class FleetBus:
    """The process's single zenoh session and everything declared on it (context manager)."""

    def __init__(self, config: BusConfig, role: Role, *, now_s: Callable[[], float],
                 handlers: Handlers | None = None, stop: threading.Event | None = None,
                 on_wait: Callable[[BusWait], None] | None = None,
                 tick: Callable[[], None] | None = None):
        """With `stop`, opening waits interruptibly (fleet/bus_open.py): it raises
        OpenStopped when `stop` is set, reports `on_wait` while it waits, and returns only
        once the session has a peer or router if connect endpoints are configured. Without
        it, `zenoh.open` as it is (blocking)."""
        keys.check_fleet_name(config.fleet)
        self._stop = stop
        self._on_wait = on_wait or (lambda _: None)
        self._tick = tick or (lambda: None)
        self.config = config
        self.role = role
        self._now_s = now_s
        self._handlers = handlers or Handlers()
        self._lock = threading.Lock()
        self._counter = RejectionCounter()
        self._accepted = 0
        self._claim_conflicts = 0
        self._ledger = VisitLedger(config.visit_merge_gap_s)
        self._states: dict[int, UavState] = {}
        self._claims: dict[int, Claim] = {}
        self._targets: dict[int, TargetState] = {}
        self._alive: set[int] = set()
        self._own_cache: dict[str, bytes] = {}   # latest of each own key, for late joiners
        self._session: zenoh.Session | None = None
        self._declared: list = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._holds_process_lock = False

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> "FleetBus":
        zconfig = self.config.zenoh_config()
        if not _one_per_process.acquire(blocking=False):
            raise RuntimeError("a FleetBus is already open in this process (one session "
                               "per process: share that one)")
        self._holds_process_lock = True
        try:
            try:
                if self._stop is None:
                    self._session = zenoh.open(zconfig)
                else:
                    self._session = open_session(zconfig, stop=self._stop,
                                                 on_wait=self._on_wait, tick=self._tick)
            except zenoh.ZError as exc:
                # Typically a listen port already taken or an address this host does not have.
                text = str(exc).split(" at /")[0]
                raise BusConfigError(f"{self.config.zenoh_config_file}: cannot open the zenoh "
                                     f"session: {text}") from None
            self._declare()
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(self, *_exc) -> None:
        self._close()

    def _declare(self) -> None:
        s = self._session
        fleet = self.config.fleet
        live = s.liveliness()
        # Order matters: our queryable must exist before our token announces us (peers query
        # a UAV when its token appears), and our subscribers before we look at who is there.
        self._declared.append(s.declare_subscriber(keys.everything(fleet), self._on_sample))
        if isinstance(self.role, UavRole):
            self._declared.append(s.declare_queryable(
                keys.uav_space(fleet, self.role.uav_id), self._on_query))
            self._declared.append(live.declare_token(keys.alive_uav(fleet, self.role.uav_id)))
        elif isinstance(self.role, TargetEmulatorRole):
            self._declared.append(s.declare_queryable(keys.target_space(fleet), self._on_query))
            self._declared.append(live.declare_token(keys.alive_targets(fleet)))
        self._declared.append(live.declare_subscriber(
            keys.alive_uavs(fleet), self._on_liveliness, history=True))

    def _close(self) -> None:
        for entity in reversed([*self._declared, *self._publishers.values()]):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass  # the session may already be closing; nothing left to undo
        self._declared.clear()
        self._publishers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._holds_process_lock:
            self._holds_process_lock = False
            _one_per_process.release()

    @property
    def session_id(self) -> str:
        return str(self._require_session().zid())

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("FleetBus is not open (use it as a context manager)")
        return self._session

    # ------------------------------------------------------------ publishing

    def _own_uav(self, uav_id: int, what: str) -> None:
        if not isinstance(self.role, UavRole) or self.role.uav_id != uav_id:
            raise ValueError(f"{self.role} may not publish {what} for UAV {uav_id}")

    def _publisher(self, key: str, *, must_arrive: bool) -> zenoh.Publisher:
        publisher = self._publishers.get(key)
        if publisher is None:
            # Soft state is republished every second: under congestion the newest one matters
            # and an old one may be dropped. A visit report is history: block rather than lose.
            congestion = (zenoh.CongestionControl.BLOCK if must_arrive
                          else zenoh.CongestionControl.DROP)
            publisher = self._require_session().declare_publisher(
                key, encoding=_ENCODING, congestion_control=congestion,
                reliability=zenoh.Reliability.RELIABLE)
            self._publishers[key] = publisher
        return publisher

    def _put(self, key: str, payload: Payload, cache: bool) -> None:
        data = codec.encode(payload)
        publisher = self._publisher(key, must_arrive=False)
        if cache:
            with self._lock:
                self._own_cache[key] = data
        publisher.put(data)

    def publish_state(self, state: UavState) -> None:
        self._own_uav(state.uav_id, "state")
        self._put(keys.uav_state(self.config.fleet, state.uav_id), state, cache=True)

    def publish_claim(self, claim: Claim) -> None:
        self._own_uav(claim.uav_id, "a claim")
        self._put(keys.claim(self.config.fleet, claim.uav_id), claim, cache=True)

    def publish_visit(self, visit: VisitEvent) -> None:
        """Report a visit (or the growing interval of one going on); also recorded locally."""
        self._own_uav(visit.uav_id, "a visit")
        key = keys.visit(self.config.fleet, visit.uav_id, visit.target_id)
        data = codec.encode(visit)
        self._apply(visit)
        self._publisher(key, must_arrive=True).put(data)

    def publish_target_state(self, target: TargetState) -> None:
        if not isinstance(self.role, TargetEmulatorRole):
            raise ValueError(f"{self.role} may not publish target state")
        self._put(keys.target_state(self.config.fleet, target.target_id), target, cache=True)

    # ------------------------------------------------------------ views

    @property
    def ledger(self) -> VisitLedger:
        with self._lock:
            return self._ledger

    def alive_uavs(self) -> frozenset[int]:
        with self._lock:
            return frozenset(self._alive)

    def uav_states(self) -> dict[int, UavState]:
        with self._lock:
            return dict(self._states)

    def claims(self) -> dict[int, Claim]:
        with self._lock:
            return dict(self._claims)

    def claim_resolution(self) -> ClaimResolution:
        """Who holds which target now, by the fleet's common rule (fleet.claims). A claim not
        republished within the freshness limit no longer holds (a live but stuck service
        must not keep a target for ever)."""
        oldest_s = self._now_s() - self.config.freshness.max_age_s
        with self._lock:
            claims = [c for c in self._claims.values() if c.t_s >= oldest_s]
            alive = frozenset(self._alive)
        return resolve_claims(claims, alive)

    @property
    def claim_conflicts(self) -> int:
        """Claims received for a target another live UAV was claiming too."""
        with self._lock:
            return self._claim_conflicts

    def target_states(self) -> dict[int, TargetState]:
        with self._lock:
            return dict(self._targets)

    def rejections(self) -> Mapping[RejectReason, int]:
        return self._counter.snapshot()

    @property
    def rejection_counter(self) -> RejectionCounter:
        return self._counter

    @property
    def accepted(self) -> int:
        with self._lock:
            return self._accepted

    # ------------------------------------------------------------ late join

    def sync(self, timeout_s: float | None = None) -> int:
        """Ask every peer for its current state, claims, visit record and targets, and apply
        the replies as if they had been received live. Returns how many were accepted."""
        timeout = self.config.sync_timeout_s if timeout_s is None else timeout_s
        before = self.accepted
        replies = self._require_session().get(
            keys.everything(self.config.fleet), timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            sample = reply.ok
            if sample is not None:
                self._receive(str(sample.key_expr), sample.payload.to_bytes())
        return self.accepted - before

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            asked = query.key_expr
            with self._lock:
                cached = list(self._own_cache.items())
                ledger = self._ledger
            if isinstance(self.role, UavRole):
                uav_id = self.role.uav_id
                t_s = self._now_s()
                for log in ledger.logs(uav_id, t_s, codec.MAX_LOG_INTERVALS):
                    cached.append((keys.visit_log(self.config.fleet, uav_id, log.target_id),
                                   codec.encode(log)))
            for key, data in cached:
                if asked.intersects(key):
                    query.reply(key, data, encoding=_ENCODING)
        except (zenoh.ZError, ValueError) as exc:
            # A query we cannot answer (closing session, odd selector) must not kill the
            # queryable; the asker just gets fewer replies.
            self._counter.add(RejectReason.HANDLER_ERROR, f"query: {exc}")

    # ------------------------------------------------------------ inbound

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._receive(str(sample.key_expr), sample.payload.to_bytes())

    def _receive(self, key: str, data: bytes) -> None:
        try:
            payload = codec.admit(self.config.fleet, key, data, self._now_s(),
                                  self.config.freshness)
        except DecodeError as exc:
            self._counter.add(exc.reason, f"{key[:100]}: {exc.detail}")
            return
        self._apply(payload)

    def _over_capacity(self, payload: Payload) -> bool:
        if isinstance(payload, (UavState, Claim)):
            table: Mapping = self._states if isinstance(payload, UavState) else self._claims
            return payload.uav_id not in table and len(table) >= self.config.max_uavs
        if isinstance(payload, TargetState):
            return (payload.target_id not in self._targets
                    and len(self._targets) >= self.config.max_targets)
        return (payload.target_id not in self._ledger.target_ids
                and len(self._ledger.target_ids) >= self.config.max_targets)

    def _apply(self, payload: Payload) -> None:
        callback: Callable | None = None
        arg: object = payload
        with self._lock:
            ledger_before = self._ledger
            if self._over_capacity(payload):
                self._counter.add(RejectReason.OVER_CAPACITY, f"{type(payload).__name__}")
                return
            self._accepted += 1
            if isinstance(payload, UavState):
                previous = self._states.get(payload.uav_id)
                if previous is None or payload.t_s >= previous.t_s:
                    self._states[payload.uav_id] = payload
                    callback = self._handlers.on_uav_state
            elif isinstance(payload, Claim):
                previous = self._claims.get(payload.uav_id)
                if previous is None or payload.t_s >= previous.t_s:
                    self._claims[payload.uav_id] = payload
                    callback = self._handlers.on_claim
                    if payload.target_id is not None and (
                            previous is None or previous.target_id != payload.target_id) and any(
                            c.target_id == payload.target_id and c.uav_id != payload.uav_id
                            and c.uav_id in self._alive for c in self._claims.values()):
                        self._claim_conflicts += 1
            elif isinstance(payload, TargetState):
                previous = self._targets.get(payload.target_id)
                if previous is None or payload.t_s >= previous.t_s:
                    self._targets[payload.target_id] = payload
                    callback = self._handlers.on_target_state
            elif isinstance(payload, VisitEvent):
                ledger = self._ledger.with_event(payload)
                if ledger is not self._ledger:
                    self._ledger = ledger
                    callback = self._handlers.on_visit
            elif isinstance(payload, VisitLog):
                self._ledger = self._ledger.with_log(payload)
            ledger = self._ledger
        if callback is not None:
            self._call(callback, arg)
        if ledger is not ledger_before and self._handlers.on_ledger is not None:
            self._call(self._handlers.on_ledger, ledger)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        uav_id = keys.parse_alive_uav(self.config.fleet, key)
        if uav_id is None:
            self._counter.add(RejectReason.BAD_KEY, f"liveliness {key[:100]}")
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if alive and uav_id not in self._alive and len(self._alive) >= self.config.max_uavs:
                self._counter.add(RejectReason.OVER_CAPACITY, f"liveliness {key[:100]}")
                return
            changed = (uav_id in self._alive) != alive
            (self._alive.add if alive else self._alive.discard)(uav_id)
        if changed and alive and self.role != UavRole(uav_id):
            self._fetch_from(uav_id)
        if changed and self._handlers.on_presence is not None:
            self._call(self._handlers.on_presence, uav_id, alive)

    def _fetch_from(self, uav_id: int) -> None:
        """Ask a UAV that has just appeared (a late joiner, a restart, a healed partition)
        for its state, claim and visit record, without blocking this zenoh thread."""
        session = self._session
        if session is None:
            return
        try:
            session.get(keys.uav_space(self.config.fleet, uav_id), self._on_reply,
                        consolidation=zenoh.ConsolidationMode.NONE,
                        timeout=self.config.sync_timeout_s)
        except zenoh.ZError as exc:
            self._counter.add(RejectReason.HANDLER_ERROR, f"query uav {uav_id}: {exc}")

    def _on_reply(self, reply: zenoh.Reply) -> None:
        sample = reply.ok
        if sample is not None:
            self._receive(str(sample.key_expr), sample.payload.to_bytes())

    def _call(self, callback: Callable, *args: object) -> None:
        try:
            callback(*args)
        except Exception as exc:  # noqa: BLE001 - an app bug must not take the bus down
            self._counter.add(RejectReason.HANDLER_ERROR, f"{type(exc).__name__}: {exc}")
