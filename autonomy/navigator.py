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

import math
import time
from dataclasses import replace
from typing import Callable, Mapping, Sequence

import numpy as np

from autonomy.choice import (RANKED_POLICIES, Estimate, candidates, choose, choose_ranked, partition,
                             rollout_ranking, uncertainty)
from autonomy.energy_rule import SUN_SAMPLES, EnergyRule
from autonomy.nav_ahead import PlanAhead
from autonomy.nav_plans import Planning
from autonomy.nav_types import (EventKind, FleetView, Mode, NavEvent, NavigatorConfig,
                                NavigatorOutput, NavigatorState, NavigatorStats, PeerView,
                                TargetView, count_call as _count)
from autonomy.plan_grid import GridMotionCheck, GridSource
from autonomy.rrt import InterceptPlan, MotionCheck, WorldMotionCheck, cruise_speed_m_s
from autonomy.safe_flight import (AVOID_CLEARANCE_FACTOR, AVOID_SAMPLE_S, SafeFlight,
                                  avoid_lookahead_s, closest_approach_m)
from autonomy.scenario import PlannerSettings
from autonomy.trajectory import Trajectory
from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState, move

__all__ = ["AVOID_CLEARANCE_FACTOR", "AVOID_SAMPLE_S", "PATH_ENDED", "SUN_SAMPLES", "EventKind",
           "FleetView", "Mode", "NavEvent", "Navigator", "NavigatorConfig", "NavigatorOutput",
           "NavigatorState", "NavigatorStats", "PeerView", "TargetView", "avoid_lookahead_s",
           "closest_approach_m", "uav_rng"]

# The replan reason of a path that reached its intercept vertex without the survey.
PATH_ENDED = "path ended without a visit"


class Navigator(PlanAhead):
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
        self.safety = SafeFlight(world, self.check, model, settings, self.speed_m_s,
                                 self.avoid_lookahead_s)
        self.energy = EnergyRule(world, model, settings, self.speed_m_s, mission_end_s)
        self.planning = Planning(world, model, self.radius_m, settings, clock, self.speed_m_s,
                                 self.check, self._exact, self.margin_rule, self._free,
                                 self._free_exact, self.energy)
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
        return self.planning.plans(own, [trajectory], self.rng)[0]

    def _plans(self, own: VehicleState, trajectories: Sequence[Trajectory],
               rng: np.random.Generator) -> tuple[InterceptPlan, ...]:
        return self.planning.plans(own, trajectories, rng)

    def affordable(self, plan: InterceptPlan, own: VehicleState) -> bool:
        """Energy-margin rule (autonomy.energy_rule): the predicted battery at the mission's
        end (or at the plan's end when the navigator was not told the mission's end) holds
        `energy_reserve_j`."""
        return self.energy.affordable(plan, own)

    def predicted_final_j(self, plan: InterceptPlan, own: VehicleState) -> float:
        """The battery at T if the UAV flies `plan` from `own`'s energy (EnergyRule)."""
        return self.energy.predicted_final_j(plan, own)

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
        return self.planning.rest_valid(plan, t_s, may_shade, own)

    def _crosses_shadow(self, plan: InterceptPlan, t_s: float) -> bool:
        return self.planning.crosses_shadow(plan, t_s)

    # --- safe flight (autonomy.safe_flight) -----------------------------------------------
    def _safe_command(self, own: VehicleState) -> UnicycleCommand:
        return self.safety.safe_command(own)

    def _escape_command(self, own: VehicleState) -> UnicycleCommand:
        return self.safety.escape_command(own)

    def _avoid_command(self, own: VehicleState, fleet: FleetView,
                       close: tuple[int, ...]) -> UnicycleCommand:
        return self.safety.avoid_command(own, fleet, close)


    def _out(self, command: UnicycleCommand, events: list[NavEvent]) -> NavigatorOutput:
        return NavigatorOutput(command, tuple(events), self.state.mode, self.state.nn)


def uav_rng(seed: int, uav_id: int) -> np.random.Generator:
    """The random stream of one UAV's planner in a run of `seed`: the same in the in-process
    simulator and in the onboard service, so both harnesses plan from the same draws."""
    return np.random.default_rng([seed, uav_id])


def _expected_position(point, t_s: float) -> tuple[float, float]:
    """Where the plan puts the UAV at t (within the step that starts at `point`)."""
    dt = max(0.0, t_s - point.t_s)
    x, y, _ = move(point.east_m, point.north_m, point.heading_rad, point.speed_m_s,
                   point.yaw_rate_rad_s, dt)
    return x, y
