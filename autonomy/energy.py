"""Energy model: propulsion power P(v) (eq. 4), solar harvest (eq. 3), battery (eq. 5, 10, 15).

Pure functions over frozen parameter objects; no clock reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache


@dataclass(frozen=True)
class PowerModel:
    """Rotary-wing propulsion power, eq. 4, with the parameters of Zeng, Xu & Zhang 2019."""

    blade_profile_power_w: float = 79.86     # lambda_0
    induced_power_w: float = 88.63           # lambda_1
    tip_speed_m_s: float = 120.0             # U_tip
    mean_induced_velocity_m_s: float = 4.03  # mu (mean rotor induced velocity in hover)
    fuselage_drag_ratio: float = 0.6         # kappa
    air_density_kg_m3: float = 1.225         # rho
    rotor_solidity: float = 0.05             # s
    rotor_disc_area_m2: float = 0.503        # S

    def power_w(self, speed_m_s: float) -> float:
        """P(v) of eq. 4; symmetric in v because the paper lets the UAV fly backwards."""
        v2 = speed_m_s * speed_m_s
        mu2 = self.mean_induced_velocity_m_s ** 2
        blade = self.blade_profile_power_w * (1.0 + 3.0 * v2 / self.tip_speed_m_s ** 2)
        parasite = (0.5 * self.air_density_kg_m3 * self.fuselage_drag_ratio * self.rotor_solidity
                    * self.rotor_disc_area_m2 * abs(speed_m_s) ** 3)
        induced = self.induced_power_w * math.sqrt(
            math.sqrt(1.0 + v2 * v2 / (4.0 * mu2 * mu2)) - v2 / (2.0 * mu2))
        return blade + parasite + induced

    @property
    def hover_power_w(self) -> float:
        return self.power_w(0.0)

    def optimal(self) -> tuple[float, float]:
        """(v_opt, P_opt): the speed of minimum power and that power (section 4.1)."""
        return _optimal_speed(self)


@lru_cache(maxsize=64)
def _optimal_speed(model: PowerModel) -> tuple[float, float]:
    # P(v) is unimodal on [0, v_hi] (section 4.1, Fig. 3): golden-section search, then the
    # bracket is narrow enough (1e-9 m/s) that the result is exact for every practical use.
    lo, hi = 0.0, 60.0
    inv_phi = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - inv_phi * (hi - lo), lo + inv_phi * (hi - lo)
    fa, fb = model.power_w(a), model.power_w(b)
    while hi - lo > 1e-9:
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - inv_phi * (hi - lo)
            fa = model.power_w(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + inv_phi * (hi - lo)
            fb = model.power_w(b)
    v = 0.5 * (lo + hi)
    return v, model.power_w(v)


@dataclass(frozen=True)
class SolarPanel:
    """A level panel on top of the UAV (eq. 3 with an irradiance term)."""

    efficiency: float = 0.2                  # eta
    area_m2: float = 0.5                     # A
    irradiance_w_m2: float = 1000.0          # G, normal to the sun's rays

    def power_w(self, sun_elevation_rad: float, sunlit: bool = True) -> float:
        """eta * A * G * cos(incidence) * b(t); for a level panel cos(incidence) = sin(elev)."""
        if not sunlit or sun_elevation_rad <= 0.0:
            return 0.0
        return self.efficiency * self.area_m2 * self.irradiance_w_m2 * math.sin(sun_elevation_rad)


def charge(energy_j: float, power_in_w: float, power_out_w: float, dt_s: float,
           capacity_j: float) -> float:
    """Battery after dt (eq. 10), clamped to [0, Q_max]."""
    return min(capacity_j, max(0.0, energy_j + (power_in_w - power_out_w) * dt_s))


def mission_margin_j(initial_energy_j: float, best_case_harvest_j: float, duration_s: float,
                     optimal_power_w: float) -> float:
    """Left side of eq. 15: positive when the mission is feasible at v_opt in full sun."""
    return initial_energy_j + best_case_harvest_j - duration_s * optimal_power_w
