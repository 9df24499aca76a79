"""The setpoint guard at a shadow's edge (no-margin rule): a UAV reported just inside a shadow
may leave it or follow its edge, never back deeper into it. Before the fix the guard let any
setpoint through once the report was in shadow ("a UAV already in shadow is never held
there"): in CI, reference-2uav seed 2 at x20, UAV 0 hovered on an edge at t = 56 s and then
flew backwards 0.75 s deep into the shadow at 10 m/s; this is that state, reproduced."""

from __future__ import annotations

import math

import numpy as np

from autonomy.onboard import controller
from autonomy.onboard.config import ControlSettings
from autonomy.scenario import (Area, Building, GeoOrigin, Scenario, SunSpec, SunState)
from autonomy.vehicle import UnicycleCommand, VehicleModel
from autonomy.world import World

Z = 65.0
HOLD_S = 3.1        # GUID_TIMEOUT + one autopilot tick, as the service's guard holds


def world() -> World:
    tower = Building(0, ((480.0, 480.0), (520.0, 480.0), (520.0, 520.0), (480.0, 520.0)), 120.0)
    # Sun in the north (bearing 0) at 45 degrees: the tower's part above z (55 m) casts a
    # 55 m shadow at z south of it.
    sc = Scenario("edge", GeoOrigin(0.0, 0.0), Area(0.0, 1000.0, 0.0, 1000.0), Z, 500.0, 0,
                  SunSpec(fixed=SunState(0.0, math.radians(45.0))), (tower,), (), ())
    return World.from_scenario(sc)


def edge_y(w: World) -> float:
    """The shadow's southern edge below the tower's centre line (x = 500)."""
    ys = np.linspace(480.0, 380.0, 10001)
    lit = w.sunlit(np.column_stack([np.full_like(ys, 500.0), ys]), 0.0)
    return float(ys[np.argmax(lit)])


def setpoint(speed_m_s: float, heading_rad: float, x: float, y: float):
    return controller.setpoint(0.0, x, y, Z, heading_rad, None,
                               UnicycleCommand(speed_m_s, 0.0), Z, VehicleModel(),
                               ControlSettings())


def test_the_shadow_depth_is_the_distance_to_the_nearest_sunlit_point():
    w = world()
    y = edge_y(w)
    d = w.shadow_depth_m(np.array([[500.0, y + 0.5], [500.0, y + 5.0], [500.0, y - 5.0]]))
    assert math.isclose(d[0], 0.5, abs_tol=0.02) and math.isclose(d[1], 5.0, abs_tol=0.02)
    assert d[2] == 0.0


def test_a_uav_on_the_edge_inside_the_shadow_may_not_back_deeper_into_it():
    w = world()
    y = edge_y(w) + 0.05                  # the report: 5 cm inside the shadow
    assert not w.sunlit(np.array([[500.0, y]]), 0.0)[0]
    heading = -math.pi / 2                # facing south, out of the shadow
    back = setpoint(-10.0, heading, 500.0, y)     # backwards: north, deeper in
    assert controller.stall_safe(back, 500.0, y, Z, heading, HOLD_S, w, shadow_t_s=0.0) is None
    out = setpoint(10.0, heading, 500.0, y)
    assert controller.stall_safe(out, 500.0, y, Z, heading, HOLD_S, w, shadow_t_s=0.0) is out
    along = setpoint(10.0, 0.0, 500.0, y)         # east along the edge: no deeper
    assert controller.stall_safe(along, 500.0, y, Z, 0.0, 1.0, w, shadow_t_s=0.0) is not None
    # The hover the caller falls back to turns in place: always safe to hold.
    held = controller.hover(back)
    assert held.command.speed_m_s == 0.0


def test_a_sunlit_uav_on_the_edge_may_not_enter_the_shadow():
    w = world()
    y = edge_y(w) - 0.05
    heading = -math.pi / 2
    back = setpoint(-10.0, heading, 500.0, y)
    assert controller.stall_safe(back, 500.0, y, Z, heading, HOLD_S, w, shadow_t_s=0.0) is None
    assert controller.stall_safe(back, 500.0, y, Z, heading, HOLD_S, w) is back   # no rule
