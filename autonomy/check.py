"""Feasibility report of a scenario: eq. 15 per UAV, shadow coverage of D, building counts.

Pure: takes a validated `Scenario`, returns a frozen report; `sunpatrol check` prints it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from autonomy.energy import mission_margin_j
from autonomy.scenario import Scenario, UavSpec
from autonomy.sun import sun_at
from autonomy.world import World

SHADOW_SAMPLES = 25                 # instants at which a moving sun's shadow share is measured


@dataclass(frozen=True)
class UavEnergy:
    """Eq. 15 for one UAV, charged at the planner's cruise speed: with `speed_policy: v_opt` the
    least power reachable within |v| <= V_max (P is unimodal, so P(min(v_opt, V_max)); with the
    defaults v_opt = 10.21 m/s), with `v_max` P(V_max)."""

    uav_id: int
    v_opt_m_s: float
    p_opt_w: float
    cruise_speed_m_s: float         # min(v_opt, V_max), or V_max with speed_policy v_max
    cruise_power_w: float           # P(cruise speed): what eq. 15 charges for T seconds
    hover_power_w: float
    initial_energy_j: float
    best_case_harvest_j: float      # integral of eta A G sin(elev) over [0, T], always sunlit
    consumption_j: float            # T * cruise power
    margin_j: float                 # eq. 15 left side
    feasible: bool


@dataclass(frozen=True)
class CheckReport:
    scenario: str
    source_file: str | None
    duration_s: float
    altitude_m: float
    area_m2: float
    sun_fixed: bool
    sun_azimuth_deg_start: float
    sun_elevation_deg_start: float
    buildings_total: int
    buildings_obstacles: int        # taller than z: the UAVs must fly around them
    shadow_fraction_start: float    # of D at altitude z at t = 0
    shadow_fraction_max: float      # over up to SHADOW_SAMPLES instants of the mission
    n_targets: int
    uavs: tuple[UavEnergy, ...]

    @property
    def feasible(self) -> bool:
        return bool(self.uavs) and all(u.feasible for u in self.uavs)

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why the scenario is infeasible (empty when feasible)."""
        if not self.uavs:
            return ("the scenario has no UAVs",)
        return tuple(f"UAV {u.uav_id}: eq. 15 margin {u.margin_j / 1000.0:.1f} kJ <= 0 "
                     f"(initial {u.initial_energy_j / 1000.0:.1f} kJ + best-case harvest "
                     f"{u.best_case_harvest_j / 1000.0:.1f} kJ < T * P = "
                     f"{u.consumption_j / 1000.0:.1f} kJ)"
                     for u in self.uavs if not u.feasible)

    def to_json(self) -> dict:
        out = asdict(self)
        out["feasible"] = self.feasible
        out["reasons"] = list(self.reasons)
        return out


def sun_sample_times(scenario: Scenario) -> list[tuple[float, float]]:
    """(start, length) of the intervals over which `sun_at` holds the sun constant."""
    spec, duration = scenario.sun, scenario.duration_s
    if spec.fixed is not None or not spec.varying:
        return [(0.0, duration)]
    period = spec.update_period_s
    n = max(1, int(math.ceil(duration / period)))  # T = 5e-324 s: T / period underflows to 0
    return [(k * period, min(period, duration - k * period)) for k in range(n)]


def best_case_harvest_j(uav: UavSpec, scenario: Scenario) -> float:
    """The integral in eq. 15: harvest over [0, T] as if always sunlit; exact for the
    piecewise-constant sun that the simulation uses."""
    total = 0.0
    for start, length in sun_sample_times(scenario):
        el = sun_at(scenario.sun, scenario.origin, start).elevation_rad
        total += uav.solar.power_w(el, True) * length
    return total


def uav_energy(uav: UavSpec, scenario: Scenario) -> UavEnergy:
    v_opt, p_opt = uav.power.optimal()
    # The speed the planner flies at (autonomy.rrt.cruise_speed_m_s): the paper's v_opt rule,
    # capped by V_max, or V_max itself.
    if scenario.planner.speed_policy == "v_max":
        cruise = uav.max_speed_m_s
    else:
        cruise = min(v_opt, uav.max_speed_m_s)
    cruise_w = uav.power.power_w(cruise)
    harvest = best_case_harvest_j(uav, scenario)
    margin = mission_margin_j(uav.start_energy_j, harvest, scenario.duration_s, cruise_w)
    return UavEnergy(uav.id, v_opt, p_opt, cruise, cruise_w, uav.power.hover_power_w,
                     uav.start_energy_j, harvest, scenario.duration_s * cruise_w, margin,
                     margin > 0.0)


def check_scenario(scenario: Scenario) -> CheckReport:
    world = World.from_scenario(scenario)
    sun0 = sun_at(scenario.sun, scenario.origin, 0.0)
    starts = [start for start, _ in sun_sample_times(scenario)]
    # Shadow unions cost milliseconds each: a long mission is sampled, not swept.
    picks = np.unique(np.linspace(0, len(starts) - 1, min(len(starts), SHADOW_SAMPLES)).round())
    fractions = [world.shadow_fraction(starts[int(k)]) for k in picks]
    z = scenario.altitude_m
    return CheckReport(
        scenario=scenario.name,
        source_file=scenario.source_file,
        duration_s=scenario.duration_s,
        altitude_m=z,
        area_m2=scenario.area.width_m * scenario.area.height_m,
        sun_fixed=scenario.sun.fixed is not None,
        sun_azimuth_deg_start=math.degrees(sun0.azimuth_rad),
        sun_elevation_deg_start=math.degrees(sun0.elevation_rad),
        buildings_total=len(scenario.buildings),
        buildings_obstacles=sum(1 for b in scenario.buildings if b.height_m >= z),
        shadow_fraction_start=fractions[0],
        shadow_fraction_max=max(fractions),
        n_targets=len(scenario.targets),
        uavs=tuple(uav_energy(u, scenario) for u in scenario.uavs),
    )


def render_text(r: CheckReport) -> str:
    sun = "fixed" if r.sun_fixed else "computed"
    lines = [
        f"scenario {r.scenario}" + (f" ({r.source_file})" if r.source_file else ""),
        f"  T = {r.duration_s:g} s, z = {r.altitude_m:g} m, area D = {r.area_m2 / 1e6:.3f} km^2, "
        f"{r.n_targets} targets",
        f"  sun ({sun}) at t = 0: azimuth {r.sun_azimuth_deg_start:.1f} deg, elevation "
        f"{r.sun_elevation_deg_start:.1f} deg",
        f"  buildings: {r.buildings_total} total, {r.buildings_obstacles} taller than z "
        f"(obstacles)",
        f"  shadow at z: {100.0 * r.shadow_fraction_start:.1f} % of D at t = 0"
        + ("" if r.sun_fixed else f", up to {100.0 * r.shadow_fraction_max:.1f} % over T"),
    ]
    for u in r.uavs:
        lines.append(
            f"  UAV {u.uav_id}: v_opt {u.v_opt_m_s:.2f} m/s, P_opt {u.p_opt_w:.1f} W"
            + ("" if u.cruise_speed_m_s == u.v_opt_m_s else
               f"; cruise at {u.cruise_speed_m_s:g} m/s: P = {u.cruise_power_w:.1f} W")
            + f", hover {u.hover_power_w:.1f} W")
        lines.append(
            f"    eq. 15: initial {u.initial_energy_j / 1000.0:.1f} kJ + best-case harvest "
            f"{u.best_case_harvest_j / 1000.0:.1f} kJ - T*P {u.consumption_j / 1000.0:.1f} kJ "
            f"= margin {u.margin_j / 1000.0:+.1f} kJ: {'feasible' if u.feasible else 'INFEASIBLE'}")
    if r.feasible:
        lines.append("feasible")
    else:
        lines.append("infeasible: " + "; ".join(r.reasons))
    return "\n".join(lines)
