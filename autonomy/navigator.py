"""The per-UAV navigator of Alg. 2 and 3: choose the NN, follow its Alg. 1 path, replan.

Both harnesses drive it the same way, once per control tick:

    nav = Navigator(uav_id, world, model, radius_m, settings, rng)
    out = nav.update(t_s, own_state, FleetView(peers, last_visit_s), targets)
    command = out.command           # hold until the next update

The navigator is pure: everything it uses comes in through the arguments (time, own state,
fleet snapshot, target observations with their predicted trajectories, an
`np.random.Generator`); the only clock it reads is the injected one, and only to measure plan
times and enforce the planner's deadline. Its state is a frozen `NavigatorState` replaced on
every update (`nav.state`), so a run can be inspected or replayed.

Behaviour (docs/planner.md has the full rules):
- decide: partition (eq. 17), candidates (own partition minus others' claims, else every
  unclaimed target), one Alg. 1 plan per candidate, choose by the policy (`autonomy.choice`);
- pursue: the planned control for the current step; keep the NN until it is surveyed (its
  shared last-visit time is at or after the decision), other targets seen en route do not
  switch the NN;
- replan the same NN when the path ends without a visit, when the target is off its predicted
  track by more than `track_tolerance_m`, when the UAV is off its path by more than
  `deviation_tolerance_m`, or when the rest of the path fails the motion check (re-run every
  `revalidate_period_s`, e.g. after the sun moved);
- d_safe: within d_safe of a UAV with a smaller id, fly the step that keeps farthest from it
  (among valid controls), then, once at least d_safe apart, replan the NN;
- no plan found: fly a safe step (loiter turn in sun if valid, else any valid control, else
  hover; out of shadow first if the UAV is in shadow) and retry after `retry_period_s`.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Callable, Mapping, Sequence

import numpy as np

from autonomy import ahead
from autonomy.choice import (RANKED_POLICIES, Estimate, candidates, choose, choose_ranked, partition,
                             rollout_ranking, uncertainty)
from autonomy.plan_grid import GridMotionCheck, GridSource
from autonomy.rrt import (TURN_FRACTIONS, InterceptPlan, MotionCheck, PlanStatus,
                          WorldMotionCheck, arc_coefficients, cruise_speed_m_s, is_valid,
                          move_many, plan_intercepts)
from autonomy.scenario import PlannerSettings
from autonomy.trajectory import Trajectory
from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState, move
from autonomy.world import World


# The replan reason of a path that reached its intercept vertex without the survey.
PATH_ENDED = "path ended without a visit"
# Points per step at which the energy-margin rule asks whether the arc is sunlit.
SUN_SAMPLES = 4
# Time between the points at which a give-way control's clearance is checked: a UAV at
# 10 m/s moves 5 m between two, a quarter of the default d_safe.
AVOID_SAMPLE_S = 0.5
# The give-way aims for this much more than d_safe over its look-ahead, so that tracking
# error and a peer's own turns do not eat the separation.
AVOID_CLEARANCE_FACTOR = 1.25


@dataclass(frozen=True)
class PeerView:
    """Another UAV as this one knows it (shared over the fleet bus)."""

    uav_id: int
    east_m: float
    north_m: float
    heading_rad: float = 0.0
    speed_m_s: float = 0.0
    claim: int | None = None        # target id it pursues


@dataclass(frozen=True)
class FleetView:
    """Snapshot of the rest of the fleet: the other UAVs, and the shared last visit time per
    target id (absent: never visited)."""

    peers: tuple[PeerView, ...] = ()
    last_visit_s: Mapping[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class TargetView:
    """A target's observed position now and its predicted trajectory."""

    target_id: int
    east_m: float
    north_m: float
    trajectory: Trajectory


@dataclass(frozen=True)
class NavigatorConfig:
    track_tolerance_m: float = 25.0      # target this far off its predicted track: replan
    deviation_tolerance_m: float = 15.0  # UAV this far off its planned path: replan
    revalidate_period_s: float = 5.0     # re-run the motion check on the rest of the path
    retry_period_s: float = 1.0          # after a decision found no plan


class Mode(enum.Enum):
    DECIDE = "decide"        # no NN yet (start, or the NN was surveyed)
    PURSUE = "pursue"        # following the plan to the NN
    AVOID = "avoid"          # giving way to a smaller-id UAV within d_safe
    FALLBACK = "fallback"    # no plan found: safe flight, retry later


class EventKind(enum.Enum):
    CHOSE = "chose"                  # a new NN and its plan
    REPLANNED = "replanned"          # a new plan to the same NN
    SURVEYED = "surveyed"            # the NN was surveyed
    PLAN_FAILED = "plan_failed"      # no candidate had a plan: safe flight
    AVOID_STARTED = "avoid_started"
    AVOID_ENDED = "avoid_ended"


@dataclass(frozen=True)
class NavEvent:
    t_s: float
    kind: EventKind
    target_id: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class NavigatorStats:
    plans: int = 0                              # intercept plans (one per target per call)
    found: int = 0
    failures: int = 0                           # plans without an intercept
    failed_decisions: int = 0                   # decisions where no candidate had a plan
    nodes: int = 0                              # tree vertices grown (each tree once)
    plan_times_s: tuple[float, ...] = ()        # per plan: time until it was settled
    decision_times_s: tuple[float, ...] = ()    # per planner call (a decision: all its
                                                # candidates; a replan: one target)
    prepared: int = 0                           # decisions made ahead (plan-ahead)
    adopted: int = 0                            # of which taken over at the survey

    def plus(self, other: "NavigatorStats") -> "NavigatorStats":
        """Both calls' counts (a decision prepared ahead adds its own to the UAV's)."""
        return NavigatorStats(
            self.plans + other.plans, self.found + other.found,
            self.failures + other.failures, self.failed_decisions + other.failed_decisions,
            self.nodes + other.nodes, self.plan_times_s + other.plan_times_s,
            self.decision_times_s + other.decision_times_s, self.prepared + other.prepared,
            self.adopted + other.adopted)

    def p(self, q: float, decisions: bool = False) -> float | None:
        values = self.decision_times_s if decisions else self.plan_times_s
        return float(np.percentile(values, q)) if values else None


@dataclass(frozen=True)
class NavigatorState:
    mode: Mode = Mode.DECIDE
    nn: int | None = None
    chosen_at_s: float = -math.inf
    plan: InterceptPlan | None = None
    plan_track: Trajectory | None = None    # the prediction the plan was made against
    plan_may_shade: bool = False            # energy-margin rule: the plan crosses shadow
    checked_at_s: float = -math.inf
    retry_at_s: float = -math.inf
    avoiding: tuple[int, ...] = ()
    stats: NavigatorStats = NavigatorStats()
    ahead: "ahead.PreparedDecision | None" = None   # the next decision, made ahead
    ahead_for: InterceptPlan | None = None    # the plan a preparation was last made for


@dataclass(frozen=True)
class NavigatorOutput:
    command: UnicycleCommand
    events: tuple[NavEvent, ...]
    mode: Mode
    nn: int | None


class Navigator:
    def __init__(self, uav_id: int, world, model: VehicleModel, radius_m: float,
                 settings: PlannerSettings, rng: np.random.Generator, *,
                 config: NavigatorConfig = NavigatorConfig(),
                 motion_check: MotionCheck | None = None,
                 clock: Callable[[], float] = time.thread_time,
                 mission_end_s: float | None = None,
                 grid_source: GridSource | None = None) -> None:
        """`grid_source`: where the planning grids come from when several processes plan
        over the same world (autonomy.plan_grid.GridSource); None builds them here."""
        self.uav_id = uav_id
        self.world = world
        self.model = model
        self.radius_m = float(radius_m)
        self.settings = settings
        self.rng = rng
        # Decisions made ahead draw from their own stream: how many of them a harness makes
        # (and whether they are taken over) then leaves the replans' draws alone.
        self.ahead_rng = rng.spawn(1)[0]
        self.config = config
        self.check = (motion_check if motion_check is not None
                      else GridMotionCheck(world, shadow_margin_m=settings.shadow_margin_m,
                                           grid_source=grid_source))
        self._exact = WorldMotionCheck(world)
        # shadow_rule energy_margin: plans may cross shadow when the battery allows it.
        self.margin_rule = settings.shadow_rule == "energy_margin"
        self._free = (GridMotionCheck(world, shadows=False, grid_source=grid_source)
                      if self.margin_rule else None)
        self._free_exact = WorldMotionCheck(world, shadows=False) if self.margin_rule else None
        self.mission_end_s = mission_end_s
        self.clock = clock
        self.speed_m_s = cruise_speed_m_s(model, settings)
        self.avoid_lookahead_s = avoid_lookahead_s(self.speed_m_s, model.max_yaw_rate_rad_s,
                                                   settings.d_safe_m, settings.step_s)
        self.state = NavigatorState()

    @classmethod
    def from_scenario(cls, scenario, world, uav_index: int, rng: np.random.Generator, *,
                      config: NavigatorConfig = NavigatorConfig(),
                      motion_check: MotionCheck | None = None,
                      clock: Callable[[], float] = time.thread_time) -> "Navigator":
        """The navigator of `scenario.uavs[uav_index]` with the scenario's planner settings."""
        spec = scenario.uavs[uav_index]
        model = VehicleModel(max_speed_m_s=spec.max_speed_m_s,
                             max_yaw_rate_rad_s=spec.max_yaw_rate_rad_s,
                             battery_capacity_j=spec.battery_capacity_j, power=spec.power,
                             solar=spec.solar)
        return cls(spec.id, world, model, spec.footprint_radius_m, scenario.planner, rng,
                   config=config, motion_check=motion_check, clock=clock,
                   mission_end_s=scenario.duration_s)

    # --- public ---------------------------------------------------------------------------
    @property
    def claim(self) -> int | None:
        return self.state.nn if self.state.mode in (Mode.PURSUE, Mode.AVOID) else None

    @property
    def stats(self) -> NavigatorStats:
        return self.state.stats

    def needs_preparation(self) -> bool:
        """Is a plan being flown whose follow-up decision has not been prepared yet?"""
        st = self.state
        return (self.settings.plan_ahead and st.mode is Mode.PURSUE and st.plan is not None
                and st.plan.found and st.ahead_for is not st.plan)

    def prepare(self, own: VehicleState, fleet: FleetView,
                targets: Sequence[TargetView]) -> "ahead.PreparedDecision | None":
        """The decision that will follow the visit the current plan ends in, made now from
        the plan's end (autonomy.ahead). Reads the navigator's state but changes nothing, so
        a harness may run it beside `update` (the onboard service does, in another thread);
        the result counts only once `offer`ed."""
        st = self.state
        plan, nn = st.plan, st.nn
        if plan is None or nn is None:
            return None
        start = ahead.start_of(plan, own)
        if start is None:
            return None
        basis = dict(fleet.last_visit_s)
        view = FleetView(fleet.peers, ahead.assumed_last_visits(basis, nn, start.t_s))
        # Plans for every candidate the others' claims may leave: the choice among them is
        # made again at the survey, with the claims and visits of then.
        ranked = self.settings.policy in RANKED_POLICIES
        cands = self._candidates(start.t_s, start, view, targets, claims=ranked)
        events: list[NavEvent] = []
        decided, plans = self._decide(NavigatorState(), start.t_s, start, view, targets,
                                      events, rng=self.ahead_rng, cands=cands)
        tracks = {t.target_id: t.trajectory for t in targets if t.target_id in cands}
        return ahead.PreparedDecision(plan, start.t_s, start, basis, decided, plans, tracks)

    def offer(self, prepared: "ahead.PreparedDecision | None", plan: InterceptPlan) -> None:
        """Keep a decision `prepare`d for `plan` (None: the preparation found nothing to do),
        if that plan is still the one being flown. Its cost counts in the stats either way."""
        st = self.state
        if prepared is not None:
            st = replace(st, stats=st.stats.plus(prepared.decided.stats)
                         .plus(NavigatorStats(prepared=1)))
        if st.plan is plan:
            st = replace(st, ahead=prepared, ahead_for=plan)
        self.state = st

    def takes_over(self, t_s: float, own: VehicleState, fleet: FleetView,
                   targets: Sequence[TargetView]) -> bool:
        """Would an update now take a prepared decision over (the NN surveyed, the preparation
        holding)? Cheap: no planning; a harness uses it to know the update will be quick."""
        st = self.state
        if st.mode is not Mode.PURSUE or st.nn is None:
            return False
        seen = fleet.last_visit_s.get(st.nn)
        if seen is None or seen < st.chosen_at_s:
            return False
        return self._takes_over(st, t_s, own, fleet, targets) is not None

    def end_command(self, plan: InterceptPlan, own: VehicleState) -> UnicycleCommand:
        """What to fly once `plan`'s path is over and no new guidance has come (a decision
        running late on board): the safe loiter from the plan's end, not its last control held
        on (which once backed a UAV straight out of D for 12 s at x20)."""
        end = ahead.start_of(plan, own) if plan.found else None
        return self._safe_command(end) if end is not None else UnicycleCommand()

    def _takes_over(self, st: NavigatorState, t_s: float, own: VehicleState, fleet: FleetView,
                    targets: Sequence[TargetView]):
        """At a real survey (not a yield), the choice among the prepared plans with today's
        candidates and gammas, as the paper would choose now; None when the preparation does
        not hold or misses a candidate of now (then the decision is made now)."""
        prepared, seen = st.ahead, fleet.last_visit_s.get(st.nn)
        if prepared is None or seen is None or seen < st.chosen_at_s:
            return None
        claims = {p.uav_id: p.claim for p in fleet.peers}
        if not ahead.holds(prepared, st.plan, t_s):
            return None
        cands = self._candidates(t_s, own, fleet, targets)
        if self.settings.policy in RANKED_POLICIES:
            # The rollout ranks on estimates it made then: take its choice if nothing moved.
            best = ahead.unchanged_choice(prepared, fleet.last_visit_s, claims, self.uav_id)
            return best if best is not None and best.target_id in cands else None
        planned = {p.target_id: p for p in prepared.plans}
        if not cands or not set(cands) <= set(planned):
            return None
        return choose([planned[tid] for tid in cands], self._gammas(t_s, fleet, cands),
                      self.settings.policy, self.ahead_rng)

    def _adopt(self, st: NavigatorState, t_s: float, own: VehicleState, best,
               by_id: Mapping[int, TargetView], events: list[NavEvent]) -> NavigatorState:
        """Take the prepared choice over. Its path is flown on from the old one
        (`ahead.bridge`: no planning now) when the UAV is where that path has it; otherwise
        (a survey late or early by a tracked path's lag) the chosen target gets one fresh Alg. 1
        plan from where the UAV is: a path started away from the UAV leaves the tracker
        cutting toward it, and near walls that is how a UAV enters a safety zone."""
        prepared = st.ahead
        plan = ahead.bridge(st.plan, best.plan, t_s)
        stats = st.stats.plus(NavigatorStats(adopted=1))
        track = prepared.tracks[best.target_id]
        if not ahead.starts_at(plan, own, ahead.ADOPT_TOLERANCE_M):
            target = by_id.get(best.target_id)
            track = target.trajectory if target is not None else track
            began = self.clock()
            fresh = replace(self._plan(own, track), target_id=best.target_id)
            stats = _count(stats, (fresh,), self.clock() - began)
            if fresh.found:
                plan = fresh
        return self._chosen(st, t_s, replace(best, plan=plan), track, stats, events, plan,
                            " (planned ahead)")

    def will_plan(self, t_s: float, own: VehicleState, fleet: FleetView,
                  targets: Sequence[TargetView]) -> str:
        """What an update with these inputs would plan, without planning: "decision" (all
        candidates), "replan" (one target: a replan, or a prepared choice taken over away from
        its path), or "" (none). On board the planner predicts its state that far ahead."""
        st = self.state
        if st.mode is Mode.DECIDE or (st.mode is Mode.FALLBACK and t_s >= st.retry_at_s):
            return "decision"
        if st.mode is not Mode.PURSUE or st.nn is None:
            return ""
        by_id = {t.target_id: t for t in targets}
        _, why = self._pursuit_status(st, t_s, own, fleet, by_id, [])
        if why == "surveyed":
            best = self._takes_over(st, t_s, own, fleet, targets)
            if best is None:
                return "decision"
            bridged = ahead.bridge(st.plan, best.plan, t_s)
            return "" if ahead.starts_at(bridged, own, ahead.ADOPT_TOLERANCE_M) else "replan"
        return "replan" if why else ""

    def update(self, t_s: float, own: VehicleState, fleet: FleetView,
               targets: Sequence[TargetView]) -> NavigatorOutput:
        events: list[NavEvent] = []
        st = self.state
        by_id = {t.target_id: t for t in targets}

        # d_safe (end of section 4.4): the larger id gives way. Not only once inside d_safe
        # (two UAVs closing at 2 V_max cross 20 m in 1 s, faster than a turn-limited UAV can
        # get out of the way) but as soon as holding both velocities would bring them inside
        # d_safe within the look-ahead.
        # While giving way, the test is made as if flying on at cruise speed along the current
        # heading: a UAV backing away has no closing speed, yet would close again on resuming.
        probe = own if st.mode is not Mode.AVOID else replace(own, speed_m_s=self.speed_m_s)
        close = tuple(p.uav_id for p in fleet.peers if p.uav_id < self.uav_id
                      and closest_approach_m(probe, p, self.avoid_lookahead_s)
                      < self.settings.d_safe_m)
        if close:
            if st.mode is not Mode.AVOID:
                peer = next(p for p in fleet.peers if p.uav_id == close[0])
                now_m = math.hypot(peer.east_m - own.east_m, peer.north_m - own.north_m)
                events.append(NavEvent(t_s, EventKind.AVOID_STARTED, st.nn,
                                       f"within d_safe of UAV {close[0]}"
                                       if now_m < self.settings.d_safe_m else
                                       f"on course to within d_safe of UAV {close[0]} "
                                       f"({now_m:.0f} m away)"))
                st = replace(st, mode=Mode.AVOID, avoiding=close)
            self.state = st
            return self._out(self._avoid_command(own, fleet, close), events)
        if st.mode is Mode.AVOID:
            events.append(NavEvent(t_s, EventKind.AVOID_ENDED, st.nn, "d_safe apart again"))
            st = replace(st, mode=Mode.PURSUE if st.nn is not None else Mode.DECIDE,
                         avoiding=(), plan=None)

        if st.mode is Mode.PURSUE and st.nn is not None:
            st, why = self._pursuit_status(st, t_s, own, fleet, by_id, events)
            best = self._takes_over(st, t_s, own, fleet, targets) if why == "surveyed" else None
            if best is not None:
                st = self._adopt(st, t_s, own, best, by_id, events)
            elif why == "surveyed":
                st = replace(st, mode=Mode.DECIDE, nn=None, plan=None, plan_track=None,
                             ahead=None)
            elif why:
                st = self._replan(st, t_s, own, by_id, why, events)
        if st.mode is Mode.FALLBACK and t_s >= st.retry_at_s:
            st = replace(st, mode=Mode.DECIDE)
        if st.mode is Mode.DECIDE:
            st, _ = self._decide(st, t_s, own, fleet, targets, events)

        self.state = st
        if st.mode is Mode.PURSUE and st.plan is not None:
            point = st.plan.point_at(own.t_s)
            if point is not None:
                return self._out(UnicycleCommand(point.speed_m_s, point.yaw_rate_rad_s), events)
        return self._out(self._safe_command(own), events)

    # --- Alg. 2/3 decision ----------------------------------------------------------------
    def _candidates(self, t_s: float, own: VehicleState, fleet: FleetView,
                    targets: Sequence[TargetView], *, claims: bool = True) -> tuple[int, ...]:
        """Alg. 3's candidates: the own partition (eq. 17) minus others' claims, else every
        unclaimed target; targets under a camera right now are being visited and left out.
        Without `claims`, a superset: what the others' claims may leave by the time it
        matters (plan-ahead)."""
        uav_xy = {self.uav_id: (own.east_m, own.north_m)}
        uav_xy.update({p.uav_id: (p.east_m, p.north_m) for p in fleet.peers})
        target_xy = {t.target_id: (t.east_m, t.north_m) for t in targets}
        claimed = {p.uav_id: p.claim for p in fleet.peers} if claims else {}
        busy = {tid for tid, seen in fleet.last_visit_s.items() if seen >= t_s}
        open_targets = {tid: xy for tid, xy in target_xy.items() if tid not in busy}
        return candidates(self.uav_id, partition(uav_xy, open_targets), claimed,
                          sorted(open_targets))

    def _gammas(self, t_s: float, fleet: FleetView, cands: Sequence[int]) -> dict[int, float]:
        return {tid: uncertainty(t_s, fleet.last_visit_s.get(tid), self.settings)
                for tid in cands}

    def _decide(self, st: NavigatorState, t_s: float, own: VehicleState, fleet: FleetView,
                targets: Sequence[TargetView], events: list[NavEvent],
                rng: np.random.Generator | None = None,
                cands: Sequence[int] | None = None
                ) -> tuple[NavigatorState, tuple[InterceptPlan, ...]]:
        """The decision (state after it) and every plan it made."""
        rng = self.rng if rng is None else rng
        if cands is None:
            cands = self._candidates(t_s, own, fleet, targets)
        by_id = {t.target_id: t for t in targets}
        gammas = self._gammas(t_s, fleet, cands)
        began = self.clock()
        if self.settings.policy in RANKED_POLICIES:
            plans, best = self._ranked_decision(own, t_s, cands, by_id, fleet, gammas, rng)
        else:
            plans = self._plans_for(own, cands, by_id, rng)
            best = choose(plans, gammas, self.settings.policy, rng)
        stats = _count(st.stats, plans, self.clock() - began)
        if best is None:
            events.append(NavEvent(t_s, EventKind.PLAN_FAILED, None,
                                   "; ".join(f"{p.target_id}: {p.reason}" for p in plans)
                                   or "no target to pursue"))
            return replace(st, mode=Mode.FALLBACK, nn=None, plan=None, plan_track=None,
                           retry_at_s=t_s + self.config.retry_period_s,
                           stats=replace(stats, failed_decisions=stats.failed_decisions + 1)
                           ), plans
        return self._chosen(st, t_s, best, by_id[best.target_id].trajectory, stats, events,
                            best.plan, ""), plans

    def _chosen(self, st: NavigatorState, t_s: float, best, track: Trajectory,
                stats: NavigatorStats, events: list[NavEvent], plan: InterceptPlan,
                note: str) -> NavigatorState:
        shade = self._crosses_shadow(best.plan, best.plan.start_t_s)
        events.append(NavEvent(t_s, EventKind.CHOSE, best.target_id,
                               f"L={best.plan.length_m:.0f} m gamma={best.gamma:.1f} "
                               f"score={best.score:.4g}" + (" via shadow" if shade else "")
                               + note))
        return replace(st, mode=Mode.PURSUE, nn=best.target_id, chosen_at_s=t_s,
                       plan=plan, plan_track=track, plan_may_shade=shade, checked_at_s=t_s,
                       stats=stats, ahead=None, ahead_for=None)

    def _plans_for(self, own: VehicleState, cands: Sequence[int],
                   by_id: Mapping[int, TargetView],
                   rng: np.random.Generator) -> tuple[InterceptPlan, ...]:
        plans = self._plans(own, [by_id[tid].trajectory for tid in cands], rng) if cands else ()
        # The view's id is the target's identity, whatever id its trajectory carries.
        return tuple(replace(p, target_id=tid) for p, tid in zip(plans, cands))

    def _ranked_decision(self, own: VehicleState, t_s: float, cands: Sequence[int],
                         by_id: Mapping[int, TargetView], fleet: FleetView,
                         gammas: Mapping[int, float], rng: np.random.Generator):
        """Policy "rollout": rank the candidates on cheap estimates, plan Alg. 1 to the best
        one only; if it has no intercept, plan the others (one shared tree) and take the
        best-ranked that has one. Fewer targets per tree is what pays for the look-ahead.
        "rollout_planned": plan every candidate (as nn_lambda), look ahead from the plans."""
        tracks = {tid: by_id[tid].trajectory for tid in cands}
        if self.settings.policy == "rollout_planned":
            plans = self._plans_for(own, cands, by_id, rng)
            first = {p.target_id: Estimate(p.target_id, p.intercept_t_s, p.path[-1].east_m,
                                           p.path[-1].north_m) for p in plans if p.found}
            order = rollout_ranking(own.east_m, own.north_m, own.t_s, tracks,
                                    fleet.last_visit_s, self.settings, self.speed_m_s,
                                    self.radius_m, first=first)
            return plans, choose_ranked(plans, order, gammas)
        order = rollout_ranking(own.east_m, own.north_m, own.t_s, tracks, fleet.last_visit_s,
                                self.settings, self.speed_m_s, self.radius_m)
        plans = self._plans_for(own, order[:1], by_id, rng)
        if not any(p.found for p in plans) and len(order) > 1:
            plans = plans + self._plans_for(own, order[1:], by_id, rng)
        return plans, choose_ranked(plans, order, gammas)

    def _plan(self, own: VehicleState, trajectory: Trajectory) -> InterceptPlan:
        return self._plans(own, [trajectory], self.rng)[0]

    def _plans(self, own: VehicleState, trajectories: Sequence[Trajectory],
               rng: np.random.Generator) -> tuple[InterceptPlan, ...]:
        """Alg. 1 to every trajectory from the current state, one shared tree. With the
        energy-margin rule, first without the shadow constraint; a target whose shadow-crossing
        plan the battery cannot afford is planned again in sun only."""
        if not self.margin_rule:
            return self._plan_with(self.check, self._exact, own, trajectories, rng)
        free = self._plan_with(self._free, self._free_exact, own, trajectories, rng)
        good = [p.found and self.affordable(p, own) for p in free]
        redo = [tr for tr, g in zip(trajectories, good) if not g]
        sunny = iter(self._plan_with(self.check, self._exact, own, redo, rng) if redo else ())
        return tuple(p if g else next(sunny) for p, g in zip(free, good))

    def _plan_with(self, check: MotionCheck, exact: MotionCheck, own: VehicleState,
                   trajectories: Sequence[Trajectory],
                   rng: np.random.Generator) -> tuple[InterceptPlan, ...]:
        plans = plan_intercepts(own, trajectories, self.world, self.model, self.radius_m,
                                self.settings, rng, is_valid=check, clock=self.clock,
                                speed_m_s=self.speed_m_s)
        if plans and plans[0].status is PlanStatus.START_INVALID and check is not exact:
            # A fast check is conservative: a start inside its margin (e.g. a scenario start
            # close to a wall) may still be legal. The exact check decides then.
            plans = plan_intercepts(own, trajectories, self.world, self.model, self.radius_m,
                                    self.settings, rng, is_valid=exact,
                                    clock=self.clock, speed_m_s=self.speed_m_s)
        return plans

    def affordable(self, plan: InterceptPlan, own: VehicleState) -> bool:
        """Energy-margin rule: the predicted battery at the mission's end (or at the plan's end
        when the navigator was not told the mission's end) holds `energy_reserve_j`."""
        return self.predicted_final_j(plan, own) >= self.settings.energy_reserve_j

    def predicted_final_j(self, plan: InterceptPlan, own: VehicleState) -> float:
        """The battery at T if the UAV flies `plan` from `own`'s energy, then (no harvest) out
        of shadow to the nearest sunlit point, then cruises in sun until T; -inf if it would
        empty on the way. Each step harvests only if all SUN_SAMPLES points along its arc are
        sunlit, so a step that grazes a shadow earns nothing: the prediction errs low, as the
        reserve needs. After the plan the sun's elevation is taken per sun-update period, so a
        sun that sinks over a long mission lowers the prediction."""
        energy = float(own.energy_j)
        cap = self.model.battery_capacity_j
        steps = plan.path[:-1]
        if steps:
            a = np.array([[p.east_m, p.north_m, p.heading_rad, p.speed_m_s, p.yaw_rate_rad_s,
                           p.t_s] for p in steps])
            u = (np.arange(SUN_SAMPLES) + 1.0) / SUN_SAMPLES * plan.step_s
            ca, cb = arc_coefficients(a[:, 3:4], a[:, 4:5], u[None, :])
            c, s_ = np.cos(a[:, 2:3]), np.sin(a[:, 2:3])
            px, py = a[:, 0:1] + ca * c + cb * s_, a[:, 1:2] + ca * s_ - cb * c
            lit = np.zeros(px.shape, dtype=bool)
            suns: dict[object, list[int]] = {}
            for i, t in enumerate(a[:, 5]):
                # The physics takes the sun at the end of each tick: so do the samples.
                suns.setdefault(self.world.sun_state(float(t) + plan.step_s), []).append(i)
            for rows in suns.values():
                t_end = float(a[rows[0], 5]) + plan.step_s
                pts = np.column_stack([px[rows].ravel(), py[rows].ravel()])
                lit[rows] = self.world.sunlit(pts, t_end).reshape(len(rows), -1)
            whole = lit.all(axis=1)
            for i, p in enumerate(steps):
                harvest = (self.model.solar.power_w(
                    self.world.sun_elevation_rad(p.t_s + plan.step_s)) if whole[i] else 0.0)
                energy = min(cap, energy + (harvest - self.model.power.power_w(p.speed_m_s))
                             * plan.step_s)
                if energy <= 0.0:
                    return -math.inf
        last = plan.path[-1] if plan.path else None
        t_end = plan.intercept_t_s if plan.intercept_t_s is not None else own.t_s
        cruise_w = self.model.power.power_w(self.speed_m_s)
        if last is not None:
            out_s = self._time_to_sun_s(last.east_m, last.north_m, t_end)
            energy -= out_s * cruise_w
            t_end += out_s
            if energy <= 0.0:
                return -math.inf
        if self.mission_end_s is None:
            return energy
        t = t_end
        sun = self.world.sun
        period = (sun.update_period_s if sun.fixed is None and sun.varying
                  else max(1.0, self.mission_end_s - t))
        while t < self.mission_end_s:
            # The world's sun is constant over each update period [k P, (k + 1) P).
            piece_end = min(self.mission_end_s, (math.floor(t / period) + 1.0) * period)
            if piece_end <= t:
                piece_end = min(self.mission_end_s, t + period)
            harvest = self.model.solar.power_w(self.world.sun_elevation_rad(t))
            energy = min(cap, energy + (harvest - cruise_w) * (piece_end - t))
            if energy <= 0.0:
                return -math.inf
            t = piece_end
        return energy

    def _time_to_sun_s(self, east_m: float, north_m: float, t_s: float) -> float:
        """Flight time from a point to the nearest sunlit point of rings 5-160 m around it
        (0 if sunlit; a half turn added for the heading; inf if no ring has sun)."""
        here = np.array([[east_m, north_m]])
        if self.world.sunlit(here, t_s)[0]:
            return 0.0
        angles = np.linspace(-math.pi, math.pi, 24, endpoint=False)
        for r in (5.0, 10.0, 20.0, 40.0, 80.0, 160.0):
            pts = here + r * np.column_stack([np.cos(angles), np.sin(angles)])
            if (self.world.sunlit(pts, t_s) & self.world.in_area(pts)).any():
                return r / self.speed_m_s + math.pi / self.model.max_yaw_rate_rad_s
        return math.inf

    def _replan(self, st: NavigatorState, t_s: float, own: VehicleState,
                by_id: Mapping[int, TargetView], why: str,
                events: list[NavEvent]) -> NavigatorState:
        target = by_id.get(st.nn)
        if target is None:
            return replace(st, mode=Mode.DECIDE, nn=None, plan=None)
        began = self.clock()
        plan = replace(self._plan(own, target.trajectory), target_id=target.target_id)
        stats = _count(st.stats, (plan,), self.clock() - began)
        if not plan.found:
            # The NN is out of reach from here: choose afresh (possibly the same one later).
            return replace(st, mode=Mode.DECIDE, nn=None, plan=None, stats=stats)
        events.append(NavEvent(t_s, EventKind.REPLANNED, st.nn, why))
        kept = {}
        if why == PATH_ENDED and st.ahead is not None and st.ahead.after is st.plan:
            # The intercept came a moment late (a tracked path lags its plan; on board, the
            # camera's check runs on reports): the short continuation ends in the same visit,
            # so the decision prepared for after it still stands.
            kept = dict(ahead=replace(st.ahead, after=plan), ahead_for=plan)
        return replace(st, plan=plan, plan_track=target.trajectory, checked_at_s=t_s,
                       plan_may_shade=self._crosses_shadow(plan, own.t_s),
                       stats=stats, **kept)

    def _pursuit_status(self, st: NavigatorState, t_s: float, own: VehicleState,
                        fleet: FleetView, by_id: Mapping[int, TargetView],
                        events: list[NavEvent]) -> tuple[NavigatorState, str]:
        """(state, reason): "surveyed", a replan reason, or "" to keep going."""
        seen = fleet.last_visit_s.get(st.nn)
        if seen is not None and seen >= st.chosen_at_s:
            events.append(NavEvent(t_s, EventKind.SURVEYED, st.nn, f"last visit {seen:g} s"))
            return st, "surveyed"
        target = by_id.get(st.nn)
        if target is None:
            return st, "surveyed"
        for p in fleet.peers:
            if p.claim == st.nn and p.uav_id < self.uav_id:
                # Claims are exclusive: the smaller id keeps a contested target.
                events.append(NavEvent(t_s, EventKind.SURVEYED, st.nn,
                                       f"claimed by UAV {p.uav_id}"))
                return st, "surveyed"
        if st.plan is None:
            return st, "resume"
        point = st.plan.point_at(own.t_s)
        if point is None:
            return st, PATH_ENDED
        if st.plan_track is not None:
            qx, qy = st.plan_track.position(t_s)
            if math.hypot(target.east_m - qx, target.north_m - qy) > self.config.track_tolerance_m:
                return st, "target left its predicted track"
        ex, ey = _expected_position(point, own.t_s)
        if math.hypot(own.east_m - ex, own.north_m - ey) > self.config.deviation_tolerance_m:
            return st, "UAV off its planned path"
        if t_s - st.checked_at_s >= self.config.revalidate_period_s:
            st = replace(st, checked_at_s=t_s)
            if not self._rest_valid(st.plan, own.t_s, st.plan_may_shade, own):
                return st, "rest of the path no longer valid"
        return st, ""

    def _rest_valid(self, plan: InterceptPlan, t_s: float, may_shade: bool = False,
                    own: VehicleState | None = None) -> bool:
        """Does the rest of the path (from the step containing t) pass the motion check -- the
        sun-only one, or for a plan that may cross shadow the buildings-only one plus the
        energy-margin rule from `own`'s battery?"""
        rest = [p for p in plan.path[:-1] if p.t_s + plan.step_s > t_s]
        if not rest:
            return True
        a = np.array([[p.east_m, p.north_m, p.heading_rad, p.speed_m_s, p.yaw_rate_rad_s,
                       p.t_s] for p in rest])
        check = self._free if may_shade else self.check
        ok = is_valid(check, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5],
                      plan.step_s)
        if not ok.all():
            return False
        if may_shade and own is not None:
            return self.affordable(replace(plan, path=tuple(rest) + plan.path[-1:]), own)
        return True

    def _crosses_shadow(self, plan: InterceptPlan, t_s: float) -> bool:
        return self.margin_rule and plan.found and not self._rest_valid(plan, t_s)

    # --- safe flight ----------------------------------------------------------------------
    def _controls(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.speed_m_s
        w = self.model.max_yaw_rate_rad_s
        speeds = np.concatenate([np.repeat([v, -v], len(TURN_FRACTIONS)), [0.0]])
        rates = np.concatenate([np.tile(np.array(TURN_FRACTIONS) * w, 2), [0.0]])
        return speeds, rates

    def _valid_controls(self, own: VehicleState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        speeds, rates = self._controls()
        n = len(speeds)
        dt = self.settings.step_s
        ok = is_valid(self.check, np.full(n, own.east_m), np.full(n, own.north_m),
                      np.full(n, own.heading_rad), speeds, rates, np.full(n, own.t_s), dt)
        return speeds, rates, ok

    def _safe_command(self, own: VehicleState) -> UnicycleCommand:
        """Loiter: a full-rate turn if it stays valid (it stays near, in sun), else the valid
        control that turns least, else escape toward sunlit open space, else hover."""
        speeds, rates, ok = self._valid_controls(own)
        if ok.any():
            # Prefer the tightest forward turn (a loiter circle), then any valid control.
            order = sorted(np.flatnonzero(ok),
                           key=lambda i: (speeds[i] <= 0, -abs(rates[i]), -speeds[i]))
            i = order[0]
            return UnicycleCommand(float(speeds[i]), float(rates[i]))
        return self._escape_command(own)

    @cached_property
    def _bare_world(self) -> World:
        """The world without the safety radius: for leaving the safety zone once inside it."""
        return replace(self.world, safety_radius_m=0.0, _cache={})

    def _escape_command(self, own: VehicleState) -> UnicycleCommand:
        """In shadow or hemmed in: steer toward the nearest point that is open and sunlit."""
        angles = np.linspace(-math.pi, math.pi, 24, endpoint=False)
        for r in (10.0, 20.0, 40.0, 80.0, 160.0):
            px = own.east_m + r * np.cos(angles)
            py = own.north_m + r * np.sin(angles)
            pts = np.column_stack([px, py])
            ok = self.check(pts, pts + 1e-6, np.full(len(pts), own.t_s))
            if ok.any():
                i = int(np.flatnonzero(ok)[0])
                speeds, rates = self._controls()
                ex, ey, _ = move_many(np.full(len(speeds), own.east_m),
                                      np.full(len(speeds), own.north_m),
                                      np.full(len(speeds), own.heading_rad), speeds, rates,
                                      self.settings.step_s)
                # Stay clear of buildings while crossing shadow: only obstacle-free steps.
                starts = np.column_stack([np.full(len(speeds), own.east_m),
                                          np.full(len(speeds), own.north_m)])
                ends = np.column_stack([ex, ey])
                # Out of D (a late plan, a tracker's swing): steps back toward it count.
                here_out = self.world.outside_area_m(starts[:1])[0]
                inside = self.world.outside_area_m(ends) <= here_out + 1e-9
                free = self.world.obstacle_free(starts, ends) & inside
                if not free.any():
                    # Already within the safety radius of a building (a tracked path strays
                    # by a metre or two): every step from here touches the grown obstacle,
                    # so hovering would be for ever (a SITL UAV hovered 430 s). Steps that
                    # stay out of the buildings themselves, toward open space, lead out.
                    free = self._bare_world.obstacle_free(starts, ends) & inside
                if free.any():
                    d = np.hypot(ex - px[i], ey - py[i])
                    d[~free] = np.inf
                    j = int(np.argmin(d))
                    return UnicycleCommand(float(speeds[j]), float(rates[j]))
        return UnicycleCommand(0.0, 0.0)

    def _avoid_command(self, own: VehicleState, fleet: FleetView,
                       close: tuple[int, ...]) -> UnicycleCommand:
        """Among the valid controls, the one that, held over the look-ahead while the UAVs we
        give way to hold their velocities, keeps the largest minimum distance from them (ties:
        the first, i.e. the fastest forward turn)."""
        speeds, rates, ok = self._valid_controls(own)
        if not ok.any():
            return self._escape_command(own)
        n = len(speeds)
        times = np.arange(1, int(math.ceil(self.avoid_lookahead_s / AVOID_SAMPLE_S)) + 1) \
            * AVOID_SAMPLE_S
        clearance = np.full(n, np.inf)
        for tau in times:
            ex, ey, _ = move_many(np.full(n, own.east_m), np.full(n, own.north_m),
                                  np.full(n, own.heading_rad), speeds, rates, float(tau))
            for p in fleet.peers:
                if p.uav_id in close:
                    px = p.east_m + p.speed_m_s * tau * math.cos(p.heading_rad)
                    py = p.north_m + p.speed_m_s * tau * math.sin(p.heading_rad)
                    clearance = np.minimum(clearance, np.hypot(ex - px, ey - py))
        clearance[~ok] = -np.inf
        # Clearance beyond the aim is worth nothing more: among the controls that keep it, the
        # one that departs least from flying on (forward, least turn); if none keeps it, the
        # one that keeps the most.
        aim_m = AVOID_CLEARANCE_FACTOR * self.settings.d_safe_m
        kept = np.flatnonzero(clearance >= aim_m)
        if len(kept):
            i = min(kept, key=lambda j: (speeds[j] <= 0, abs(rates[j]), -speeds[j]))
        else:
            i = int(np.argmax(clearance))
        return UnicycleCommand(float(speeds[i]), float(rates[i]))

    def _out(self, command: UnicycleCommand, events: list[NavEvent]) -> NavigatorOutput:
        return NavigatorOutput(command, tuple(events), self.state.mode, self.state.nn)


def uav_rng(seed: int, uav_id: int) -> np.random.Generator:
    """The random stream of one UAV's planner in a run of `seed`: the same in the in-process
    simulator and in the onboard service, so both harnesses plan from the same draws."""
    return np.random.default_rng([seed, uav_id])


def avoid_lookahead_s(speed_m_s: float, yaw_rate_rad_s: float, d_safe_m: float,
                      step_s: float) -> float:
    """How far ahead the give-way looks: the time a turn at full rate takes to move d_safe
    sideways off the current course, plus two navigator steps of reaction (the peer's state is
    up to a step old and the give-way acts from the next step)."""
    if speed_m_s <= 0.0 or yaw_rate_rad_s <= 0.0:
        return 2.0 * step_s
    turn_radius_m = speed_m_s / yaw_rate_rad_s
    if d_safe_m >= 2.0 * turn_radius_m:
        turn_s = math.pi / yaw_rate_rad_s
    else:
        turn_s = math.acos(1.0 - d_safe_m / turn_radius_m) / yaw_rate_rad_s
    return turn_s + 2.0 * step_s


def closest_approach_m(own: VehicleState, peer: PeerView, horizon_s: float) -> float:
    """Least distance between two UAVs over [0, horizon] if both hold their velocity."""
    rx, ry = peer.east_m - own.east_m, peer.north_m - own.north_m
    vx = peer.speed_m_s * math.cos(peer.heading_rad) - own.speed_m_s * math.cos(own.heading_rad)
    vy = peer.speed_m_s * math.sin(peer.heading_rad) - own.speed_m_s * math.sin(own.heading_rad)
    vv = vx * vx + vy * vy
    tau = 0.0 if vv <= 0.0 else min(max(-(rx * vx + ry * vy) / vv, 0.0), horizon_s)
    return math.hypot(rx + vx * tau, ry + vy * tau)


def _expected_position(point, t_s: float) -> tuple[float, float]:
    """Where the plan puts the UAV at t (within the step that starts at `point`)."""
    dt = max(0.0, t_s - point.t_s)
    x, y, _ = move(point.east_m, point.north_m, point.heading_rad, point.speed_m_s,
                   point.yaw_rate_rad_s, dt)
    return x, y


def _count(stats: NavigatorStats, plans: Sequence[InterceptPlan],
           elapsed_s: float) -> NavigatorStats:
    """Add one planner call (one tree, one plan per target) to the stats."""
    found = sum(p.found for p in plans)
    return replace(stats, plans=stats.plans + len(plans), found=stats.found + found,
                   failures=stats.failures + len(plans) - found,
                   nodes=stats.nodes + max((p.nodes for p in plans), default=0),
                   plan_times_s=stats.plan_times_s + tuple(p.plan_time_s for p in plans),
                   decision_times_s=stats.decision_times_s + (elapsed_s,))
