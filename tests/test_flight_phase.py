"""The reports' flight phases and building clearance (autonomy.flight_phase) on hand-made
geometry: signed clearance to buildings at least as tall as the UAV, and the at-z / transit
split of shadow and building time."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from autonomy.flight_phase import (AT_ALTITUDE_TOLERANCE_M, at_altitude, building_clearance_m,
                                   phase_figures)

# A 100 m block (0..10 x 0..10) with a 2 m courtyard in the middle, and a 30 m block at
# 20..30 x 0..10.
BLOCK = Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(4, 4), (6, 4), (6, 6), (4, 6)]])
LOW = Polygon([(20, 0), (30, 0), (30, 10), (20, 10)])
POLYGONS, HEIGHTS_M = [BLOCK, LOW], [100.0, 30.0]


@pytest.mark.parametrize("point, expect_m", [
    ((15.0, 5.0, 50.0), 5.0),       # between the blocks, above the low one: the tall one counts
    ((17.0, 5.0, 50.0), 7.0),
    ((17.0, 5.0, 10.0), 3.0),       # below 30 m the low block is an obstacle too
    ((17.0, 5.0, 30.0), 3.0),       # level with its roof counts (as a collision would)
    ((5.0, 5.0, 50.0), 1.0),        # in the courtyard: to its walls
    ((2.0, 5.0, 50.0), -2.0),       # inside: minus the distance to the nearest wall
    ((10.0, 5.0, 50.0), 0.0),       # on a wall
    ((500.0, 5.0, 50.0), 490.0),
    ((5.0, 5.0, 150.0), math.inf),  # above every roof: nothing to hit
])
def test_clearance_is_signed_and_counts_only_buildings_that_reach_the_uav(point, expect_m):
    got = building_clearance_m(POLYGONS, HEIGHTS_M, np.array([point]))
    assert got.tolist() == [pytest.approx(expect_m)]
    if expect_m == 0.0:
        assert math.copysign(1.0, got[0]) == 1.0     # 0.0, not -0.0, in a report


def test_clearance_of_a_batch_matches_one_by_one_and_a_nan_is_nan():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-20, 50, 300), rng.uniform(-20, 30, 300),
                           rng.uniform(0, 120, 300)])
    pts[7] = (np.nan, 0.0, 65.0)
    batch = building_clearance_m(POLYGONS, HEIGHTS_M, pts)
    single = [building_clearance_m(POLYGONS, HEIGHTS_M, p[None])[0] for p in pts]
    assert np.isnan(batch[7]) and np.isnan(single[7])
    assert np.allclose(np.delete(batch, 7), np.delete(single, 7))
    assert building_clearance_m([], [], pts[:3]).tolist() == [math.inf] * 3


def test_at_altitude_is_a_band_around_z():
    z = 65.0
    up = np.array([0.0, z - AT_ALTITUDE_TOLERANCE_M - 0.1, z - AT_ALTITUDE_TOLERANCE_M, z,
                   z + AT_ALTITUDE_TOLERANCE_M, z + 40.0, np.nan])
    assert at_altitude(up, z).tolist() == [False, False, True, True, True, False, False]


def test_take_off_through_shadow_is_transit_and_the_phases_add_up():
    # Rows 0.5 s apart: on the ground (dark), climbing (dark, then lit), at z (lit, then dark),
    # and an RTL far above z (dark; a real RTL would be lit, this checks the band's top).
    up = np.array([0, 0, 20, 40, 62, 65, 65, 65, 65, 120], dtype=float)
    sunlit = np.array([1, 0, 0, 1, 1, 1, 0, 0, 1, 0], dtype=bool)
    inside = np.array([0, 0, 0, 0, 0, 0, 0, 1, 0, 0], dtype=bool)
    clearance = np.array([9, 9, 8, 7, 6, 5, 4, -1, 3, 2], dtype=float)
    f = phase_figures(up, sunlit, inside, clearance, 65.0, 0.5)
    # rows 1, 2 (ground, climb) and 9 (RTL) are transit; rows 6, 7 at z
    assert f.shadow_time_transit_s == 1.5
    assert f.shadow_time_at_z_s == 1.0
    assert f.shadow_time_at_z_s + f.shadow_time_transit_s == 0.5 * (~sunlit[1:]).sum()
    assert f.time_in_building_at_z_s == 0.5 and f.time_in_building_transit_s == 0.0
    assert f.min_clearance_at_z_m == -1.0
    assert f.min_clearance_transit_m == 2.0
    never = phase_figures(np.full(3, 65.0), np.ones(3, bool), np.zeros(3, bool),
                          np.full(3, 4.0), 65.0, 0.5)
    assert never.min_clearance_transit_m == math.inf and never.shadow_time_transit_s == 0.0
