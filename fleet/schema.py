"""Typed payloads of the fleet bus (schema version 1; see docs/fleet.md).

Frames and units as everywhere in sunpatrol: local east/north/up metres around the scenario
origin, heading counter-clockwise from east (paper eq. 1), times in seconds of mission time on
the shared simulation clock (wall time on a real vehicle). Constructing one of these does not
validate it; `fleet.codec` validates every field on the way in and on the way out.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

SCHEMA_VERSION = 1


class UavMode(Enum):
    """What the UAV is doing, as its onboard service sees it."""

    INIT = "init"            # service up, autopilot link not yet ready
    TAKEOFF = "takeoff"
    MISSION = "mission"      # flying the patrol (Alg. 3)
    HOLD = "hold"
    RTL = "rtl"
    LAND = "land"
    LANDED = "landed"
    LINK_LOST = "link_lost"  # no autopilot heartbeat: the vehicle flies its own failsafe


@dataclass(frozen=True)
class UavState:
    """Published by UAV `uav_id` at >= 1 Hz under `uav/<uav_id>/state`."""

    uav_id: int
    t_s: float
    east_m: float
    north_m: float
    up_m: float
    heading_rad: float
    speed_m_s: float
    battery_energy_j: float
    battery_percent: float
    mode: UavMode
    sunlit: bool


@dataclass(frozen=True)
class Claim:
    """UAV `uav_id` is heading for target `target_id` and expects to cover it at
    `intercept_t_s`. Republished at >= 1 Hz while it holds; `target_id` None releases it."""

    uav_id: int
    t_s: float
    target_id: int | None
    intercept_t_s: float | None


@dataclass(frozen=True)
class VisitEvent:
    """UAV `uav_id` covered target `target_id` (Definition 1) over [start_s, end_s].

    A visit still going on may be published repeatedly with a growing `end_s`; receivers merge
    by interval union, so repeats, duplicates and reordering are harmless."""

    uav_id: int
    target_id: int
    start_s: float
    end_s: float


@dataclass(frozen=True)
class VisitLog:
    """The fleet-wide merged visit record of one target as UAV `reporter_uav_id` knows it:
    served to late joiners (replies under `uav/<reporter>/ledger/<target>`). Intervals are
    disjoint and sorted; who made each visit is not kept."""

    reporter_uav_id: int
    target_id: int
    t_s: float
    intervals_s: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class TrajectoryPoint:
    t_s: float
    east_m: float
    north_m: float


@dataclass(frozen=True)
class TargetState:
    """A ground target's position and velocity at `t_s` and its predicted path: timed points,
    piecewise linear in time, strictly increasing `t_s` (the first at or before `t_s`)."""

    target_id: int
    t_s: float
    east_m: float
    north_m: float
    vel_east_m_s: float
    vel_north_m_s: float
    trajectory: tuple[TrajectoryPoint, ...]


Payload = UavState | Claim | VisitEvent | VisitLog | TargetState
