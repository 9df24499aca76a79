"""A conservative occupancy grid for the planner's motion check.

The exact checks of `autonomy.world.World` cost a fraction of a millisecond per call; an RRT
makes hundreds of calls per plan. `GridMotionCheck` answers the same question ("does this
segment stay in D, clear of buildings taller than z and out of shadow?") with table look-ups,
and errs only on the safe side:

- a cell is *free* when the disc of radius rho = cell * sqrt(2) / 2 + spacing / 2 around its
  centre lies inside D and misses both the grown obstacles and the shadows (shapely: the
  centre lies outside the invalid set grown by rho);
- a segment is sampled every <= `spacing_m`; every point of it lies within spacing / 2 of a
  sample, every sample within cell * sqrt(2) / 2 of its cell's centre, so if all sampled cells are
  free the whole segment is clear of the invalid set.

So a grid-valid motion is a world-valid motion; the price is up to about rho + cell (~4-5 m
with the defaults) of extra clearance from shadows and obstacles, and passages narrower than
that are closed. One grid per sun state, built on first use (tens of milliseconds for 1 km^2,
seconds for a 2 km x 2 km city of 400 buildings at 1 m cells).

A grid is a pure function of `grid_key`'s inputs, so processes planning over the same world
can share it: with a `grid_source` the check asks it for the array by key (the onboard
service's file cache, `autonomy.onboard.grid_cache`) instead of building it, and keeps no
I/O of its own.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import shapely

from autonomy.rrt import SunMemo, arc_coefficients


_QUAD_SEGS = 4
_ARC_CACHE_SIZE = 256
# Grids kept (oldest dropped first): enough for a 200 s horizon at a 60 s sun update period.
_GRIDS_KEPT = 8
# Extra growth so a cell centre within float rounding of the grown boundary is never free.
_HAIR_M = 1e-6
# Grid cell side (m) every planner uses (navigator, simulator); the scenario loader bounds
# D's area in these cells (autonomy.scenario_load.MAX_PLAN_GRID_CELLS).
DEFAULT_CELL_M = 1.0


# Bump when the grid's meaning changes (cell layout, margins, rasterisation): old cached grids
# then stop matching.
GRID_FORMAT = 1


class GridSource(Protocol):
    """Where grids come from: the padded `free` array for `key`, calling `build()` (pure, the
    same result for the same key) when it has no valid copy."""

    def __call__(self, key: str, shape: tuple[int, int],
                 build: Callable[[], np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class _Grid:
    east0_m: float
    north0_m: float
    cell_m: float
    free: np.ndarray         # (nx + 2, ny + 2) bool with a False border; cell (i, j) of D
                             # spans east0 + i*cell ... and is stored at [i + 1, j + 1]

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        nx, ny = self.free.shape
        # Anything outside D lands on the False border; fmax/fmin send NaN there too.
        i = np.fmin(np.fmax((x - self.east0_m) / self.cell_m + 1.0, 0.0), nx - 1)
        j = np.fmin(np.fmax((y - self.north0_m) / self.cell_m + 1.0, 0.0), ny - 1)
        return self.free_flat[i.astype(np.intp) * ny + j.astype(np.intp)]

    @property
    def free_flat(self) -> np.ndarray:
        return self.free.reshape(-1)


class GridMotionCheck:
    """A `autonomy.rrt.MotionCheck` backed by conservative grids of one world (see module)."""

    def __init__(self, world, cell_m: float = DEFAULT_CELL_M, spacing_m: float = 1.0, *,
                 shadows: bool = True, shadow_margin_m: float = 0.0,
                 grid_source: GridSource | None = None) -> None:
        """`shadows=False`: buildings and D only (for plans that may cross shadow when the
        battery allows, `shadow_rule: energy_margin`). `shadow_margin_m`: extra clearance
        from shadows (PlannerSettings.shadow_margin_m), for paths flown by a tracker.
        `grid_source`: shared grids by content key (see module); None builds them here."""
        if cell_m <= 0 or spacing_m <= 0:
            raise ValueError("cell_m and spacing_m must be positive")
        self.world = world
        self.shadows = bool(shadows)
        self.cell_m = float(cell_m)
        self.spacing_m = float(spacing_m)
        self.margin_m = self.cell_m * math.sqrt(0.5) + 0.5 * self.spacing_m
        if not (math.isfinite(shadow_margin_m) and shadow_margin_m >= 0.0):
            raise ValueError("shadow_margin_m must be finite and >= 0")
        self.shadow_margin_m = float(shadow_margin_m)
        self._grids: dict[object, _Grid] = {}
        self._sun = SunMemo(world)
        self._obstacles_grown = None
        self._arc_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self.grid_source = grid_source
        self._world_digest: bytes | None = None

    def grid(self, t_s: float) -> _Grid:
        # Without shadows the grid does not depend on the sun: one key.
        sun = self._sun(float(t_s)) if self.shadows else None
        grid = self._grids.get(sun)
        if grid is None:
            grid = self._fetch(float(t_s), sun)
            # A moving sun makes a new grid every update period; a plan's horizon spans a few.
            while len(self._grids) >= _GRIDS_KEPT:
                self._grids.pop(next(iter(self._grids)))
            self._grids[sun] = grid
        return grid

    def _shape(self) -> tuple[int, int]:
        a = self.world.area
        nx = max(1, int(math.ceil((a.east_max_m - a.east_min_m) / self.cell_m)))
        ny = max(1, int(math.ceil((a.north_max_m - a.north_min_m) / self.cell_m)))
        return nx, ny

    def grid_key(self, sun) -> str:
        """Hex digest of everything the grid for this sun state depends on: the buildings
        (footprints, heights), D, z, the safety radius, the sun, cell, spacing and margins."""
        if self._world_digest is None:
            w = self.world
            h = hashlib.sha256()
            for poly in w.polygons:
                h.update(shapely.to_wkb(poly, output_dimension=2, byte_order=1))
            h.update(np.asarray(w.heights_m, dtype="<f8").tobytes())
            a = w.area
            h.update(repr((a.east_min_m, a.east_max_m, a.north_min_m, a.north_max_m,
                           float(w.altitude_m), float(w.safety_radius_m))).encode())
            self._world_digest = h.digest()
        h = hashlib.sha256(self._world_digest)
        sun_part = None if sun is None else (float(sun.azimuth_rad), float(sun.elevation_rad))
        h.update(repr((GRID_FORMAT, self.cell_m, self.spacing_m, self.margin_m, self.shadows,
                       self.shadow_margin_m, sun_part)).encode())
        return h.hexdigest()

    def _fetch(self, t_s: float, sun) -> _Grid:
        a = self.world.area
        if self.grid_source is None:
            return self._build(t_s, sun)
        nx, ny = self._shape()
        shape = (nx + 2, ny + 2)
        free = self.grid_source(self.grid_key(sun), shape, lambda: self._build(t_s, sun).free)
        if free.shape != shape or free.dtype != bool:
            # A source that breaks its contract must not decide what is free.
            return self._build(t_s, sun)
        return _Grid(a.east_min_m, a.north_min_m, self.cell_m, free)

    def _build(self, t_s: float, sun) -> _Grid:
        a = self.world.area
        c = self.cell_m
        nx, ny = self._shape()
        if sun is not None and sun.elevation_rad <= 0.0:
            return _Grid(a.east_min_m, a.north_min_m, c, np.zeros((nx + 2, ny + 2), dtype=bool))
        cx = a.east_min_m + c * (np.arange(nx) + 0.5)
        cy = a.north_min_m + c * (np.arange(ny) + 0.5)
        gx, gy = np.meshgrid(cx, cy, indexing="ij")
        if self._obstacles_grown is None:
            self._obstacles_grown = _grown(self.world.obstacles, self.margin_m)
        r = self.margin_m
        free = ((gx - r >= a.east_min_m) & (gx + r <= a.east_max_m)
                & (gy - r >= a.north_min_m) & (gy + r <= a.north_max_m))
        shade = (_grown(self.world.shadows(t_s), self.margin_m + self.shadow_margin_m)
                 if sun is not None else None)
        for geom in (self._obstacles_grown, shade):
            if geom is not None:
                free &= ~rasterize(geom, a.east_min_m, a.north_min_m, c, nx, ny)
        padded = np.zeros((nx + 2, ny + 2), dtype=bool)
        padded[1:-1, 1:-1] = free
        return _Grid(a.east_min_m, a.north_min_m, c, padded)

    def in_area(self, xy: np.ndarray) -> np.ndarray:
        return self.world.in_area(xy)

    def _arcs(self, pairs: tuple[complex, ...], dt_s: float, n: int
              ) -> tuple[np.ndarray, np.ndarray]:
        key = (pairs, dt_s, n)
        hit = self._arc_cache.get(key)
        if hit is None:
            u = np.linspace(0.0, dt_s, n)[None, :]
            v = np.array([p.real for p in pairs])[:, None]
            w = np.array([p.imag for p in pairs])[:, None]
            hit = arc_coefficients(v, w, u)
            if len(self._arc_cache) > _ARC_CACHE_SIZE:
                self._arc_cache.clear()
            self._arc_cache[key] = hit
        return hit

    def motions_valid(self, x: np.ndarray, y: np.ndarray, th: np.ndarray, v: np.ndarray,
                      w: np.ndarray, t_s: np.ndarray, dt_s: float) -> np.ndarray:
        """Whole unicycle arcs (v, w held for dt from (x, y, th) at t): sampled every
        <= spacing_m of arc length, so every arc point is within spacing / 2 of a sample."""
        x = np.asarray(x, dtype=float)
        if x.size == 0:
            return np.zeros(0, dtype=bool)
        v = np.asarray(v, dtype=float)
        w = np.asarray(w, dtype=float)
        # Few distinct controls: their sampled arcs come from a small table.
        pairs, inverse = np.unique(v + 1j * w, return_inverse=True)
        n = int(np.ceil(float(np.abs(pairs.real).max()) * dt_s / self.spacing_m)) + 1
        a_tab, b_tab = self._arcs(tuple(pairs.tolist()), float(dt_s), max(2, n))
        return self.arcs_valid(x, y, th, a_tab[inverse.reshape(-1)], b_tab[inverse.reshape(-1)],
                               t_s)

    def samples_per_arc(self, length_m: float) -> int:
        """Samples an arc of this length needs (ends included) so that no point of it is
        farther than spacing / 2 from a sample."""
        return max(2, int(math.ceil(length_m / self.spacing_m)) + 1)

    def arcs_valid(self, x: np.ndarray, y: np.ndarray, th: np.ndarray, a: np.ndarray,
                   b: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """Arcs given by their sample offsets in each start's own frame (`arc_coefficients`
        at evenly spaced times, (M, n) each, spaced <= spacing_m along the arc): all samples
        in free cells."""
        x = np.asarray(x, dtype=float)
        th = np.asarray(th, dtype=float)
        c, s_ = np.cos(th)[:, None], np.sin(th)[:, None]
        px = x[:, None] + a * c + b * s_
        py = np.asarray(y, dtype=float)[:, None] + a * s_ - b * c
        t = np.asarray(t_s, dtype=float).reshape(-1)
        if t.size and self._sun(float(t.min())) == self._sun(float(t.max())):
            return self.grid(float(t.min())).lookup(px, py).all(axis=1)
        out = np.ones(len(x), dtype=bool)
        for t_u in np.unique(t):
            sel = t == t_u
            out[sel] = self.grid(float(t_u)).lookup(px[sel], py[sel]).all(axis=1)
        return out

    def __call__(self, a_xy: np.ndarray, b_xy: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        a_xy = np.asarray(a_xy, dtype=float).reshape(-1, 2)
        b_xy = np.asarray(b_xy, dtype=float).reshape(-1, 2)
        n = len(a_xy)
        if n == 0:
            return np.zeros(0, dtype=bool)
        t = np.broadcast_to(np.asarray(t_s, dtype=float), (n,))
        ok = self.world.in_area(a_xy) & self.world.in_area(b_xy)
        seg_len = np.hypot(*(b_xy - a_xy).T)
        m = int(np.ceil(np.nanmax(np.where(np.isfinite(seg_len), seg_len, 0.0))
                        / self.spacing_m)) + 1
        u = np.linspace(0.0, 1.0, max(2, m))
        px = a_xy[:, 0:1] + (b_xy[:, 0:1] - a_xy[:, 0:1]) * u[None, :]
        py = a_xy[:, 1:2] + (b_xy[:, 1:2] - a_xy[:, 1:2]) * u[None, :]
        t_lo, t_hi = float(t.min()), float(t.max())
        sun_lo = self._sun(t_lo)
        # The sun moves one way over a plan's horizon: equal at both ends means constant.
        if sun_lo == self._sun(t_hi):
            return ok & self.grid(t_lo).lookup(px, py).all(axis=1)
        unique_t, inverse = np.unique(t, return_inverse=True)
        for u_i, t_u in enumerate(unique_t):
            sel = inverse == u_i
            ok[sel] &= self.grid(float(t_u)).lookup(px[sel], py[sel]).all(axis=1)
        return ok


def rasterize(geom, east0_m: float, north0_m: float, cell_m: float, nx: int, ny: int
              ) -> np.ndarray:
    """(nx, ny) bool: cell centres inside the (Multi)Polygon `geom`, by an even-odd scanline
    fill over all its rings (the parts of a union do not overlap). A centre within float
    rounding of the boundary may fall either way: callers grow `geom` by a hair for that."""
    out = np.zeros((ny, nx + 1), dtype=np.int32)
    rings = shapely.get_rings(shapely.get_parts(geom))
    if len(rings) == 0:
        return np.zeros((nx, ny), dtype=bool)
    coords, ring = shapely.get_coordinates(rings, return_index=True)
    same = ring[:-1] == ring[1:]
    a, b = coords[:-1][same], coords[1:][same]
    ya, yb = a[:, 1], b[:, 1]
    sloped = ya != yb
    a, b, ya, yb = a[sloped], b[sloped], ya[sloped], yb[sloped]
    lo, hi = np.minimum(ya, yb), np.maximum(ya, yb)
    # Rows whose centre y_j = north0 + cell (j + 1/2) lies in [lo, hi): half-open, so a vertex
    # shared by two edges is counted once and every row crosses a closed ring an even number
    # of times.
    j0 = np.clip(np.ceil((lo - north0_m) / cell_m - 0.5), 0, ny).astype(np.int64)
    j1 = np.clip(np.ceil((hi - north0_m) / cell_m - 0.5), 0, ny).astype(np.int64)
    counts = np.maximum(j1 - j0, 0)
    total = int(counts.sum())
    if total == 0:
        return np.zeros((nx, ny), dtype=bool)
    edge = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    row = j0[edge] + (np.arange(total) - starts[edge])
    y = north0_m + cell_m * (row + 0.5)
    ea, eb = a[edge], b[edge]
    x = ea[:, 0] + (y - ea[:, 1]) * (eb[:, 0] - ea[:, 0]) / (eb[:, 1] - ea[:, 1])
    order = np.lexsort((x, row))
    x, row = x[order], row[order]
    x_in, x_out, r = x[0::2], x[1::2], row[0::2]
    # Cells whose centre x_i = east0 + cell (i + 1/2) lies in [x_in, x_out].
    i0 = np.clip(np.ceil((x_in - east0_m) / cell_m - 0.5), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor((x_out - east0_m) / cell_m - 0.5) + 1, 0, nx).astype(np.int64)
    span = i1 > i0
    np.add.at(out, (r[span], i0[span]), 1)
    np.add.at(out, (r[span], i1[span]), -1)
    return (np.cumsum(out[:, :nx], axis=1) > 0).T


def _grown(geom, margin_m: float):
    if geom is None or geom.is_empty:
        return None
    # Round joins are drawn with chords inside the true circle: grow by the chord's sagitta
    # more so the grown set still contains every point within margin_m.
    grown = geom.buffer(margin_m / math.cos(math.pi / (4 * _QUAD_SEGS)) + _HAIR_M,
                        quad_segs=_QUAD_SEGS)
    shapely.prepare(grown)
    return grown
