"""Synthetic cities for the planner's tests and benchmark: a street grid with one or two prisms
per block, a fixed sun, and targets that drive along the streets.

`street_city(rng, ...)` is deterministic for a given generator state. The defaults resemble the
paper's section 5 (about 1 km x 1 km, buildings 30-120 m, z = 65 m, R = 50 m, 5 targets at
3-5 m/s, V_max 10 m/s, Omega_max 0.5 rad/s).
"""

from __future__ import annotations

import math

import numpy as np

from autonomy.scenario import (Area, Building, GeoOrigin, PlannerSettings, Pose, Scenario,
                               SunSpec, SunState, TargetSpec, UavSpec, Waypoint)


def street_city(rng: np.random.Generator, *, size_m: float = 1000.0, blocks: int = 8,
                street_m: float = 30.0, min_height_m: float = 30.0,
                max_height_m: float = 120.0, altitude_m: float = 65.0,
                n_targets: int = 5, n_uavs: int = 1, duration_s: float = 500.0,
                target_speed_m_s: tuple[float, float] = (3.0, 5.0),
                max_speed_m_s: float = 10.0, planner: PlannerSettings | None = None,
                sun: SunState | None = None, name: str = "street-city") -> Scenario:
    pitch = size_m / blocks
    buildings: list[Building] = []
    for i in range(blocks):
        for j in range(blocks):
            x0, y0 = i * pitch + street_m / 2, j * pitch + street_m / 2
            x1, y1 = (i + 1) * pitch - street_m / 2, (j + 1) * pitch - street_m / 2
            if rng.random() < 0.5:
                # Two buildings side by side with a narrow gap.
                cut = rng.uniform(0.35, 0.65) * (x1 - x0) + x0
                rects = [(x0, y0, cut - 4.0, y1), (cut + 4.0, y0, x1, y1)]
            else:
                rects = [(x0, y0, x1, y1)]
            for (a, b, c, d) in rects:
                shrink = rng.uniform(0.2, 0.5) * min(c - a, d - b)
                a, b, c, d = a + shrink / 2, b + shrink / 2, c - shrink / 2, d - shrink / 2
                height = float(rng.uniform(min_height_m, max_height_m))
                buildings.append(Building(f"b{len(buildings)}",
                                          ((a, b), (c, b), (c, d), (a, d)), height))
    if sun is None:
        sun = SunState(float(rng.uniform(0, 2 * math.pi)), math.radians(rng.uniform(40, 70)))
    lines = pitch * np.arange(blocks + 1)
    lines[0] += street_m / 4
    lines[-1] -= street_m / 4
    targets = tuple(_street_walk(rng, k, lines, duration_s, target_speed_m_s)
                    for k in range(n_targets))
    uavs = []
    for u in range(n_uavs):
        ix, iy = rng.integers(0, blocks + 1, 2)
        uavs.append(UavSpec(u, Pose(float(lines[ix]), float(lines[iy]),
                                    float(rng.uniform(-math.pi, math.pi))),
                            max_speed_m_s=max_speed_m_s))
    return Scenario(name, GeoOrigin(-33.87, 151.21), Area(0.0, size_m, 0.0, size_m), altitude_m,
                    duration_s, 0, SunSpec(fixed=sun), tuple(buildings), tuple(uavs), targets,
                    planner or PlannerSettings())


def _street_walk(rng: np.random.Generator, target_id: int, lines: np.ndarray, duration_s: float,
                 speed_range: tuple[float, float]) -> TargetSpec:
    """A random walk along street centrelines, intersection to intersection."""
    n = len(lines)
    ix, iy = (int(v) for v in rng.integers(0, n, 2))
    speed = float(rng.uniform(*speed_range))
    t = 0.0
    wps = [Waypoint(0.0, float(lines[ix]), float(lines[iy]))]
    while t < duration_s + 200.0:
        moves = [(dx, dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                 if 0 <= ix + dx < n and 0 <= iy + dy < n]
        dx, dy = moves[int(rng.integers(0, len(moves)))]
        nx, ny = ix + dx, iy + dy
        t += math.hypot(lines[nx] - lines[ix], lines[ny] - lines[iy]) / speed
        ix, iy = nx, ny
        wps.append(Waypoint(t, float(lines[ix]), float(lines[iy])))
    return TargetSpec(target_id, tuple(wps))
