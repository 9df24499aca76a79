"""Flight phases and building clearance of a UAV's recorded samples, for the run reports.

Both reports (`sunpatrol simulate`'s, built by `autonomy.mission`, and the SITL recorder's,
`fleet.recorder`) split each UAV's samples into two phases, so that a take-off from a shadowed
street does not read as flight in shadow at the mission altitude:

- **at z**: |up - z| <= `AT_ALTITUDE_TOLERANCE_M`, the mission phase (the paper's UAVs fly only
  at z; the in-process simulator's UAVs are always there unless an empty battery sinks them);
- **transit**: every other sample: on the ground, take-off and climb, descent, landing, and an
  RTL at its own altitude (the emulator's RTL_ALT is above the tallest roof).

A sample's phase is that of its own altitude; a time figure counts row k (the interval
[t_k-1, t_k] it closes) in the phase of row k.

Clearance is horizontal, per sample: the distance from the UAV to the nearest wall of the
buildings at least as tall as the UAV's altitude (only those can be hit at that height),
negative inside one (minus the distance to that building's nearest wall), inf when no
building reaches the altitude. 2D at the sample's altitude; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

# Within this of z a UAV counts as flying the mission: wide enough for an altitude hold's
# error (the emulator's lands exactly on z), narrow enough that a climb or descent at the
# 2.5 m/s limit crosses the band in about 4 s. The recorder's 5 m survey band, now shared.
AT_ALTITUDE_TOLERANCE_M = 5.0


def at_altitude(up_m: np.ndarray, altitude_m: float) -> np.ndarray:
    """True where |up - z| <= AT_ALTITUDE_TOLERANCE_M (a NaN height is not at z)."""
    return np.abs(np.asarray(up_m, dtype=float) - altitude_m) <= AT_ALTITUDE_TOLERANCE_M


def building_clearance_m(polygons, heights_m: np.ndarray, points_xyz: np.ndarray) -> np.ndarray:
    """(N, 3) east/north/up points -> (N,) signed horizontal clearance in metres to the walls of
    the buildings (shapely footprints `polygons`, `heights_m`) with height >= the point's up:
    > 0 outside (to the nearest wall, a courtyard's included), 0 on a wall, < 0 inside (minus
    the distance to the nearest wall of the building it is in), inf if no building is that
    tall, NaN for a non-finite point."""
    pts = np.asarray(points_xyz, dtype=float).reshape(-1, 3)
    heights = np.asarray(heights_m, dtype=float)
    out = np.full(len(pts), np.inf)
    finite = np.isfinite(pts).all(axis=1)
    out[~finite] = np.nan
    if not len(heights):
        return out
    polys = np.asarray(polygons, dtype=object)
    order = np.argsort(heights, kind="stable")
    # The buildings at least as tall as a point are a suffix of the height order: group the
    # points by it, one spatial index per group (at z every sample of a mission is one group).
    first = np.searchsorted(heights[order], pts[:, 2], side="left")
    geoms = shapely.points(pts[:, 0], pts[:, 1])
    for start in np.unique(first[finite & (first < len(heights))]):
        members = np.flatnonzero(finite & (first == start))
        candidates = order[start:]
        tree = shapely.STRtree(polys[candidates])
        _, d = tree.query_nearest(geoms[members], return_distance=True, all_matches=False)
        out[members] = d
        # Distance to a polygon is 0 inside it (and on its wall): the depth is the distance to
        # the boundary of the building it is in, the deepest if footprints overlap.
        inner = members[d == 0.0]
        if inner.size:
            qi, gi = tree.query(geoms[inner], predicate="intersects")
            depth = shapely.distance(geoms[inner[qi]], shapely.boundary(polys[candidates[gi]]))
            deepest = np.zeros(len(pts))
            np.maximum.at(deepest, inner[qi], depth)
            # 0.0 - x, not -x: a point on a wall gets 0.0, not -0.0, in the report.
            out[inner] = 0.0 - deepest[inner]
    return out


@dataclass(frozen=True)
class PhaseFigures:
    """One UAV's figures split by phase (see the module docstring)."""

    shadow_time_at_z_s: float
    shadow_time_transit_s: float
    time_in_building_at_z_s: float
    time_in_building_transit_s: float
    min_clearance_at_z_m: float        # inf: no sample in the phase, or no building that tall
    min_clearance_transit_m: float


def phase_figures(up_m: np.ndarray, sunlit: np.ndarray, inside: np.ndarray,
                  clearance_m: np.ndarray, altitude_m: float, dt_s: float) -> PhaseFigures:
    """From one UAV's (K+1,) rows: height, b(t_k), inside a building, clearance. Row 0 is the
    start; times count rows 1..K, dt each, as the totals `shadow_time_s` and
    `time_in_building_s` do, so each total is the sum of its two phases."""
    at_z = at_altitude(up_m, altitude_m)
    dark = ~np.asarray(sunlit, dtype=bool)[1:]
    hit = np.asarray(inside, dtype=bool)[1:]
    z_after = at_z[1:]
    clear = np.asarray(clearance_m, dtype=float)

    def lowest(mask: np.ndarray) -> float:
        values = clear[mask]
        values = values[~np.isnan(values)]
        return float(values.min()) if values.size else math.inf

    return PhaseFigures(
        shadow_time_at_z_s=float((dark & z_after).sum() * dt_s),
        shadow_time_transit_s=float((dark & ~z_after).sum() * dt_s),
        time_in_building_at_z_s=float((hit & z_after).sum() * dt_s),
        time_in_building_transit_s=float((hit & ~z_after).sum() * dt_s),
        min_clearance_at_z_m=lowest(at_z),
        min_clearance_transit_m=lowest(~at_z))
