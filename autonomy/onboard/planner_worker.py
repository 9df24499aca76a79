"""The planner thread: runs the navigator (Alg. 2/3, docs/planner.md) on snapshots of the
vehicle and the fleet, and leaves its guidance in a GuidanceSlot for the control loop.

Its whole interface with the rest of the service is the constructor's arguments (where the
snapshots come from, where guidance goes) and start / pause / join. It owns the Navigator:
nothing else calls it while the thread runs.

Planning latency: a decision can take a good part of a second of wall time, which at a SITL
speed-up of K is K times more of vehicle time. So (planner.plan_ahead, autonomy.ahead) the
decision that follows a visit is prepared in a second thread while the vehicle flies toward
that visit, from the plan's own end, and the navigator takes it over at the survey in an
update as cheap as any other. Updates that do plan (replans, a decision the preparation could
not cover) plan from the reported state predicted `lead` seconds ahead along the command being
flown, with `lead` the recent median duration of that kind of update; a new guidance takes
over at the time it was planned for, and the vehicle keeps flying meanwhile. Only with
plan_ahead off does a decision hover the vehicle (the paper decides where the UAV is).
Setpoints keep flowing in every case, so their gaps stay far below GUID_TIMEOUT.

The planner's deadline counts the planning thread's own CPU time (`time.thread_time`, the
navigator's clock), so how much a plan may search does not depend on the speed-up or on the
machine's other load: the same inputs give the same plan as in `sunpatrol simulate`.
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Protocol

from autonomy.mission import DEFAULT_DT_S
from autonomy.navigator import FleetView, Mode, Navigator, PeerView, TargetView
from autonomy.onboard.config import OnboardConfig
from autonomy.onboard.log import EventLog
from autonomy.onboard.state import VISIT_PUBLISH_PERIOD_S, Guidance, GuidanceSlot, Reported
from autonomy.vehicle import UnicycleCommand, VehicleState, move

PREPARATION_THREAD = "plan-ahead"     # the preparations' thread (service.planner_clock)
# Wall seconds a preparation sleeps at each clock read, to let the planner and control threads
# have the GIL: an RRT round is about a millisecond of CPU.
PREPARATION_YIELD_S = 0.0005
LEAD_WINDOW = 8                  # updates the planning lead is estimated over
LEAD_MARGIN = 1.5
# Wall seconds an update of each kind is taken to need before any was timed: a decision plans
# every candidate; any other update (a replan included) is timed as one kind.
LEAD_DEFAULT_WALL_S = {"decision": 0.7, "update": 0.005}
PLANNER_PERIOD_S = DEFAULT_DT_S  # navigator updates (vehicle s), as in `sunpatrol simulate`


class FleetSource(Protocol):
    """The fleet as the planner reads it (FleetParticipant is the one in the service)."""

    def attached(self) -> bool: ...                       # on the bus: the rest can answer
    def last_visit_ends(self) -> dict[int, float]: ...    # target -> latest visit end (ledger)
    def open_visit_ids(self) -> set[int]: ...             # targets under our camera now
    def live_claims(self) -> dict[int, int | None]: ...   # live UAV -> claimed target
    def peers(self, t_s: float) -> tuple[PeerView, ...]: ...
    def targets(self, t_s: float) -> list[TargetView]: ...


class PlannerWorker:
    """`vehicle()` returns (the last reported state or None, the command last sent)."""

    def __init__(self, config: OnboardConfig, navigator: Navigator, *,
                 vehicle: Callable[[], tuple[Reported | None, UnicycleCommand]],
                 fleet: FleetSource, slot: GuidanceSlot, now_s: Callable[[], float],
                 wall_s: Callable[[], float], log: EventLog, stop: threading.Event,
                 beat: Callable[[], None]) -> None:
        self.config = config
        self.navigator = navigator
        self.vehicle = vehicle
        self.fleet = fleet
        self.slot = slot
        self.now_s = now_s
        self.wall_s = wall_s
        self.log = log
        self.stop = stop
        self.beat = beat                  # the watchdog's "planner made progress"
        self._thread: threading.Thread | None = None
        self._run = threading.Event()
        self._durations = {kind: deque(maxlen=LEAD_WINDOW) for kind in LEAD_DEFAULT_WALL_S}
        self.updates = 0
        self._last_t_nav = -math.inf
        # Plan-ahead: one preparation at a time, in its own thread (its CPU clock is its own).
        self._ahead = ThreadPoolExecutor(max_workers=1, thread_name_prefix=PREPARATION_THREAD)
        self._preparing: tuple[Future, object] | None = None
        self.live_decisions = 0         # decisions made at the survey (nothing prepared held)
        self.prepare_errors = 0

    # ------------------------------------------------------------------ the service's calls
    def start(self) -> None:
        """Plan (again): the thread is started the first time."""
        self._run.set()
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._loop, name="planner", daemon=True)
            self._thread.start()

    def pause(self) -> None:
        """Stop planning (the thread idles, still beating the watchdog)."""
        self._run.clear()

    def join(self, timeout_s: float) -> None:
        """After `stop` was set."""
        self._run.clear()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        # A preparation still running finishes on its own (it holds no resource); not waited.
        self._ahead.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ the thread
    def _loop(self) -> None:
        # The in-process simulator's navigator step (mission.DEFAULT_DT_S), not the setpoint
        # period: updating 2.5x as often bought no decision quality and took the GIL from the
        # control loop (10 services at x5: 50 updates per wall second each).
        period_s = max(1.0 / self.config.control.setpoint_hz, PLANNER_PERIOD_S)
        while not self.stop.is_set():
            if not self._run.is_set():
                self.beat()
                time.sleep(0.02)
                continue
            try:
                self.plan_once()
            except Exception as exc:  # noqa: BLE001 - a planner bug must not kill the flight
                self.log.error("planner_error", error=f"{type(exc).__name__}: {exc}")
                time.sleep(0.5)
            self.beat()
            time.sleep(max(0.002, period_s / self.config.speedup))

    def _lead_s(self, kind: str) -> float:
        """How far ahead of the report this update plans: the recent median wall time of
        updates of its kind (LEAD_KINDS) times the speed-up, with a margin."""
        c = self.config.control
        recent = self._durations[kind]
        # The median, not the worst: decisions are rare (a dozen a mission), so one slow one (the
        # first, a GC pause, a loaded core) would otherwise set a lead the vehicle spends
        # hovering at every later decision (15 s each at x20, measured). An update that
        # overruns its lead starts its plan that much late: the tracker then trails the plan by
        # a few metres, and the replan triggers cover worse.
        typical = statistics.median(recent) if recent else LEAD_DEFAULT_WALL_S[kind]
        lead = LEAD_MARGIN * typical * self.config.speedup
        floor = c.planning_lead_min_s if kind == "decision" else 0.0
        return min(c.planning_lead_max_s, max(floor, lead))

    def plan_once(self) -> None:
        """One navigator update; guidance into the slot."""
        rep, cmd = self.vehicle()
        if rep is None or not self.fleet.attached():
            return
        last = self.fleet.last_visit_ends()
        now = self.now_s()
        # Under surveillance right now (ours, or a peer's visit still being republished):
        # seen at the decision time, as the in-process simulator's shared view says. Without
        # this the navigator keeps choosing the target under its own camera (L = 0) and hovers.
        watching = self.fleet.open_visit_ids() | {
            tid for tid, end in last.items() if end >= now - 1.5 * VISIT_PUBLISH_PERIOD_S}
        last.update({tid: now for tid in watching})
        # Will this update decide (plan every candidate)? Judged now, from the report brought
        # up to now. A replan (one target) is planned from the report as a plain update is:
        # giving replans their own lead, from a state predicted along the command, flew the
        # SITL agreement test 40 % worse (docs/performance.md), so it was taken back.
        kind = self.navigator.will_plan(now, self._predicted(rep, cmd, now),
                                        FleetView(self.fleet.peers(now), last),
                                        self.fleet.targets(now))
        kind = "decision" if kind == "decision" else "update"
        lead = self._lead_s(kind)
        # Never back in time: a plan made for t_nav must not be judged at an earlier time.
        t_nav = max(now + lead, self._last_t_nav)
        self._last_t_nav = t_nav
        last.update({tid: t_nav for tid in watching})
        st = self.navigator.state
        if kind == "decision" and not self.navigator.settings.plan_ahead:
            # The paper's timing: hover while deciding, so that the start the plans are made
            # from is where the vehicle really is when they take over, however long the
            # decision takes. No claim while choosing: the old NN is surveyed or yielded.
            self.slot.hold(Guidance(now, None, UnicycleCommand(), st.mode, st.nn, None, None))
            own = VehicleState(t_s=t_nav, east_m=rep.east_m, north_m=rep.north_m,
                               up_m=self.config.altitude_m, heading_rad=rep.heading_rad)
        else:
            own = self._predicted(rep, cmd, t_nav)
        targets = self.fleet.targets(t_nav)
        fleet = FleetView(self.fleet.peers(t_nav), last)
        self._collect_preparation()
        began = self.wall_s()
        adopted_before = self.navigator.stats.adopted
        out = self.navigator.update(t_nav, own, fleet, targets)
        took = self.wall_s() - began
        adopted = self.navigator.stats.adopted > adopted_before
        kinds = {e.kind.value for e in out.events}
        if kinds & {"chose", "plan_failed"} and not adopted:
            self._durations["decision"].append(took)
            self.live_decisions += 1
        else:
            self._durations["update"].append(took)
        self.updates += 1
        self._start_preparation(own, fleet, targets)
        st = self.navigator.state
        plan = st.plan if st.mode is Mode.PURSUE else None
        claim = self.navigator.claim
        intercept = st.plan.intercept_t_s if (claim is not None and st.plan) else None
        self.slot.offer(Guidance(t_nav, plan, out.command, out.mode, out.nn, claim,
                                 intercept if intercept is not None else t_nav))
        for e in out.events:
            self.log.info("nav_" + e.kind.value, t_s=e.t_s, target=e.target_id,
                          detail=e.detail, took_wall_s=took, lead_s=lead)

    def _predicted(self, rep: Reported, cmd: UnicycleCommand, t_s: float) -> VehicleState:
        """The reported state brought to t along the command last sent."""
        dt = max(0.0, t_s - rep.t_s)
        x, y, h = move(rep.east_m, rep.north_m, rep.heading_rad, cmd.speed_m_s,
                       cmd.yaw_rate_rad_s, dt)
        return VehicleState(t_s=t_s, east_m=x, north_m=y, up_m=self.config.altitude_m,
                            heading_rad=h, speed_m_s=cmd.speed_m_s,
                            yaw_rate_rad_s=cmd.yaw_rate_rad_s)

    # ------------------------------------------------------------------ plan-ahead
    def _start_preparation(self, own: VehicleState, fleet: FleetView,
                           targets: list[TargetView]) -> None:
        if self._preparing is not None or not self.navigator.needs_preparation():
            return
        plan = self.navigator.state.plan
        future = self._ahead.submit(self.navigator.prepare, own, fleet, targets)
        self._preparing = (future, plan)

    def _collect_preparation(self) -> None:
        """A finished preparation goes to the navigator (in this thread, which owns it)."""
        if self._preparing is None or not self._preparing[0].done():
            return
        future, plan = self._preparing
        self._preparing = None
        try:
            prepared = future.result()
        except Exception as exc:  # noqa: BLE001 - a failed preparation: decide at the survey
            self.prepare_errors += 1
            self.log.error("prepare_error", error=f"{type(exc).__name__}: {exc}")
            prepared = None
        self.navigator.offer(prepared, plan)
        if prepared is not None:
            self.log.info("nav_prepared", t_s=prepared.from_s, target=prepared.nn,
                          after=plan.target_id, detail=prepared.detail_line())
