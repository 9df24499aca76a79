"""The navigator's Alg. 1 calls (autonomy.rrt.plan_intercepts) with its motion checks: the fast
check with the exact one as fallback at a doubtful start, and under the energy-margin rule a
first plan without the shadow constraint, kept only if the battery affords it. Pure."""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Sequence

import numpy as np

from autonomy.energy_rule import EnergyRule
from autonomy.rrt import InterceptPlan, MotionCheck, PlanStatus, is_valid, plan_intercepts
from autonomy.scenario import PlannerSettings
from autonomy.trajectory import Trajectory
from autonomy.vehicle import VehicleModel, VehicleState


class Planning:
    """One navigator's planner calls: its world, vehicle, footprint radius, settings, clock and
    cruise speed; the motion check in use and the exact one; the buildings-only pair (None
    unless `margin_rule`) and the energy-margin rule."""

    def __init__(self, world, model: VehicleModel, radius_m: float, settings: PlannerSettings,
                 clock: Callable[[], float], speed_m_s: float, check: MotionCheck,
                 exact: MotionCheck, margin_rule: bool, free: MotionCheck | None,
                 free_exact: MotionCheck | None, energy: EnergyRule) -> None:
        self.world = world
        self.model = model
        self.radius_m = radius_m
        self.settings = settings
        self.clock = clock
        self.speed_m_s = speed_m_s
        self.check = check
        self.exact = exact
        self.margin_rule = margin_rule
        self.free = free
        self.free_exact = free_exact
        self.energy = energy

    def plans(self, own: VehicleState, trajectories: Sequence[Trajectory],
              rng: np.random.Generator) -> tuple[InterceptPlan, ...]:
        """Alg. 1 to every trajectory from the current state, one shared tree. With the
        energy-margin rule, first without the shadow constraint; a target whose shadow-crossing
        plan the battery cannot afford is planned again in sun only."""
        if not self.margin_rule:
            return self.plan_with(self.check, self.exact, own, trajectories, rng)
        free = self.plan_with(self.free, self.free_exact, own, trajectories, rng)
        good = [p.found and self.energy.affordable(p, own) for p in free]
        redo = [tr for tr, g in zip(trajectories, good) if not g]
        sunny = iter(self.plan_with(self.check, self.exact, own, redo, rng) if redo else ())
        return tuple(p if g else next(sunny) for p, g in zip(free, good))

    def plan_with(self, check: MotionCheck, exact: MotionCheck, own: VehicleState,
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

    def rest_valid(self, plan: InterceptPlan, t_s: float, may_shade: bool = False,
                   own: VehicleState | None = None) -> bool:
        """Does the rest of the path (from the step containing t) pass the motion check -- the
        sun-only one, or for a plan that may cross shadow the buildings-only one plus the
        energy-margin rule from `own`'s battery?"""
        rest = [p for p in plan.path[:-1] if p.t_s + plan.step_s > t_s]
        if not rest:
            return True
        a = np.array([[p.east_m, p.north_m, p.heading_rad, p.speed_m_s, p.yaw_rate_rad_s,
                       p.t_s] for p in rest])
        check = self.free if may_shade else self.check
        ok = is_valid(check, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5],
                      plan.step_s)
        if not ok.all():
            return False
        if may_shade and own is not None:
            return self.energy.affordable(replace(plan, path=tuple(rest) + plan.path[-1:]), own)
        return True

    def crosses_shadow(self, plan: InterceptPlan, t_s: float) -> bool:
        return self.margin_rule and plan.found and not self.rest_valid(plan, t_s)
