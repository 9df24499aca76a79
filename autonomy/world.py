"""The world (eq. 7-9, 11): prisms, line of sight, obstacles at flight altitude, shadows.

Immutable once built (lazily computed indexes and per-sun shadow sets are cached inside). All
batched queries take (N, 2) or (N, 3) float arrays (a single point or segment may be given as
a 1-D array) and return (N,) bool arrays. LoS is blocked only when a segment passes through a
prism's interior: grazing a vertex, running along a wall or skimming a roof does not block (a
measure-zero contact a camera sees past). Full semantics: docs/world.md.

The work is done by `autonomy.geometry.PrismSet` (grid index + vectorised edge tests); three
sets are kept: every building as a prism (camera and sun LoS, inside tests), the buildings
taller than z grown by the safety radius (flight obstacles at z), and the shadow region at z
for each sun state in use.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from autonomy.geometry import PrismSet, polygon_parts
from autonomy.scenario import Area, Building, GeoOrigin, Scenario, SunSpec, SunState
from autonomy.sun import sun_at

# Arc segments per quarter circle when growing obstacles by the safety radius; the buffer
# distance is enlarged so the polygon's chords stay at least the radius away (circumscribed).
_QUAD_SEGS = 4
# Shadow sets kept per World (one per sun state; a varying sun moves every update period).
_SHADOW_CACHE_SIZE = 64
# |up - z| below this counts as flying at z, where the precomputed shadow at z answers b(t).
_AT_ALTITUDE_TOL_M = 1e-6


def building_polygon(b: Building) -> Polygon:
    return Polygon(b.footprint_m, holes=list(b.holes_m))


def shadow_of(footprint: Polygon, height_m: float, altitude_m: float, sun: SunState) -> Polygon:
    """Shadow at altitude z of a prism taller than z: the footprint swept along the anti-sun
    horizontal direction by (h - z) / tan(elevation). Empty if h <= z."""
    if height_m <= altitude_m:
        return Polygon()
    if sun.elevation_rad <= 0.0:
        raise ValueError("sun below the horizon: everything is in shadow")
    length = (height_m - altitude_m) / math.tan(sun.elevation_rad)
    dx, dy = -math.sin(sun.azimuth_rad) * length, -math.cos(sun.azimuth_rad) * length
    shifted = shapely.affinity.translate(footprint, dx, dy)
    parts = [footprint, shifted]
    for ring in [footprint.exterior, *footprint.interiors]:
        coords = list(ring.coords)
        for (ax, ay), (bx, by) in zip(coords[:-1], coords[1:]):
            quad = Polygon([(ax, ay), (bx, by), (bx + dx, by + dy), (ax + dx, ay + dy)])
            if quad.area > 0:
                parts.append(quad)
    return unary_union(parts)


@dataclass(frozen=True, eq=False)
class _Shadow:
    """The shadow region at z for one sun state."""

    dark: bool                  # sun at or below the horizon: everything is in shadow
    geometry: object            # shapely (Multi)Polygon, prepared
    prisms: PrismSet            # its polygons as a 2D set


def _as_xy(a) -> np.ndarray:
    return np.asarray(a, dtype=float).reshape(-1, 2)


def _as_xyz(a) -> np.ndarray:
    return np.asarray(a, dtype=float).reshape(-1, 3)


@dataclass(frozen=True)
class World:
    buildings: tuple[Building, ...]
    altitude_m: float
    area: Area
    sun: SunSpec
    origin: GeoOrigin
    safety_radius_m: float = 0.0
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "World":
        return cls(scenario.buildings, scenario.altitude_m, scenario.area, scenario.sun,
                   scenario.origin, scenario.planner.safety_radius_m)

    # --- geometry -------------------------------------------------------------------------
    @cached_property
    def polygons(self) -> tuple[Polygon, ...]:
        return tuple(building_polygon(b) for b in self.buildings)

    @cached_property
    def heights_m(self) -> np.ndarray:
        return np.array([b.height_m for b in self.buildings], dtype=float)

    @cached_property
    def prisms(self) -> PrismSet:
        """Every building as a prism (eq. 7): what blocks the camera and the sun."""
        return PrismSet.build(self.polygons, self.heights_m)

    @cached_property
    def obstacles(self):
        """Buildings at least z tall, grown by the safety radius: the no-fly set at altitude z
        (prepared shapely geometry). A roof exactly at z counts: `inside_building` takes the
        prism closed, so flying level with a roof would be a collision."""
        tall = [p for p, b in zip(self.polygons, self.buildings) if b.height_m >= self.altitude_m]
        geom = unary_union(tall) if tall else Polygon()
        if self.safety_radius_m > 0 and not geom.is_empty:
            grow_m = self.safety_radius_m / math.cos(math.pi / (4 * _QUAD_SEGS))
            geom = geom.buffer(grow_m, quad_segs=_QUAD_SEGS)
        shapely.prepare(geom)
        return geom

    @cached_property
    def _obstacle_set(self) -> PrismSet:
        parts = polygon_parts(self.obstacles)
        return PrismSet.build(parts, np.full(len(parts), np.inf))

    def inside_building(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points -> inside some prism (eq. 7), boundary included. A non-finite point is
        inside nothing."""
        return self.prisms.points_inside(_as_xyz(points), closed=True)

    def los(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """LOS(p, q) of eq. 9 for (N, 3) segment endpoints; a non-finite endpoint has no LoS."""
        p, q = _as_xyz(p), _as_xyz(q)
        if len(p) != len(q):
            raise ValueError(f"los: {len(p)} start points but {len(q)} end points")
        return ~self.prisms.segments_blocked(p, q)

    def camera_los(self, air_xy: np.ndarray, ground_xy: np.ndarray) -> np.ndarray:
        """LoS between UAVs at altitude z and ground points: (N, 2) each. Every building
        blocks, also those lower than z."""
        air_xy, ground_xy = _as_xy(air_xy), _as_xy(ground_xy)
        if len(air_xy) != len(ground_xy):
            raise ValueError(f"camera_los: {len(air_xy)} air points but {len(ground_xy)} "
                             f"ground points")
        p = np.empty((len(air_xy), 3))
        p[:, :2] = air_xy
        p[:, 2] = self.altitude_m
        q = np.zeros((len(ground_xy), 3))
        q[:, :2] = ground_xy
        return ~self.prisms.segments_blocked(p, q)

    def in_area(self, xy: np.ndarray) -> np.ndarray:
        """Points in the closed rectangle D (a NaN is not)."""
        xy = _as_xy(xy)
        a = self.area
        return ((xy[:, 0] >= a.east_min_m) & (xy[:, 0] <= a.east_max_m)
                & (xy[:, 1] >= a.north_min_m) & (xy[:, 1] <= a.north_max_m))

    def outside_area_m(self, xy: np.ndarray) -> np.ndarray:
        """How far each point is outside D (0 inside)."""
        xy = _as_xy(xy)
        a = self.area
        dx = np.maximum(np.maximum(a.east_min_m - xy[:, 0], xy[:, 0] - a.east_max_m), 0.0)
        dy = np.maximum(np.maximum(a.north_min_m - xy[:, 1], xy[:, 1] - a.north_max_m), 0.0)
        return np.hypot(dx, dy)

    def obstacle_free(self, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
        """Horizontal segments at altitude z that do not enter the interior of a building
        taller than z grown by the safety radius (touching its boundary is allowed)."""
        a_xy, b_xy = _as_xy(a_xy), _as_xy(b_xy)
        return ~self._obstacle_set.segments_blocked_2d(a_xy, b_xy)

    # --- sun ------------------------------------------------------------------------------
    def _sun_key(self, t_s: float):
        spec = self.sun
        if spec.fixed is not None or not spec.varying:
            return None
        return math.floor(max(0.0, t_s) / spec.update_period_s)

    def sun_state(self, t_s: float) -> SunState:
        # The solar-position algorithm costs tens of microseconds and the vehicle step asks
        # every tick; the sun only moves once per update period, so cache per period.
        key = ("sun", self._sun_key(t_s))
        sun = self._cache.get(key)
        if sun is None:
            sun = sun_at(self.sun, self.origin, t_s)
            self._cache[key] = sun
        return sun

    def sun_elevation_rad(self, t_s: float) -> float:
        return self.sun_state(t_s).elevation_rad

    def _shadow(self, t_s: float) -> _Shadow:
        sun = self.sun_state(t_s)
        lru: OrderedDict = self._cache.setdefault("shadow", OrderedDict())
        hit = lru.get(sun)
        if hit is not None:
            lru.move_to_end(sun)
            return hit
        if sun.elevation_rad <= 0.0:
            a = self.area
            geom = box(a.east_min_m, a.north_min_m, a.east_max_m, a.north_max_m)
            parts: list[Polygon] = []
            dark = True
        else:
            pieces = [shadow_of(p, b.height_m, self.altitude_m, sun)
                      for p, b in zip(self.polygons, self.buildings)]
            geom = unary_union([g for g in pieces if not g.is_empty]) if pieces else Polygon()
            parts = polygon_parts(geom)
            dark = False
        shapely.prepare(geom)
        entry = _Shadow(dark, geom, PrismSet.build(parts, np.full(len(parts), np.inf)))
        lru[sun] = entry
        if len(lru) > _SHADOW_CACHE_SIZE:
            lru.popitem(last=False)
        return entry

    def shadows(self, t_s: float = 0.0):
        """Union of shadow regions at altitude z at time t (prepared shapely geometry). With
        the sun at or below the horizon it is the whole area D (and everything is dark)."""
        return self._shadow(t_s).geometry

    def shadow_fraction(self, t_s: float = 0.0) -> float:
        """Share of the area D that lies in shadow at altitude z at time t, in [0, 1]."""
        sh = self._shadow(t_s)
        if sh.dark:
            return 1.0
        a = self.area
        d = box(a.east_min_m, a.north_min_m, a.east_max_m, a.north_max_m)
        if d.area <= 0.0:
            return 0.0
        return float(min(1.0, sh.geometry.intersection(d).area / d.area))

    def sunlit(self, xy: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """b(t) for points at altitude z; a point on a shadow's edge counts as sunlit."""
        xy = _as_xy(xy)
        sh = self._shadow(t_s)
        if sh.dark:
            return np.zeros(len(xy), dtype=bool)
        finite = np.isfinite(xy).all(axis=1)
        return finite & ~shapely.contains_xy(sh.geometry, xy[:, 0], xy[:, 1])

    def shadow_depth_m(self, xy: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """For points at altitude z: how far inside a shadow each is (the distance to the
        nearest sunlit point, 0 for a sunlit one; inf when the sun is down)."""
        xy = _as_xy(xy)
        sh = self._shadow(t_s)
        if sh.dark:
            return np.full(len(xy), np.inf)
        depth = np.zeros(len(xy))
        inside = ~self.sunlit(xy, t_s) & np.isfinite(xy).all(axis=1)
        if inside.any():
            pts = shapely.points(xy[inside])
            depth[inside] = shapely.distance(shapely.boundary(sh.geometry), pts)
        return depth

    def segments_sunlit(self, a_xy: np.ndarray, b_xy: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Horizontal segments at altitude z that never enter a shadow's interior."""
        a_xy, b_xy = _as_xy(a_xy), _as_xy(b_xy)
        sh = self._shadow(t_s)
        if sh.dark:
            return np.zeros(len(a_xy), dtype=bool)
        return ~sh.prisms.segments_blocked_2d(a_xy, b_xy)

    @cached_property
    def _max_height_m(self) -> float:
        return float(self.heights_m.max()) if len(self.heights_m) else 0.0

    def sunlit_at(self, east_m: float, north_m: float, up_m: float, t_s: float) -> bool:
        """b(t) for one point at any altitude: LoS toward the sun against every prism."""
        sun = self.sun_state(t_s)
        if sun.elevation_rad <= 0.0:
            return False
        if not (math.isfinite(east_m) and math.isfinite(north_m) and math.isfinite(up_m)):
            return False
        if up_m >= self._max_height_m:
            return True
        if abs(up_m - self.altitude_m) <= _AT_ALTITUDE_TOL_M:
            return not self._shadow(t_s).prisms.point_in_interior(east_m, north_m)
        # Far enough along the sun ray to rise above the tallest roof.
        far_m = (self._max_height_m - up_m) / math.sin(sun.elevation_rad) + 1.0
        e, n, u = sun.toward_sun_enu
        p = np.array([[east_m + far_m * e, north_m + far_m * n, up_m + far_m * u]])
        q = np.array([[east_m, north_m, up_m]])
        return bool(self.los(p, q)[0])
