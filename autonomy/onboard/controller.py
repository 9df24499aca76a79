"""Path tracking: the velocity setpoint that follows the navigator's Alg. 1 path, closing the
loop on the vehicle's REPORTED position and heading (never on where the plan says it is).

The reference at time t is the plan's own motion: the path point whose step contains t,
moved along its control (v_r, omega_r) to t. With the tracking errors in the vehicle's frame
(e_x along the heading, e_y to the left, e_theta heading error), Kanayama's law
(Kanayama et al. 1990, stable for v_r > 0):

    v     = v_r cos(e_theta) + K_along e_x
    omega = omega_r + v_r K_cross e_y + K_heading sin(e_theta)

clamped to the unicycle limits of eq. 2 (|v| <= V_max, |omega| <= Omega_max). Without a plan
(choosing, giving way, fallback flight) the navigator's command is flown as it is. The climb
rate holds the mission altitude. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autonomy.onboard.config import ControlSettings
from autonomy.rrt import InterceptPlan
from autonomy.vehicle import UnicycleCommand, VehicleModel, move, wrap_angle


@dataclass(frozen=True)
class Reference:
    east_m: float
    north_m: float
    heading_rad: float
    speed_m_s: float
    yaw_rate_rad_s: float


@dataclass(frozen=True)
class Setpoint:
    """What goes to the autopilot: a world-frame velocity and a yaw rate."""

    vel_east_m_s: float
    vel_north_m_s: float
    climb_m_s: float
    yaw_rate_rad_s: float
    command: UnicycleCommand            # the unicycle controls it stands for
    tracking_error_m: float | None      # distance to the reference (None: no plan)


def reference_at(plan: InterceptPlan, t_s: float) -> Reference | None:
    """The plan's pose and controls at t (None outside [start, intercept))."""
    point = plan.point_at(t_s)
    if point is None:
        return None
    dt = max(0.0, t_s - point.t_s)
    x, y, h = move(point.east_m, point.north_m, point.heading_rad, point.speed_m_s,
                   point.yaw_rate_rad_s, dt)
    return Reference(x, y, h, point.speed_m_s, point.yaw_rate_rad_s)


def track(ref: Reference, east_m: float, north_m: float, heading_rad: float,
          settings: ControlSettings) -> UnicycleCommand:
    dx, dy = ref.east_m - east_m, ref.north_m - north_m
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    e_x = c * dx + s * dy
    e_y = -s * dx + c * dy
    e_h = wrap_angle(ref.heading_rad - heading_rad)
    v = ref.speed_m_s * math.cos(e_h) + settings.along_gain_1_s * e_x
    omega = (ref.yaw_rate_rad_s + ref.speed_m_s * settings.cross_gain_1_m2 * e_y
             + settings.heading_gain_1_s * math.sin(e_h))
    return UnicycleCommand(v, omega)


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def setpoint(t_s: float, east_m: float, north_m: float, up_m: float, heading_rad: float,
             plan: InterceptPlan | None, fallback: UnicycleCommand, altitude_m: float,
             model: VehicleModel, settings: ControlSettings) -> Setpoint:
    """The setpoint for the vehicle as reported at t."""
    ref = reference_at(plan, t_s) if plan is not None else None
    if ref is not None:
        cmd = track(ref, east_m, north_m, heading_rad, settings)
        error = math.hypot(ref.east_m - east_m, ref.north_m - north_m)
    elif plan is not None and plan.path and t_s < plan.path[0].t_s:
        cmd = UnicycleCommand(0.0, 0.0)     # planned ahead of time: wait at the start
        error = math.hypot(plan.path[0].east_m - east_m, plan.path[0].north_m - north_m)
    else:
        cmd = fallback
        error = None
    v = _clamp(cmd.speed_m_s, model.max_speed_m_s)
    omega = _clamp(cmd.yaw_rate_rad_s, model.max_yaw_rate_rad_s)
    climb = _clamp(settings.altitude_gain_1_s * (altitude_m - up_m), model.max_climb_rate_m_s)
    return Setpoint(v * math.cos(heading_rad), v * math.sin(heading_rad), climb, omega,
                    UnicycleCommand(v, omega, climb), error)


GUARD_SAMPLES = 4
# In shadow, an arc may go this much deeper than the start (sampling along an edge that bends).
SHADOW_DEPTH_SLACK_M = 0.25
# The shadow guard applies at mission altitude only (shadows are computed at z; climbing and
# landing legs are not patrol flight).
SHADOW_GUARD_BAND_M = 2.0


def safe(sp: Setpoint, east_m: float, north_m: float, up_m: float, heading_rad: float,
         horizon_s: float, world, *, shadow_t_s: float | None = None) -> bool:
    """Does holding this setpoint for `horizon_s` stay out of every building (eq. 7)? The last
    line of defence against a plan or a safe-flight command made for a slightly different
    state than the reported one. Tested on the arc's samples against the true prisms (not
    the planner's safety margin, which a tracking error may already have put the UAV in).
    With `shadow_t_s` (the no-margin rule, at mission time t) a sunlit UAV must also stay in
    sun: a tracker recovering from a back-up turn can swing a few metres off a plan that runs
    along a shadow's edge (seen in SITL). A UAV already in shadow may leave it or follow its
    edge, never go deeper."""
    return _arc_safe(east_m, north_m, up_m, heading_rad, sp.command, horizon_s, world,
                     shadow_t_s, samples=GUARD_SAMPLES)


STALL_SAMPLE_SPACING_M = 2.0
STALL_SPEED_FRACTIONS = (1.0, 0.5, 0.25)


def _arc_safe(east_m: float, north_m: float, up_m: float, heading_rad: float,
              cmd: UnicycleCommand, horizon_s: float, world, shadow_t_s: float | None, *,
              samples: int | None = None) -> bool:
    """The arc held for `horizon_s`, sampled `samples` times (default: at most every
    STALL_SAMPLE_SPACING_M, at least GUARD_SAMPLES), out of buildings and, with `shadow_t_s`,
    in sun if it starts in sun."""
    n = samples if samples is not None else max(
        GUARD_SAMPLES, int(math.ceil(abs(cmd.speed_m_s) * horizon_s / STALL_SAMPLE_SPACING_M)))
    pts = []
    for k in range(1, n + 1):
        dt = horizon_s * k / n
        x, y, _ = move(east_m, north_m, heading_rad, cmd.speed_m_s, cmd.yaw_rate_rad_s, dt)
        pts.append((x, y, up_m + cmd.climb_rate_m_s * dt))
    arc = np.array(pts)
    if world.inside_building(arc).any():
        return False
    # Eq. 2's area D: a held setpoint must not carry the vehicle out of it (a late decision at
    # x20 once left a UAV backing out of D for 12 s), nor, once out, farther away.
    out_m = world.outside_area_m(arc[:, :2])
    if (out_m > world.outside_area_m(np.array([[east_m, north_m]]))[0] + 1e-6).any():
        return False
    if shadow_t_s is not None and abs(up_m - world.altitude_m) < SHADOW_GUARD_BAND_M:
        here = np.array([[east_m, north_m]])
        if world.sunlit(here, shadow_t_s)[0]:
            return bool(world.sunlit(arc[:, :2], shadow_t_s).all())
        # Already in shadow (a report on the edge, a tracker's swing): the way out may run
        # along the edge, never deeper. "In shadow, anything goes" let a UAV hovering on a
        # shadow's edge back 7 m into it at 10 m/s at x20 (CI, reference-2uav seed 2).
        depth_here = float(world.shadow_depth_m(here, shadow_t_s)[0])
        depth = world.shadow_depth_m(arc[:, :2], shadow_t_s)
        return bool((depth <= depth_here + SHADOW_DEPTH_SLACK_M).all())
    return True


def stall_safe(sp: Setpoint, east_m: float, north_m: float, up_m: float, heading_rad: float,
               stall_s: float, world, *, shadow_t_s: float | None = None) -> Setpoint | None:
    """The setpoint, slowed if need be, that the vehicle may hold for `stall_s` (the
    autopilot's GUID_TIMEOUT: what it flies if no further setpoint comes) without entering a
    building or (with `shadow_t_s`) leaving the sun; None if even a quarter of its speed
    would not do (the caller hovers). A stalled service (a CPU-starved SITL host, a GC pause)
    then leaves the vehicle on a safe arc, not on one that runs into a wall for 3 s.
    The yaw rate is kept, so a slower setpoint turns on a tighter circle, inside the one it
    replaces."""
    cmd = sp.command
    for fraction in STALL_SPEED_FRACTIONS:
        slow = UnicycleCommand(cmd.speed_m_s * fraction, cmd.yaw_rate_rad_s, cmd.climb_rate_m_s)
        if _arc_safe(east_m, north_m, up_m, heading_rad, slow, stall_s, world, shadow_t_s):
            if fraction == 1.0:
                return sp
            return Setpoint(sp.vel_east_m_s * fraction, sp.vel_north_m_s * fraction,
                            sp.climb_m_s, sp.yaw_rate_rad_s, slow, sp.tracking_error_m)
    return None


def hover(sp: Setpoint) -> Setpoint:
    """Stop where it is (a multicopter may: v = 0 is inside eq. 2's limits), still turning at
    the setpoint's yaw rate: turning in place is safe to hold for any time, and it turns the
    vehicle toward the path, so the next setpoint's arc can clear the wall (with the yaw rate
    zeroed too, a UAV facing a wall hovered there for 100 s of a SITL run)."""
    return Setpoint(0.0, 0.0, sp.climb_m_s, sp.yaw_rate_rad_s,
                    UnicycleCommand(0.0, sp.yaw_rate_rad_s, sp.climb_m_s), sp.tracking_error_m)
