"""A small city and simple pilots for the mission-simulator tests (not the real Navigator: these
test the simulator's bookkeeping independently of the planner)."""

from __future__ import annotations

import math

import numpy as np

from autonomy.mission import FleetView, PilotEvent, PilotOutput, PlannerStats
from autonomy.scenario import (Area, Building, GeoOrigin, Pose, Scenario, SunSpec, SunState,
                               TargetSpec, UavSpec, Waypoint)
from autonomy.vehicle import UnicycleCommand, wrap_angle


def small_city(n_uavs: int = 2, duration_s: float = 200.0, tall_m: float = 100.0) -> Scenario:
    """Two blocks: 'tall' (an obstacle and a shadow caster at z = 65 m unless `tall_m` <= 65)
    and 'low' (40 m: blocks camera LoS only)."""
    buildings = (
        Building("tall", ((100.0, 100.0), (200.0, 100.0), (200.0, 200.0), (100.0, 200.0)), tall_m),
        Building("low", ((300.0, 300.0), (380.0, 300.0), (380.0, 380.0), (300.0, 380.0)), 40.0),
    )
    starts = (Pose(0.0, 0.0, 0.0), Pose(500.0, 500.0, math.pi), Pose(0.0, 500.0, 0.0))
    uavs = tuple(UavSpec(i + 1, starts[i]) for i in range(n_uavs))
    targets = (
        TargetSpec(1, (Waypoint(0.0, 50.0, 400.0), Waypoint(500.0, 450.0, 400.0))),
        TargetSpec(2, (Waypoint(0.0, 400.0, 50.0), Waypoint(500.0, 400.0, 450.0))),
        TargetSpec(3, (Waypoint(0.0, 150.0, 250.0),)),
    )
    sun = SunSpec(fixed=SunState(math.radians(135.0), math.radians(40.0)))
    return Scenario("small", GeoOrigin(0.0, 0.0), Area(-50.0, 550.0, -50.0, 550.0), 65.0,
                    duration_s, 1, sun, buildings, uavs, targets)


class ChasePilot:
    """Flies straight at a claimed target (ignoring buildings), picks a new unclaimed one at
    random when its target is covered, with a random speed each tick. Randomness only from
    the given generator."""

    def __init__(self, scenario, world, trajectories, index, rng: np.random.Generator):
        self.trajectories = trajectories
        self.index = index
        self.rng = rng
        self._claim: int | None = None
        self.plans = 0

    @property
    def claim(self) -> int | None:
        return None if self._claim is None else self.trajectories[self._claim].target_id

    def stats(self) -> PlannerStats:
        return PlannerStats(self.plans, 0, self.plans, tuple(0.001 * (k + 1)
                                                             for k in range(self.plans)))

    def update(self, view: FleetView) -> PilotOutput:
        me = view.states[self.index]
        events = ()
        if self._claim is None or view.covered_by_me[self._claim]:
            taken = {c for i, c in enumerate(view.claims) if i != self.index and c is not None}
            free = [j for j, tr in enumerate(self.trajectories)
                    if tr.target_id not in taken and not view.covered_by_me[j]]
            self._claim = int(self.rng.choice(free)) if free else None
            self.plans += 1
            events = (PilotEvent("chose", self.claim, "random, pursuit"),)
        if self._claim is None:
            return PilotOutput(UnicycleCommand(5.0, 0.5), events)
        x, y = view.target_xy[self._claim]
        error = wrap_angle(math.atan2(y - me.north_m, x - me.east_m) - me.heading_rad)
        return PilotOutput(UnicycleCommand(float(self.rng.uniform(8.0, 10.0)), 2.0 * error),
                           events)


class StraightPilot:
    """Flies a fixed heading at a fixed speed: for collision and shadow bookkeeping."""

    def __init__(self, scenario, world, trajectories, index, rng):
        self._claim = None

    claim = property(lambda self: self._claim)

    def stats(self) -> PlannerStats:
        return PlannerStats()

    def update(self, view: FleetView) -> PilotOutput:
        return PilotOutput(UnicycleCommand(10.0, 0.0))
