"""The shared physics step: unicycle (eq. 1-2) and battery (eq. 10)."""

import math

import pytest
from hypothesis import given, settings, strategies as st

from autonomy.energy import PowerModel, SolarPanel
from autonomy.vehicle import (UnicycleCommand, VehicleModel, VehicleState, limit, move, step,
                              wrap_angle)


class FlatSun:
    """A world with the sun at a fixed elevation and one shadowed half-plane (east < 0)."""

    def __init__(self, elevation_rad: float = math.radians(60)):
        self.elevation_rad = elevation_rad

    def sunlit_at(self, east_m, north_m, up_m, t_s):
        return east_m >= 0.0

    def sun_elevation_rad(self, t_s):
        return self.elevation_rad


def state(**kw):
    base = dict(t_s=0.0, east_m=100.0, north_m=0.0, up_m=65.0, heading_rad=0.0,
                energy_j=50_000.0)
    base.update(kw)
    return VehicleState(**base)


def test_straight_line_and_time():
    s = step(state(), UnicycleCommand(10.0, 0.0), 2.0, VehicleModel(), FlatSun())
    assert s.t_s == pytest.approx(2.0)
    assert (s.east_m, s.north_m) == pytest.approx((120.0, 0.0))


def test_arc_matches_fine_euler_integration():
    east, north, heading = move(0.0, 0.0, 0.3, 8.0, 0.4, 5.0)
    e, n, h = 0.0, 0.0, 0.3
    dt = 1e-4
    for _ in range(int(5.0 / dt)):
        e += 8.0 * math.cos(h) * dt
        n += 8.0 * math.sin(h) * dt
        h += 0.4 * dt
    assert (east, north, heading) == pytest.approx((e, n, h), abs=1e-2)


def test_full_circle_returns_home():
    omega = 0.5
    east, north, heading = move(3.0, 4.0, 1.0, 10.0, omega, 2 * math.pi / omega)
    assert (east, north) == pytest.approx((3.0, 4.0), abs=1e-9)
    assert wrap_angle(heading - 1.0) == pytest.approx(0.0, abs=1e-9)


def test_backing_up_is_allowed_and_limits_clamp():
    m = VehicleModel(max_speed_m_s=10.0, max_yaw_rate_rad_s=0.5)
    c = limit(UnicycleCommand(-25.0, 3.0, 9.0), m)
    assert (c.speed_m_s, c.yaw_rate_rad_s) == (-10.0, 0.5)
    assert c.climb_rate_m_s == m.max_climb_rate_m_s
    s = step(state(), UnicycleCommand(-25.0, 0.0), 1.0, m, FlatSun())
    assert s.east_m == pytest.approx(90.0)
    assert s.speed_m_s == -10.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_commands_never_reach_the_state(bad):
    s = step(state(), UnicycleCommand(bad, bad, bad), 1.0, VehicleModel(), FlatSun())
    assert all(math.isfinite(v) for v in (s.east_m, s.north_m, s.up_m, s.heading_rad, s.energy_j))
    assert (s.east_m, s.north_m) == (100.0, 0.0)


def test_battery_in_sun_and_in_shadow():
    m = VehicleModel(max_speed_m_s=10.0)
    sun = FlatSun(math.radians(60))
    lit = step(state(east_m=100.0), UnicycleCommand(10.0, 0.0), 1.0, m, sun)
    dark = step(state(east_m=-100.0), UnicycleCommand(10.0, 0.0), 1.0, m, sun)
    p = PowerModel().power_w(10.0)
    harvest = SolarPanel().power_w(math.radians(60))
    assert dark.sunlit is False and dark.solar_w == 0.0
    assert 50_000.0 - dark.energy_j == pytest.approx(p)
    assert 50_000.0 - lit.energy_j == pytest.approx(p - harvest)
    assert lit.solar_w == pytest.approx(0.2 * 0.5 * 1000 * math.sin(math.radians(60)))


def test_battery_clamped_to_capacity_and_zero():
    m = VehicleModel(battery_capacity_j=1000.0)
    full = step(state(energy_j=1000.0, up_m=0.0), UnicycleCommand(), 10.0, m, FlatSun())
    assert full.energy_j == 1000.0          # landed: no draw, harvest clamps at Q_max
    empty = step(state(energy_j=10.0), UnicycleCommand(10.0, 0.0), 10.0, m,
                 FlatSun(math.radians(1)))
    assert empty.energy_j == 0.0


def test_empty_battery_sinks_and_stops():
    m = VehicleModel()
    s = state(energy_j=0.0, up_m=10.0, east_m=-100.0)   # in shadow: nothing recharges it
    for _ in range(20):
        s = step(s, UnicycleCommand(10.0, 0.5, 2.0), 0.5, m, FlatSun())
    assert s.up_m == 0.0 and s.energy_j == 0.0
    assert (s.east_m, s.north_m) == (-100.0, 0.0)


def test_landed_vehicle_does_not_roll():
    s = step(state(up_m=0.0), UnicycleCommand(10.0, 0.5, 0.0), 1.0, VehicleModel(), FlatSun())
    assert (s.east_m, s.north_m, s.heading_rad) == (100.0, 0.0, 0.0)
    assert s.power_w == 0.0


@settings(max_examples=200, deadline=None)
@given(v=st.floats(-10, 10), w=st.floats(-0.5, 0.5), dt=st.floats(0.01, 3.0),
       h=st.floats(-math.pi, math.pi))
def test_distance_travelled_equals_speed_times_time(v, w, dt, h):
    """Chord of the arc never exceeds |v| dt, and equals it on a straight line."""
    e, n, _ = move(0.0, 0.0, h, v, w, dt)
    chord = math.hypot(e, n)
    assert chord <= abs(v) * dt + 1e-9
    if abs(w * dt) < 1e-6:
        assert chord == pytest.approx(abs(v) * dt, abs=1e-6)
    else:
        expected = abs(2 * v / w * math.sin(w * dt / 2))
        assert chord == pytest.approx(expected, rel=1e-6, abs=1e-9)
