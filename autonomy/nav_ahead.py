"""Plan-ahead for the navigator (docs/planner.md, "Plan-ahead"): the follow-up decision made
while the current plan is flown, its offer, and its take-over at the survey. A mixin of
`autonomy.navigator.Navigator`, whose state and Alg. 2/3 decision it uses. Pure."""

from __future__ import annotations

from dataclasses import replace
from typing import Mapping, Sequence

from autonomy import ahead
from autonomy.choice import RANKED_POLICIES, choose
from autonomy.nav_types import (FleetView, Mode, NavEvent, NavigatorState, NavigatorStats,
                                TargetView, count_call as _count)
from autonomy.rrt import InterceptPlan
from autonomy.vehicle import UnicycleCommand, VehicleState


class PlanAhead:
    """The plan-ahead half of the navigator's public protocol (`needs_preparation`, `prepare`,
    `offer`, `will_plan`)."""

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
