"""GUIDED setpoints -> guidance targets: frames, offsets, body rotation, range checks.

ArduCopter's rules (docs/emulator.md, "Setpoints"): position and/or velocity in the local,
offset, body and body-offset frames; a body-frame velocity stays in the body frame while it
is held; a position more than 10,000 km away or an altitude outside [-10, 1000] m is refused
(the caller stops the vehicle). The codec has already converted NED / clockwise to ours.
"""

from __future__ import annotations

import math

from autonomy.vehicle import VehicleState, wrap_angle
from sim_bridge.guidance import GuidedTarget, PositionTarget, VelocityTarget
from sim_bridge.messages import SetpointIn, TargetFrame

MAX_ALTITUDE_M = 1000.0
MAX_DISTANCE_M = 1e7


def setpoint_target(msg: SetpointIn, state: VehicleState) -> GuidedTarget | None:
    """The target a usable setpoint sets, or None: stop and hover (the caller counts it).
    Unsupported frames and setpoints with neither position nor velocity are refused before."""
    t_s = state.t_s
    body = msg.frame in (TargetFrame.BODY, TargetFrame.BODY_OFFSET)
    heading = msg.heading_rad
    if heading is not None and body:
        heading = wrap_angle(state.heading_rad + heading)
    velocity = msg.velocity_m_s
    world_velocity = velocity
    if velocity is not None and body:
        world_velocity = _rotate(velocity, state.heading_rad)
    if msg.position_m is not None:
        pe, pn, pu = msg.position_m
        if msg.frame == TargetFrame.LOCAL_OFFSET:
            pe, pn, pu = pe + state.east_m, pn + state.north_m, pu + state.up_m
        elif body:
            re, rn, ru = _rotate((pe, pn, pu), state.heading_rad)
            pe, pn, pu = re + state.east_m, rn + state.north_m, ru + state.up_m
        if (abs(pe) > MAX_DISTANCE_M or abs(pn) > MAX_DISTANCE_M
                or not -10.0 <= pu <= MAX_ALTITUDE_M):
            return None
        ff = (world_velocity[0], world_velocity[1]) if world_velocity is not None else None
        return PositionTarget(pe, pn, max(0.0, pu), heading, ff, t_s)
    assert velocity is not None
    # A body-frame velocity stays in the body frame: "forward" keeps meaning forward as
    # the unicycle turns (ArduCopter fixes it in the earth frame at receipt instead).
    return VelocityTarget(velocity[0], velocity[1], velocity[2], heading,
                          msg.yaw_rate_rad_s, body, t_s)


def _rotate(v: tuple[float, float, float], heading_rad: float) -> tuple[float, float, float]:
    """(forward, left, up) in the body-yaw frame -> (east, north, up)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return (v[0] * c - v[1] * s, v[0] * s + v[1] * c, v[2])
