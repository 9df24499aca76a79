"""Guidance laws: a target -> the unicycle command (v, omega, climb) for the next tick.

Pure functions of the target, the vehicle state, the UNI_* gains and the vehicle model, shared
by GUIDED setpoints, RTL and the AUTO mission items, so every mode flies with the same laws
and the same limits (docs/emulator.md has them in prose). With h the heading and every output
clamped later by `autonomy.vehicle.step` to the unicycle limits of eq. 2:

* velocity target: v = projection of the horizontal velocity on the heading (negative = backing
  up; in the body frame simply the forward component); omega = the target yaw rate if given,
  else K_yaw * (target yaw - h) if a yaw is given, else K_yaw * (direction of the velocity - h).
* position target: with e the bearing to the target minus h, the vehicle drives forwards when
  the target is ahead (|e| < 90 deg) and backwards when it is behind:
  v = min(K_pos * distance, V_max) * cos(e), omega = K_yaw * e (or e - 180 deg backing up);
  within the waypoint radius it stops (and turns to the target yaw if one was given).
* altitude: climb = K_alt * (target up - up); the last tick (error within the climb limit x
  dt) lands exactly on the target height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState, wrap_angle
from sim_bridge.params import ParamStore

TAKEOFF_DONE_M = 0.2                # takeoff complete within this of the target altitude


@dataclass(frozen=True)
class PositionTarget:
    east_m: float
    north_m: float
    up_m: float
    heading_rad: float | None = None
    feedforward_m_s: tuple[float, float] | None = None   # pos+vel: velocity feed-forward
    received_s: float = 0.0


@dataclass(frozen=True)
class VelocityTarget:
    """World frame (east, north, up) or, with `body_frame`, (forward, left, up)."""

    east_m_s: float
    north_m_s: float
    up_m_s: float
    heading_rad: float | None
    yaw_rate_rad_s: float | None
    body_frame: bool
    received_s: float


@dataclass(frozen=True)
class HoldTarget:
    """Stop and hover (after takeoff, a guided timeout or an unusable setpoint)."""

    up_m: float | None = None


@dataclass(frozen=True)
class TakeoffTarget:
    up_m: float


GuidedTarget = PositionTarget | VelocityTarget | HoldTarget | TakeoffTarget


def climb_to(up_m: float, state: VehicleState, model: VehicleModel, params: ParamStore,
             dt_s: float) -> float:
    error = up_m - state.up_m
    limit = model.max_climb_rate_m_s
    if abs(error) <= limit * dt_s:
        # Finish on the target height exactly instead of approaching it forever: the
        # planner's altitude z is where the world answers sun queries fastest.
        return error / dt_s
    return max(-limit, min(limit, params["UNI_ALT_P"] * error))


def velocity(target: VelocityTarget, state: VehicleState, params: ParamStore) -> UnicycleCommand:
    h = state.heading_rad
    a, b = target.east_m_s, target.north_m_s
    if target.body_frame:
        v, bearing = a, math.atan2(b, a)            # forward, left: bearing from the nose
    else:
        v, bearing = a * math.cos(h) + b * math.sin(h), wrap_angle(math.atan2(b, a) - h)
    k_yaw = params["UNI_YAW_P"]
    if target.yaw_rate_rad_s is not None:
        omega = target.yaw_rate_rad_s
    elif target.heading_rad is not None:
        omega = k_yaw * wrap_angle(target.heading_rad - h)
    elif math.hypot(a, b) > 1e-6:
        omega = k_yaw * bearing
    else:
        omega = 0.0
    return UnicycleCommand(v, omega, target.up_m_s)


def goto(east_m: float, north_m: float, up_m: float, heading_rad: float | None,
         feedforward: tuple[float, float] | None, state: VehicleState, model: VehicleModel,
         params: ParamStore, dt_s: float, radius_m: float | None = None,
         max_speed_m_s: float | None = None) -> UnicycleCommand:
    """The position law. `radius_m` overrides WP_RADIUS_M (a mission item's acceptance
    radius); `max_speed_m_s` lowers V_max (a mission's DO_CHANGE_SPEED)."""
    h = state.heading_rad
    de, dn = east_m - state.east_m, north_m - state.north_m
    dist = math.hypot(de, dn)
    climb = climb_to(up_m, state, model, params, dt_s)
    k_yaw = params["UNI_YAW_P"]
    if dist < (params["WP_RADIUS_M"] if radius_m is None else radius_m):
        omega = 0.0 if heading_rad is None else k_yaw * wrap_angle(heading_rad - h)
        return UnicycleCommand(0.0, omega, climb)
    e = wrap_angle(math.atan2(dn, de) - h)
    cos_e = math.cos(e)
    steer = e if cos_e >= 0.0 else wrap_angle(e - math.pi)
    v_max = model.max_speed_m_s if max_speed_m_s is None else min(max_speed_m_s,
                                                                   model.max_speed_m_s)
    v = min(params["UNI_POS_P"] * dist, v_max) * cos_e
    if feedforward is not None:
        v += feedforward[0] * math.cos(h) + feedforward[1] * math.sin(h)
    return UnicycleCommand(v, k_yaw * steer, climb)


class ReturnHome:
    """RTL as ArduCopter flies it: climb in place to the return height (never down to it), fly
    home level at that height with the position law, then descend at the climb limit. Used by
    the RTL mode and by a mission's NAV_RETURN_TO_LAUNCH item."""

    def __init__(self, up_m: float):
        self.up_m = up_m
        self.landing = False

    def command(self, state: VehicleState, home_east_m: float, home_north_m: float,
                model: VehicleModel, params: ParamStore, dt_s: float) -> UnicycleCommand:
        if not self.landing:
            if math.hypot(home_east_m - state.east_m,
                          home_north_m - state.north_m) < params["WP_RADIUS_M"]:
                self.landing = True
            elif state.up_m < self.up_m - TAKEOFF_DONE_M:
                return UnicycleCommand(0.0, 0.0, climb_to(self.up_m, state, model, params, dt_s))
            else:
                return goto(home_east_m, home_north_m, self.up_m, None, None, state, model,
                            params, dt_s)
        return UnicycleCommand(0.0, 0.0, -model.max_climb_rate_m_s)


def rtl_height_m(state: VehicleState, params: ParamStore) -> float:
    """As ArduCopter: climb to RTL_ALT first (never down to it), then fly home level. Flying
    home at patrol height ran failsafe RTLs into buildings."""
    return max(state.up_m, params["RTL_ALT"] / 100.0)
