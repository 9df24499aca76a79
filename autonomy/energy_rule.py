"""The energy-margin rule (planner.shadow_rule "energy_margin"): a plan may cross shadow when
the battery predicted at the mission's end still holds the reserve. Pure."""

from __future__ import annotations

import math

import numpy as np

from autonomy.rrt import InterceptPlan, arc_coefficients
from autonomy.scenario import PlannerSettings
from autonomy.vehicle import VehicleModel, VehicleState

# Points per step at which the energy-margin rule asks whether the arc is sunlit.
SUN_SAMPLES = 4


class EnergyRule:
    """The energy-margin rule of one navigator (its world, vehicle, planner settings, cruise
    speed and the mission's end, None if it was not told)."""

    def __init__(self, world, model: VehicleModel, settings: PlannerSettings,
                 speed_m_s: float, mission_end_s: float | None) -> None:
        self.world = world
        self.model = model
        self.settings = settings
        self.speed_m_s = speed_m_s
        self.mission_end_s = mission_end_s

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
            out_s = self.time_to_sun_s(last.east_m, last.north_m, t_end)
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

    def time_to_sun_s(self, east_m: float, north_m: float, t_s: float) -> float:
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
