"""Plan-ahead (beyond the paper's timing, not its algorithm): the Alg. 2/3 decision that follows
a visit is computed while the UAV still flies toward that visit, so that no decision ever
stops the vehicle.

The paper decides at the moment the NN is surveyed, from where the UAV is then. In-process,
time stands still while the planner runs; on a companion computer it does not, and a decision
of 0.3 s of CPU at a SITL speed-up of 20 is 6 s of vehicle time. Section 4 of the paper itself
suggests computing the next plans before the current intercept ends. Here:

1. right after a plan to the NN is fixed, the decision that follows it is prepared: from the
   plan's own end (the intercept vertex: its pose and time, `start_of`), with the fleet view of
   that moment in which the NN is taken as visited at the intercept time (`assumed_view`);
2. when the NN is surveyed, the prepared decision is taken over if it still holds
   (`usable`): it was made for the plan being flown, the survey came no later than the
   intercept time, and nobody has visited or claimed the prepared NN since;
3. the new plan is flown as the rest of the old one followed by the new one (`bridge`), one
   continuous path on the same step grid, so the tracker never sees a jump. A survey that
   comes a moment after the intercept vertex (the navigator then extends the pursuit; the
   preparation is kept for the extension) starts the new path then, not at the vertex.

A prepared decision that does not hold is dropped, and the decision is made then, as the
paper does. Both harnesses (the in-process simulator and the onboard service) use the same
functions through `Navigator.prepare` / `Navigator.offer`; `planner.plan_ahead: false` keeps
the paper's timing. Pure: no clock, no I/O; the rng comes in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Mapping

from autonomy.choice import Scored
from autonomy.rrt import InterceptPlan
from autonomy.trajectory import Trajectory
from autonomy.vehicle import VehicleState, move

if TYPE_CHECKING:
    from autonomy.navigator import NavigatorState

# How far past the intercept vertex a survey may come for the prepared decision to hold: the
# vertex is where Alg. 1 saw the target; coverage is judged on the harness's own tick (0.25 s
# in-process; on board a telemetry batch, plus the planner's lead over the last report), and
# a tracked path lags its plan by a second or so (then the navigator extends the pursuit
# and keeps the preparation). Two Alg. 1 steps: the new path then starts late by as much
# (`bridge`), from a vertex the UAV is at most about 20 m from.
LATE_SURVEY_S = 2.0
# A UAV farther than this from where the bridged path has it gets a fresh plan to the chosen
# target instead: the planner's grid keeps about 1-2 m more than the safety radius from
# walls, so an offset of a few metres is what a path near a wall can absorb.
ADOPT_TOLERANCE_M = 3.0


@dataclass(frozen=True)
class PreparedDecision:
    """The decision that follows the visit `after` ends in, made ahead of time."""

    after: InterceptPlan                  # the plan whose intercept it follows
    from_s: float                         # its start: that plan's intercept time
    start: VehicleState                   # the predicted state there
    basis_last_visit_s: Mapping[int, float]   # the shared last visits it was made with
    decided: "NavigatorState"             # what the decision led to (stats: its own cost)
    plans: tuple[InterceptPlan, ...]      # one per candidate, from `start`
    tracks: Mapping[int, Trajectory]      # the predictions the plans were made against

    @property
    def plan(self) -> InterceptPlan | None:
        plan = self.decided.plan
        return plan if plan is not None and plan.found else None

    @property
    def nn(self) -> int | None:
        return self.decided.nn if self.plan is not None else None

    def detail_line(self) -> str:
        """For logs: the candidates planned and which were found."""
        return " ".join(f"{p.target_id}:{'L=%.0f' % p.length_m if p.found else p.status.value}"
                        for p in self.plans) or "no candidate"


def start_of(plan: InterceptPlan, own: VehicleState) -> VehicleState | None:
    """Where and when the plan puts the UAV at its intercept vertex (None without one). The
    energy is today's: the decision's energy rule then errs on the side of the reserve only
    as much as the leg costs, which the next decision sees again."""
    if not plan.found or plan.intercept_t_s is None or not plan.path:
        return None
    end = plan.path[-1]
    return replace(own, t_s=float(plan.intercept_t_s), east_m=end.east_m, north_m=end.north_m,
                   heading_rad=end.heading_rad, speed_m_s=0.0, yaw_rate_rad_s=0.0)


def assumed_last_visits(last_visit_s: Mapping[int, float], nn: int,
                        at_s: float) -> dict[int, float]:
    """The shared last visits as they will be when the NN is surveyed at `at_s`."""
    out = dict(last_visit_s)
    out[nn] = max(at_s, out.get(nn, at_s))
    return out


def holds(prepared: PreparedDecision, plan: InterceptPlan | None, t_s: float) -> bool:
    """Was it made for the plan being flown, and did the survey come by that plan's end?"""
    return prepared.after is plan and t_s <= prepared.from_s + LATE_SURVEY_S


def unchanged_choice(prepared: PreparedDecision, last_visit_s: Mapping[int, float],
                     claims: Mapping[int, int | None], own_id: int) -> Scored | None:
    """The prepared choice itself, if nobody visited or claimed it since (a visit changes its
    gamma; a smaller id's claim takes it)."""
    nn, plan = prepared.nn, prepared.plan
    if nn is None or plan is None:
        return None
    if last_visit_s.get(nn) != prepared.basis_last_visit_s.get(nn):
        return None
    if any(c == nn and uid < own_id for uid, c in claims.items()):
        return None
    return Scored(nn, plan, 0.0, 0.0)


def starts_at(plan: InterceptPlan, own: VehicleState, tolerance_m: float) -> bool:
    """Does the path have the UAV within `tolerance_m` of where it is at its time?"""
    point = plan.point_at(own.t_s)
    if point is None:
        point = plan.path[0] if plan.path and own.t_s < plan.start_t_s else None
    if point is None:
        return False
    dt = max(0.0, own.t_s - point.t_s)
    x, y, _ = move(point.east_m, point.north_m, point.heading_rad, point.speed_m_s,
                   point.yaw_rate_rad_s, dt)
    return math.hypot(own.east_m - x, own.north_m - y) <= tolerance_m


def bridge(old: InterceptPlan, new: InterceptPlan, t_s: float) -> InterceptPlan:
    """The new plan as the path to fly from t on. Surveyed before the old plan's end: what is
    left of the old path from the step containing t, then the new one; both share the step
    grid (the new one starts at the old one's intercept vertex), so `point_at` reads one path
    across the switch. Surveyed after it: the new path as it is, started now instead of at
    the vertex (the UAV, just in view of the old target, is about there; a path started in
    the past would leave the tracker trailing it by the lateness for the whole leg, as a SITL
    run at x20 showed)."""
    late_s = t_s - new.start_t_s
    if late_s > 0.0:
        shifted = tuple(replace(p, t_s=p.t_s + late_s) for p in new.path)
        return replace(new, path=shifted, intercept_t_s=new.intercept_t_s + late_s)
    rest = tuple(p for p in old.path[:-1]
                 if p.t_s + old.step_s > t_s and p.t_s < new.start_t_s)
    return replace(new, path=rest + new.path)
