"""The scenario: a typed, frozen, fully resolved description of one mission.

Loading and validating YAML lives in `autonomy.scenario_load`; everything else takes these
objects. Lengths are metres in the local east/north frame (x = east, y = north) around
`origin`; angles are radians unless the name says `_deg`; times are seconds from mission start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from autonomy.energy import PowerModel, SolarPanel


@dataclass(frozen=True)
class GeoOrigin:
    """Geographic point that the local frame's (0, 0, 0) sits on (WGS-84, alt above MSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


@dataclass(frozen=True)
class Area:
    """The rectangle D of eq. 2 in local metres."""

    east_min_m: float
    east_max_m: float
    north_min_m: float
    north_max_m: float

    def contains(self, east_m: float, north_m: float) -> bool:
        return (self.east_min_m <= east_m <= self.east_max_m
                and self.north_min_m <= north_m <= self.north_max_m)

    @property
    def width_m(self) -> float:
        return self.east_max_m - self.east_min_m

    @property
    def height_m(self) -> float:
        return self.north_max_m - self.north_min_m


@dataclass(frozen=True)
class SunState:
    """Sun direction at one instant. Azimuth is a compass bearing (clockwise from north)."""

    azimuth_rad: float
    elevation_rad: float

    @property
    def toward_sun_enu(self) -> tuple[float, float, float]:
        """Unit vector from the ground toward the sun, in (east, north, up)."""
        ce = math.cos(self.elevation_rad)
        return (math.sin(self.azimuth_rad) * ce, math.cos(self.azimuth_rad) * ce,
                math.sin(self.elevation_rad))


@dataclass(frozen=True)
class SunSpec:
    """Either a fixed sun (the paper's case: `fixed` set) or a date-time + place.

    With `start_utc_iso` the sun position is computed at the scenario origin; if `varying`
    it is recomputed along the mission every `update_period_s`, else held at the start value.
    """

    fixed: SunState | None = None
    start_utc_iso: str | None = None
    varying: bool = False
    update_period_s: float = 60.0


@dataclass(frozen=True)
class Building:
    """A vertical prism (eq. 7): a simple polygon footprint (with optional holes) and a height."""

    id: str
    footprint_m: tuple[tuple[float, float], ...]
    height_m: float
    holes_m: tuple[tuple[tuple[float, float], ...], ...] = ()


@dataclass(frozen=True)
class Pose:
    east_m: float
    north_m: float
    heading_rad: float = 0.0


@dataclass(frozen=True)
class UavSpec:
    id: int
    start: Pose
    max_speed_m_s: float = 10.0
    max_yaw_rate_rad_s: float = 0.5
    footprint_radius_m: float = 50.0          # R of eq. 6 (given directly or from alpha)
    battery_capacity_j: float = 100.0 * 3600.0  # Q_max
    initial_energy_j: float | None = None      # None: starts full (the paper's assumption)
    solar: SolarPanel = field(default_factory=SolarPanel)
    power: PowerModel = field(default_factory=PowerModel)

    @property
    def start_energy_j(self) -> float:
        return self.battery_capacity_j if self.initial_energy_j is None else self.initial_energy_j


@dataclass(frozen=True)
class Waypoint:
    t_s: float
    east_m: float
    north_m: float


@dataclass(frozen=True)
class TargetSpec:
    """A ground target with a known trajectory: timed waypoints, piecewise linear in time.

    Before the first waypoint the target waits at it; after the last it stays there.
    """

    id: int
    waypoints: tuple[Waypoint, ...]


@dataclass(frozen=True)
class PlannerSettings:
    """Alg. 1-3 settings. The planner issue owns the meaning of each; defaults are documented
    in docs/scenario.md."""

    step_s: float = 1.0                 # delta of Alg. 1
    horizon_s: float = 200.0            # T0: how far ahead the target's trajectory is predicted
    max_nodes: int = 3000               # node budget per intercept plan
    deadline_s: float = 0.5             # wall-clock budget per intercept plan (CPU time)
    goal_bias: float = 0.2              # probability of sampling the target's predicted position
    safety_radius_m: float = 5.0        # clearance kept from buildings taller than z
    shadow_margin_m: float = 3.0        # clearance kept from shadows when planning (a tracked
                                        # path deviates from the plan by ~1-2 m)
    uncertainty: str = "linear"         # gamma(t): "linear", "quadratic", "step"
    sigma_s: float = 0.0                # gamma is zero for sigma seconds after a visit
    speed_policy: str = "v_opt"         # "v_opt" (the paper's energy rule) or "v_max"
    policy: str = "nn_lambda"           # "nn_lambda", "nn_distance", "max_gamma", "random",
                                        # "rollout", "rollout_planned"
    d_safe_m: float = 20.0              # inter-UAV separation rule of section 4.4
    shadow_rule: str = "no_margin"      # "no_margin" (paper) or "energy_margin" (beyond-paper)
    energy_reserve_j: float = 0.0       # with "energy_margin": battery kept at T
    # policy "rollout" (beyond the paper): targets looked ahead, and the factor by which a real
    # path is taken to be longer than the straight line in its time estimates.
    rollout_depth: int = 3
    rollout_detour: float = 1.3
    # Beyond the paper (section 6): "known" trajectories, or "position_only": the planner sees a
    # target only under a camera and in the position fixes it broadcasts every
    # `target_fix_period_s` (0: camera only), and predicts its motion (autonomy.predict).
    target_knowledge: str = "known"
    target_fix_period_s: float = 10.0
    # Beyond the paper's timing (autonomy.ahead): the decision that follows a visit is made
    # while flying toward it, from the plan's end; false (the default) decides at the survey,
    # as the paper. Off by default: measured, it bought nothing in-process and flew worse in
    # SITL (docs/results.md, docs/performance.md).
    plan_ahead: bool = False
    # Beyond the paper: Alg. 1's steer and pursuit take a reverse step (the paper's negative
    # speed, "for some sharp turns") only when it ends this much closer than the best forward
    # one; 0 treats +v and -v alike, as the paper's control set does.
    reverse_penalty_m: float = 5.0


@dataclass(frozen=True)
class Scenario:
    name: str
    origin: GeoOrigin
    area: Area
    altitude_m: float                   # z: flight altitude above ground
    duration_s: float                   # T
    seed: int
    sun: SunSpec
    buildings: tuple[Building, ...]
    uavs: tuple[UavSpec, ...]
    targets: tuple[TargetSpec, ...]
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    source_file: str | None = None
