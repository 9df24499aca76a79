"""Safe flight for the navigator: what to fly when there is no plan to follow (a loiter turn,
an escape toward sunlit open space) and the give-way to a smaller-id UAV within d_safe
(section 4.4). Pure: everything comes in through the constructor and the arguments."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cached_property

import numpy as np

from autonomy.nav_types import FleetView, PeerView
from autonomy.rrt import TURN_FRACTIONS, MotionCheck, is_valid, move_many
from autonomy.scenario import PlannerSettings
from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState
from autonomy.world import World

# Time between the points at which a give-way control's clearance is checked: a UAV at
# 10 m/s moves 5 m between two, a quarter of the default d_safe.
AVOID_SAMPLE_S = 0.5
# The give-way aims for this much more than d_safe over its look-ahead, so that tracking
# error and a peer's own turns do not eat the separation.
AVOID_CLEARANCE_FACTOR = 1.25


class SafeFlight:
    """The safe-flight commands of one navigator (its world, motion check, vehicle, planner
    settings, cruise speed and give-way look-ahead)."""

    def __init__(self, world, check: MotionCheck, model: VehicleModel,
                 settings: PlannerSettings, speed_m_s: float, avoid_lookahead_s: float) -> None:
        self.world = world
        self.check = check
        self.model = model
        self.settings = settings
        self.speed_m_s = speed_m_s
        self.avoid_lookahead_s = avoid_lookahead_s

    def controls(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.speed_m_s
        w = self.model.max_yaw_rate_rad_s
        speeds = np.concatenate([np.repeat([v, -v], len(TURN_FRACTIONS)), [0.0]])
        rates = np.concatenate([np.tile(np.array(TURN_FRACTIONS) * w, 2), [0.0]])
        return speeds, rates

    def valid_controls(self, own: VehicleState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        speeds, rates = self.controls()
        n = len(speeds)
        dt = self.settings.step_s
        ok = is_valid(self.check, np.full(n, own.east_m), np.full(n, own.north_m),
                      np.full(n, own.heading_rad), speeds, rates, np.full(n, own.t_s), dt)
        return speeds, rates, ok

    def safe_command(self, own: VehicleState) -> UnicycleCommand:
        """Loiter: a full-rate turn if it stays valid (it stays near, in sun), else the valid
        control that turns least, else escape toward sunlit open space, else hover."""
        speeds, rates, ok = self.valid_controls(own)
        if ok.any():
            # Prefer the tightest forward turn (a loiter circle), then any valid control.
            order = sorted(np.flatnonzero(ok),
                           key=lambda i: (speeds[i] <= 0, -abs(rates[i]), -speeds[i]))
            i = order[0]
            return UnicycleCommand(float(speeds[i]), float(rates[i]))
        return self.escape_command(own)

    @cached_property
    def bare_world(self) -> World:
        """The world without the safety radius: for leaving the safety zone once inside it."""
        return replace(self.world, safety_radius_m=0.0, _cache={})

    def escape_command(self, own: VehicleState) -> UnicycleCommand:
        """In shadow or hemmed in: steer toward the nearest point that is open and sunlit."""
        angles = np.linspace(-math.pi, math.pi, 24, endpoint=False)
        for r in (10.0, 20.0, 40.0, 80.0, 160.0):
            px = own.east_m + r * np.cos(angles)
            py = own.north_m + r * np.sin(angles)
            pts = np.column_stack([px, py])
            ok = self.check(pts, pts + 1e-6, np.full(len(pts), own.t_s))
            if ok.any():
                i = int(np.flatnonzero(ok)[0])
                speeds, rates = self.controls()
                ex, ey, _ = move_many(np.full(len(speeds), own.east_m),
                                      np.full(len(speeds), own.north_m),
                                      np.full(len(speeds), own.heading_rad), speeds, rates,
                                      self.settings.step_s)
                # Stay clear of buildings while crossing shadow: only obstacle-free steps.
                starts = np.column_stack([np.full(len(speeds), own.east_m),
                                          np.full(len(speeds), own.north_m)])
                ends = np.column_stack([ex, ey])
                # Out of D (a late plan, a tracker's swing): steps back toward it count.
                here_out = self.world.outside_area_m(starts[:1])[0]
                inside = self.world.outside_area_m(ends) <= here_out + 1e-9
                free = self.world.obstacle_free(starts, ends) & inside
                if not free.any():
                    # Already within the safety radius of a building (a tracked path strays
                    # by a metre or two): every step from here touches the grown obstacle,
                    # so hovering would be for ever (a SITL UAV hovered 430 s). Steps that
                    # stay out of the buildings themselves, toward open space, lead out.
                    free = self.bare_world.obstacle_free(starts, ends) & inside
                if free.any():
                    d = np.hypot(ex - px[i], ey - py[i])
                    d[~free] = np.inf
                    j = int(np.argmin(d))
                    return UnicycleCommand(float(speeds[j]), float(rates[j]))
        return UnicycleCommand(0.0, 0.0)

    def avoid_command(self, own: VehicleState, fleet: FleetView,
                       close: tuple[int, ...]) -> UnicycleCommand:
        """Among the valid controls, the one that, held over the look-ahead while the UAVs we
        give way to hold their velocities, keeps the largest minimum distance from them (ties:
        the first, i.e. the fastest forward turn)."""
        speeds, rates, ok = self.valid_controls(own)
        if not ok.any():
            return self.escape_command(own)
        n = len(speeds)
        times = np.arange(1, int(math.ceil(self.avoid_lookahead_s / AVOID_SAMPLE_S)) + 1) \
            * AVOID_SAMPLE_S
        clearance = np.full(n, np.inf)
        for tau in times:
            ex, ey, _ = move_many(np.full(n, own.east_m), np.full(n, own.north_m),
                                  np.full(n, own.heading_rad), speeds, rates, float(tau))
            for p in fleet.peers:
                if p.uav_id in close:
                    px = p.east_m + p.speed_m_s * tau * math.cos(p.heading_rad)
                    py = p.north_m + p.speed_m_s * tau * math.sin(p.heading_rad)
                    clearance = np.minimum(clearance, np.hypot(ex - px, ey - py))
        clearance[~ok] = -np.inf
        # Clearance beyond the aim is worth nothing more: among the controls that keep it, the
        # one that departs least from flying on (forward, least turn); if none keeps it, the
        # one that keeps the most.
        aim_m = AVOID_CLEARANCE_FACTOR * self.settings.d_safe_m
        kept = np.flatnonzero(clearance >= aim_m)
        if len(kept):
            i = min(kept, key=lambda j: (speeds[j] <= 0, abs(rates[j]), -speeds[j]))
        else:
            i = int(np.argmax(clearance))
        return UnicycleCommand(float(speeds[i]), float(rates[i]))


def avoid_lookahead_s(speed_m_s: float, yaw_rate_rad_s: float, d_safe_m: float,
                      step_s: float) -> float:
    """How far ahead the give-way looks: the time a turn at full rate takes to move d_safe
    sideways off the current course, plus two navigator steps of reaction (the peer's state is
    up to a step old and the give-way acts from the next step)."""
    if speed_m_s <= 0.0 or yaw_rate_rad_s <= 0.0:
        return 2.0 * step_s
    turn_radius_m = speed_m_s / yaw_rate_rad_s
    if d_safe_m >= 2.0 * turn_radius_m:
        turn_s = math.pi / yaw_rate_rad_s
    else:
        turn_s = math.acos(1.0 - d_safe_m / turn_radius_m) / yaw_rate_rad_s
    return turn_s + 2.0 * step_s


def closest_approach_m(own: VehicleState, peer: PeerView, horizon_s: float) -> float:
    """Least distance between two UAVs over [0, horizon] if both hold their velocity."""
    rx, ry = peer.east_m - own.east_m, peer.north_m - own.north_m
    vx = peer.speed_m_s * math.cos(peer.heading_rad) - own.speed_m_s * math.cos(own.heading_rad)
    vy = peer.speed_m_s * math.sin(peer.heading_rad) - own.speed_m_s * math.sin(own.heading_rad)
    vv = vx * vx + vy * vy
    tau = 0.0 if vv <= 0.0 else min(max(-(rx * vx + ry * vy) / vv, 0.0), horizon_s)
    return math.hypot(rx + vx * tau, ry + vy * tau)
