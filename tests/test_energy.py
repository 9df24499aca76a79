"""Energy model against hand-computed figures: eq. 4 (hover, v_opt, P_opt), eq. 3 harvest,
eq. 10 clamping, eq. 15 margin, and the best-case harvest integral that `check` uses."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.check import best_case_harvest_j, uav_energy
from autonomy.energy import PowerModel, SolarPanel, charge, mission_margin_j
from autonomy.scenario import (
    Area, GeoOrigin, PlannerSettings, Pose, Scenario, SunSpec, SunState, UavSpec,
)
from autonomy.sun import sun_at


def test_hover_power_is_blade_plus_induced():
    m = PowerModel()
    assert m.hover_power_w == pytest.approx(m.blade_profile_power_w + m.induced_power_w)
    assert m.hover_power_w == pytest.approx(168.5, abs=0.05)


def test_optimal_speed_and_power_match_zeng_2019():
    v, p = PowerModel().optimal()
    assert v == pytest.approx(10.21, abs=0.01)
    assert p == pytest.approx(126.0, abs=0.05)


def test_eq4_at_one_speed_by_hand():
    # v = 20 m/s, every term written out from eq. 4 with the default parameters.
    v = 20.0
    blade = 79.86 * (1 + 3 * v**2 / 120.0**2)
    parasite = 0.5 * 1.225 * 0.6 * 0.05 * 0.503 * v**3
    induced = 88.63 * math.sqrt(math.sqrt(1 + v**4 / (4 * 4.03**4)) - v**2 / (2 * 4.03**2))
    assert PowerModel().power_w(v) == pytest.approx(blade + parasite + induced, rel=1e-12)
    assert PowerModel().power_w(-v) == PowerModel().power_w(v)


@given(st.floats(0.0, 40.0))
@settings(max_examples=60, deadline=None)
def test_p_opt_is_the_minimum(v):
    m = PowerModel()
    assert m.power_w(v) >= m.optimal()[1] - 1e-9


def test_solar_harvest_level_panel():
    panel = SolarPanel(efficiency=0.2, area_m2=0.5, irradiance_w_m2=1000.0)
    assert panel.power_w(math.radians(90.0)) == pytest.approx(100.0)
    assert panel.power_w(math.radians(30.0)) == pytest.approx(50.0)
    assert panel.power_w(math.radians(50.0), sunlit=False) == 0.0
    assert panel.power_w(math.radians(-1.0)) == 0.0


def test_battery_integration_clamps_to_capacity_and_zero():
    assert charge(100.0, 50.0, 20.0, 2.0, 1000.0) == pytest.approx(160.0)
    assert charge(990.0, 100.0, 0.0, 1.0, 1000.0) == 1000.0
    assert charge(10.0, 0.0, 126.0, 1.0, 1000.0) == 0.0


def test_eq15_margin():
    # 15 Wh + 500 s at 76.6 W harvest - 500 s at 126 W
    harvest = 500 * 100.0 * math.sin(math.radians(50))
    margin = mission_margin_j(54_000.0, harvest, 500.0, 126.0)
    assert margin == pytest.approx(54_000.0 + 38_302.2 - 63_000.0, abs=0.1)
    assert mission_margin_j(0.0, 0.0, 10.0, 126.0) < 0


def _scenario(sun: SunSpec, uav: UavSpec, duration_s=500.0, origin=GeoOrigin(40.7395, -73.9895)):
    return Scenario("e", origin, Area(0, 100, 0, 100), 65.0, duration_s, 0, sun, (), (uav,), ())


def test_check_energy_for_fixed_sun_is_analytic():
    uav = UavSpec(0, Pose(50, 50), max_speed_m_s=10.0, battery_capacity_j=54_000.0)
    s = _scenario(SunSpec(fixed=SunState(math.radians(135), math.radians(50))), uav)
    e = uav_energy(uav, s)
    assert e.best_case_harvest_j == pytest.approx(500 * 100.0 * math.sin(math.radians(50)))
    # V_max 10 < v_opt 10.21: the cruise power is P(10), a hair above P_opt.
    assert e.cruise_speed_m_s == 10.0 and e.cruise_power_w >= e.p_opt_w
    assert e.cruise_power_w - e.p_opt_w < 0.05
    assert e.margin_j == pytest.approx(54_000 + e.best_case_harvest_j - 500 * e.cruise_power_w)
    assert e.feasible
    small = replace(uav, battery_capacity_j=20_000.0)
    assert not uav_energy(small, _scenario(s.sun, small)).feasible
    fast = replace(uav, max_speed_m_s=15.0)
    assert uav_energy(fast, _scenario(s.sun, fast)).cruise_speed_m_s == pytest.approx(10.21, abs=0.01)
    # With the planner flying at V_max, eq. 15 is charged at P(V_max).
    flat_out = replace(_scenario(s.sun, fast), planner=PlannerSettings(speed_policy="v_max"))
    e15 = uav_energy(fast, flat_out)
    assert e15.cruise_speed_m_s == 15.0
    assert e15.consumption_j == pytest.approx(500.0 * PowerModel().power_w(15.0))


def test_initial_energy_below_capacity_is_used():
    uav = UavSpec(0, Pose(50, 50), battery_capacity_j=54_000.0, initial_energy_j=10_000.0)
    s = _scenario(SunSpec(fixed=SunState(0.0, math.radians(50))), uav)
    assert uav_energy(uav, s).initial_energy_j == 10_000.0


def test_varying_sun_harvest_integrates_the_moving_sun():
    uav = UavSpec(0, Pose(50, 50))
    sun = SunSpec(start_utc_iso="2024-06-21T20:00:00Z", varying=True, update_period_s=60.0)
    s = _scenario(sun, uav, duration_s=3 * 3600.0)
    got = best_case_harvest_j(uav, s)
    # Reference: a 10 s Riemann sum of the continuously moving sun (not the 60 s steps).
    start = SunSpec(start_utc_iso=sun.start_utc_iso, varying=True, update_period_s=10.0)
    ref = sum(uav.solar.power_w(sun_at(start, s.origin, t).elevation_rad) * 10.0
              for t in range(0, int(s.duration_s), 10))
    assert got == pytest.approx(ref, rel=0.01)
    # The afternoon sun sinks: less than 3 h at the start elevation, more than at the end.
    el0 = sun_at(sun, s.origin, 0.0).elevation_rad
    el1 = sun_at(sun, s.origin, s.duration_s).elevation_rad
    assert uav.solar.power_w(el1) * s.duration_s < got < uav.solar.power_w(el0) * s.duration_s
