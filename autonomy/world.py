"""The world (eq. 7-9, 11): prisms, line of sight, obstacles at flight altitude, shadows.

Immutable once built. All batched queries take (N, 2) or (N, 3) float arrays and return (N,)
bool arrays. LoS is blocked only when a segment passes through a prism's interior: grazing a
vertex or running along a wall does not block (a measure-zero contact a camera sees past).

NOTE: first, straightforward shapely implementation, to be replaced by the indexed,
vectorised one (same API).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from autonomy.scenario import Area, Building, GeoOrigin, Scenario, SunSpec, SunState
from autonomy.sun import sun_at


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
    def obstacles(self):
        """Buildings taller than z, grown by the safety radius: the no-fly set at altitude z."""
        tall = [p for p, b in zip(self.polygons, self.buildings) if b.height_m > self.altitude_m]
        geom = unary_union(tall) if tall else Polygon()
        if self.safety_radius_m > 0 and not geom.is_empty:
            geom = geom.buffer(self.safety_radius_m)
        shapely.prepare(geom)
        return geom

    def inside_building(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points -> inside some prism (eq. 7), boundary included."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        out = np.zeros(len(pts), dtype=bool)
        for poly, h in zip(self.polygons, self.heights_m):
            inside = shapely.covers(poly, shapely.points(pts[:, :2])) & (pts[:, 2] <= h) \
                & (pts[:, 2] >= 0.0)
            out |= inside
        return out

    def los(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """LOS(p, q) of eq. 9 for (N, 3) segment endpoints."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.ones(len(p), dtype=bool)
        for i in range(len(p)):
            out[i] = self._los_one(p[i], q[i])
        return out

    def _los_one(self, p: np.ndarray, q: np.ndarray) -> bool:
        for poly, h in zip(self.polygons, self.heights_m):
            lo, hi = 0.0, 1.0
            dz = p[2] - q[2]
            if abs(dz) < 1e-12:
                if q[2] > h:
                    continue
            else:
                s_h = (h - q[2]) / dz          # parameter where the segment is at height h
                if dz > 0:
                    hi = min(hi, s_h)
                else:
                    lo = max(lo, s_h)
                if hi <= lo:
                    continue
            a = q[:2] + lo * (p[:2] - q[:2])
            b = q[:2] + hi * (p[:2] - q[:2])
            geom = LineString([a, b]) if np.any(a != b) else Point(a)
            if geom.intersects(poly) and not geom.touches(poly):
                return False
        return True

    def camera_los(self, air_xy: np.ndarray, ground_xy: np.ndarray) -> np.ndarray:
        """LoS between UAVs at altitude z and ground points: (N, 2) each."""
        air_xy = np.atleast_2d(air_xy)
        ground_xy = np.atleast_2d(ground_xy)
        p = np.column_stack([air_xy, np.full(len(air_xy), self.altitude_m)])
        q = np.column_stack([ground_xy, np.zeros(len(ground_xy))])
        return self.los(p, q)

    def in_area(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        a = self.area
        return ((xy[:, 0] >= a.east_min_m) & (xy[:, 0] <= a.east_max_m)
                & (xy[:, 1] >= a.north_min_m) & (xy[:, 1] <= a.north_max_m))

    def obstacle_free(self, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
        """Horizontal segments at altitude z clear of buildings taller than z (+ safety)."""
        a_xy, b_xy = np.atleast_2d(a_xy), np.atleast_2d(b_xy)
        lines = shapely.linestrings(np.stack([a_xy, b_xy], axis=1))
        return ~shapely.intersects(self.obstacles, lines)

    # --- sun ------------------------------------------------------------------------------
    def sun_state(self, t_s: float) -> SunState:
        return sun_at(self.sun, self.origin, t_s)

    def sun_elevation_rad(self, t_s: float) -> float:
        return self.sun_state(t_s).elevation_rad

    def shadows(self, t_s: float = 0.0):
        """Union of shadow regions at altitude z at time t (prepared shapely geometry)."""
        sun = self.sun_state(t_s)
        key = ("shadow", sun)
        if key not in self._cache:
            parts = [shadow_of(p, b.height_m, self.altitude_m, sun)
                     for p, b in zip(self.polygons, self.buildings)]
            geom = unary_union(parts) if parts else Polygon()
            shapely.prepare(geom)
            self._cache[key] = geom
        return self._cache[key]

    def sunlit(self, xy: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """b(t) for points at altitude z; a point on a shadow's edge counts as sunlit."""
        xy = np.atleast_2d(xy)
        sh = self.shadows(t_s)
        return ~shapely.contains_xy(sh, xy[:, 0], xy[:, 1])

    def segments_sunlit(self, a_xy: np.ndarray, b_xy: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Horizontal segments at altitude z that never enter a shadow's interior."""
        a_xy, b_xy = np.atleast_2d(a_xy), np.atleast_2d(b_xy)
        lines = shapely.linestrings(np.stack([a_xy, b_xy], axis=1))
        sh = self.shadows(t_s)
        return ~(shapely.intersects(sh, lines) & ~shapely.touches(sh, lines))

    def sunlit_at(self, east_m: float, north_m: float, up_m: float, t_s: float) -> bool:
        """b(t) for one point at any altitude: LoS toward the sun against every prism."""
        sun = self.sun_state(t_s)
        if sun.elevation_rad <= 0.0:
            return False
        far_m = 10_000.0
        e, n, u = sun.toward_sun_enu
        p = np.array([[east_m + far_m * e, north_m + far_m * n, up_m + far_m * u]])
        q = np.array([[east_m, north_m, up_m]])
        return bool(self.los(p, q)[0])
