"""Vehicle physics: the unicycle of eq. 1-2 plus altitude, and the battery of eq. 10.

`step(state, command, dt_s, model, world)` is the one physics step that the SITL emulator
(sim_bridge) and the in-process simulator both call, as a fixed pipeline:
command (limits) -> motion -> sun -> battery. It is pure: time comes in through `state.t_s`,
the world is immutable, nothing here reads a clock, a socket or a global RNG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

from autonomy.energy import PowerModel, SolarPanel, charge


class SunlightModel(Protocol):
    """What the physics needs to know of the world: is a point at altitude sunlit, and how high
    is the sun. `autonomy.world.World` implements it."""

    def sunlit_at(self, east_m: float, north_m: float, up_m: float, t_s: float) -> bool: ...

    def sun_elevation_rad(self, t_s: float) -> float: ...


@dataclass(frozen=True)
class VehicleModel:
    """The limits and energy parameters of one UAV."""

    max_speed_m_s: float = 10.0
    max_yaw_rate_rad_s: float = 0.5
    max_climb_rate_m_s: float = 2.5
    battery_capacity_j: float = 100.0 * 3600.0
    power: PowerModel = PowerModel()
    solar: SolarPanel = SolarPanel()


@dataclass(frozen=True)
class UnicycleCommand:
    """Controls held constant over one step: v and omega of eq. 1 and a climb rate."""

    speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    climb_rate_m_s: float = 0.0


@dataclass(frozen=True)
class VehicleState:
    t_s: float
    east_m: float
    north_m: float
    up_m: float
    heading_rad: float           # counter-clockwise from east (paper's theta)
    speed_m_s: float = 0.0       # applied v over the last step (may be negative)
    yaw_rate_rad_s: float = 0.0  # applied omega over the last step
    climb_rate_m_s: float = 0.0
    energy_j: float = 0.0        # Q
    power_w: float = 0.0         # P(v) over the last step
    solar_w: float = 0.0         # harvested power over the last step (0 in shadow)
    sunlit: bool = True          # b(t) at the end of the last step


def wrap_angle(angle_rad: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def limit(command: UnicycleCommand, model: VehicleModel) -> UnicycleCommand:
    """Clamp to eq. 2 (|v| <= V_max, |omega| <= Omega_max); a non-finite input becomes 0."""

    def clamp(value: float, bound: float) -> float:
        if not math.isfinite(value):
            return 0.0
        return max(-bound, min(bound, value))

    return UnicycleCommand(clamp(command.speed_m_s, model.max_speed_m_s),
                           clamp(command.yaw_rate_rad_s, model.max_yaw_rate_rad_s),
                           clamp(command.climb_rate_m_s, model.max_climb_rate_m_s))


def move(east_m: float, north_m: float, heading_rad: float, speed_m_s: float,
         yaw_rate_rad_s: float, dt_s: float) -> tuple[float, float, float]:
    """Exact integration of eq. 1 with (v, omega) constant over dt: an arc, or a line."""
    dtheta = yaw_rate_rad_s * dt_s
    if abs(dtheta) < 1e-9:
        # Second-order expansion keeps the straight-line limit continuous.
        mid = heading_rad + 0.5 * dtheta
        dist = speed_m_s * dt_s
        return east_m + dist * math.cos(mid), north_m + dist * math.sin(mid), heading_rad + dtheta
    radius = speed_m_s / yaw_rate_rad_s
    new_heading = heading_rad + dtheta
    return (east_m + radius * (math.sin(new_heading) - math.sin(heading_rad)),
            north_m - radius * (math.cos(new_heading) - math.cos(heading_rad)),
            new_heading)


def step(state: VehicleState, command: UnicycleCommand, dt_s: float, model: VehicleModel,
         world: SunlightModel) -> VehicleState:
    """One physics tick: command -> motion -> sun -> battery."""
    cmd = limit(command, model)
    if state.energy_j <= 0.0:
        # An empty battery cannot hold the vehicle up: it sinks, and no controls apply.
        cmd = UnicycleCommand(0.0, 0.0, -model.max_climb_rate_m_s)
    if state.up_m <= 0.0 and cmd.climb_rate_m_s <= 0.0:
        # On the ground: motors idle, the unicycle does not roll.
        cmd = UnicycleCommand(0.0, 0.0, 0.0)
    east, north, heading = move(state.east_m, state.north_m, state.heading_rad,
                                cmd.speed_m_s, cmd.yaw_rate_rad_s, dt_s)
    up = max(0.0, state.up_m + cmd.climb_rate_m_s * dt_s)
    t_s = state.t_s + dt_s
    airborne = up > 0.0 or state.up_m > 0.0
    sunlit = world.sunlit_at(east, north, up, t_s)
    solar_w = model.solar.power_w(world.sun_elevation_rad(t_s), sunlit)
    power_w = model.power.power_w(cmd.speed_m_s) if airborne else 0.0
    energy = charge(state.energy_j, solar_w, power_w, dt_s, model.battery_capacity_j)
    return replace(state, t_s=t_s, east_m=east, north_m=north, up_m=up,
                   heading_rad=wrap_angle(heading), speed_m_s=cmd.speed_m_s,
                   yaw_rate_rad_s=cmd.yaw_rate_rad_s, climb_rate_m_s=cmd.climb_rate_m_s,
                   energy_j=energy, power_w=power_w, solar_w=solar_w, sunlit=sunlit)
