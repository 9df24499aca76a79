"""Benchmark: line-of-sight and segment checks per second of `autonomy.world.World`.

Cities: 100 buildings (one rotated rectangular prism of 30-120 m per block of a 10 x 10
grid) over 1 km^2 ("sparse") and over 400 m x 400 m ("dense"), and the Broadway OSM export
(`shared/data/osm/broadway-nyc.geojson`, read with `autonomy.geojson`). z = 65 m, R = 50 m,
safety radius 5 m, sun at azimuth 135 deg, elevation 50 deg.

The headline figure is camera LoS as the coverage test (Definition 1) asks it: a UAV at a
random point at z, a ground point random within the footprint radius R of it, many pairs per
call, one process; rates are per CPU second of the process (best of 3). Also printed: LoS between random points anywhere in the area (long rays:
an upper bound on the work per check), obstacle_free and segments_sunlit on RRT-sized edges,
the cost of one small call, and (full run only) the sparse city grown to 2,500 buildings.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

import autonomy
from autonomy.scenario import Area, Building, GeoOrigin, SunSpec, SunState
from autonomy.world import World

ALTITUDE_M = 65.0
FOOTPRINT_RADIUS_M = 50.0
SAFETY_RADIUS_M = 5.0
EDGE_M = 15.0                    # RRT edge: about v_opt x delta
GOALS_PER_S = {"sparse": 1_000_000, "dense": 400_000}
SUN = SunSpec(fixed=SunState(math.radians(135.0), math.radians(50.0)))
BROADWAY_ORIGIN = GeoOrigin(40.7390, -73.9897)
BROADWAY_NAME = Path("data") / "osm" / "broadway-nyc.geojson"


def grid_city(side_m: float, rng: np.random.Generator, *, blocks: int = 10) -> World:
    """blocks x blocks rotated rectangles, 35-75 % of the block pitch, heights 30-120 m."""
    pitch = side_m / blocks
    buildings = []
    for i in range(blocks):
        for j in range(blocks):
            cx, cy = (i + 0.5) * pitch, (j + 0.5) * pitch
            w, d = rng.uniform(0.35, 0.75, 2) * pitch
            a = rng.uniform(0.0, math.pi / 2)
            c, s = math.cos(a), math.sin(a)
            corners = tuple((cx + c * x - s * y, cy + s * x + c * y)
                            for x, y in [(-w / 2, -d / 2), (w / 2, -d / 2),
                                         (w / 2, d / 2), (-w / 2, d / 2)])
            buildings.append(Building(f"b{i}-{j}", corners, float(rng.uniform(30.0, 120.0))))
    return World(tuple(buildings), ALTITUDE_M, Area(0.0, side_m, 0.0, side_m), SUN,
                 GeoOrigin(0.0, 0.0), SAFETY_RADIUS_M)


def find_broadway() -> Path | None:
    repo = Path(autonomy.__file__).resolve().parent.parent
    for candidate in (repo / "config" / "data" / BROADWAY_NAME.name,
                      repo.parent / "shared" / BROADWAY_NAME):
        if candidate.is_file():
            return candidate
    return None


def broadway_city(path: Path) -> World:
    from autonomy.geojson import import_buildings

    buildings = import_buildings(path, BROADWAY_ORIGIN).buildings
    xy = np.array([pt for b in buildings for pt in b.footprint_m])
    lo, hi = xy.min(axis=0) - 20.0, xy.max(axis=0) + 20.0
    return World(buildings, ALTITUDE_M, Area(lo[0], hi[0], lo[1], hi[1]), SUN,
                 BROADWAY_ORIGIN, SAFETY_RADIUS_M)


def _rate(fn, n: int, repeats: int) -> float:
    """Checks per CPU second of this (single-threaded) process, best of `repeats`: CPU time
    rather than wall time, so that other jobs on a shared machine disturb the figure less."""
    fn()                                        # warm caches and indexes
    best = math.inf
    for _ in range(repeats):
        began = time.process_time()
        fn()
        best = min(best, time.process_time() - began)
    return n / max(best, 1e-9)


def _points(world: World, n: int, rng: np.random.Generator) -> np.ndarray:
    a = world.area
    return np.column_stack([rng.uniform(a.east_min_m, a.east_max_m, n),
                            rng.uniform(a.north_min_m, a.north_max_m, n)])


def _around(xy: np.ndarray, radius_m: float, rng: np.random.Generator) -> np.ndarray:
    ang = rng.uniform(0.0, 2.0 * math.pi, len(xy))
    r = radius_m * np.sqrt(rng.uniform(0.0, 1.0, len(xy)))
    return xy + np.column_stack([r * np.cos(ang), r * np.sin(ang)])


def _m(rate: float) -> str:
    return f"{rate / 1e6:.2f} M/s" if rate >= 1e5 else f"{rate / 1e3:.1f} k/s"


def bench_city(name: str, world: World, n: int, repeats: int,
               rng: np.random.Generator) -> list[str]:
    air = _points(world, n, rng)
    near = _around(air, FOOTPRINT_RADIUS_M, rng)
    n_far = max(n // 4, 1)                      # long rays cost more: a smaller batch
    far = _points(world, n_far, rng)
    step = _around(air, EDGE_M, rng)
    visible = world.camera_los(air, near)
    cam = _rate(lambda: world.camera_los(air, near), n, repeats)
    goal = GOALS_PER_S.get(name)
    verdict = f" (goal >= {_m(goal)}: {'met' if cam >= goal else 'MISSED'})" if goal else ""
    lines = [f"los {name}: {len(world.buildings)} buildings, area "
             f"{world.area.width_m:.0f} m x {world.area.height_m:.0f} m, batch {n}",
             f"  camera LoS, ground within R = {FOOTPRINT_RADIUS_M:.0f} m: {_m(cam)}"
             f"{verdict}; {visible.mean():.0%} visible"]
    anywhere = _rate(lambda: world.camera_los(air[:n_far], far), n_far, repeats)
    lines.append(f"  camera LoS, ground anywhere in D: {_m(anywhere)}")
    free = _rate(lambda: world.obstacle_free(air, step), n, repeats)
    lit = _rate(lambda: world.segments_sunlit(air, step), n, repeats)
    lines.append(f"  obstacle_free, {EDGE_M:.0f} m edges: {_m(free)}; segments_sunlit, "
                 f"{EDGE_M:.0f} m edges: {_m(lit)}; shadow {world.shadow_fraction():.0%} of D")
    small = []
    for k in (1, 10, 100):
        calls = 300
        began = time.process_time()
        for i in range(calls):
            world.camera_los(air[i:i + k], near[i:i + k])
        small.append(f"{k}: {(time.process_time() - began) / calls * 1e6:.0f} us")
    began = time.process_time()
    for i in range(3000):
        world.sunlit_at(float(air[i, 0]), float(air[i, 1]), ALTITUDE_M, 0.0)
    tick_us = (time.process_time() - began) / 3000 * 1e6
    lines.append("  one camera_los call of " + ", ".join(small)
                 + f"; sunlit_at (vehicle tick, at z): {tick_us:.1f} us")
    return lines


def bench_scaling(n: int, repeats: int, rng: np.random.Generator) -> list[str]:
    """The same city 25x larger (2,500 buildings over 5 km x 5 km): per-check cost should not
    grow with the number of buildings far away."""
    began = time.process_time()
    world = grid_city(5000.0, rng, blocks=50)
    world.prisms
    build_ms = (time.process_time() - began) * 1e3
    air = _points(world, n, rng)
    near = _around(air, FOOTPRINT_RADIUS_M, rng)
    cam = _rate(lambda: world.camera_los(air, near), n, repeats)
    return [f"los scaling: {len(world.buildings)} buildings over 5 km x 5 km (index built in "
            f"{build_ms:.0f} ms): camera LoS, ground within R: {_m(cam)}"]


def run(quick: bool) -> list[str]:
    n, repeats = (20_000, 1) if quick else (200_000, 3)
    rng = np.random.default_rng(20200)
    lines = []
    for name, side_m in (("sparse", 1000.0), ("dense", 400.0)):
        lines += bench_city(name, grid_city(side_m, rng), n, repeats, rng)
    if not quick:
        lines += bench_scaling(n, repeats, rng)
    path = find_broadway()
    if path is None:
        lines.append(f"los broadway: skipped, {BROADWAY_NAME} not found beside the repository")
    else:
        lines += bench_city("broadway", broadway_city(path), n, repeats, rng)
    return lines
