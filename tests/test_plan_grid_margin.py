"""The planner's shadow margin: a path tracked in closed loop deviates from the plan by a
metre or two, so plans keep `shadow_margin_m` away from shadows (found by SITL runs whose
UAVs clipped shadow corners by 0.4 m with a zero margin)."""

import math

import numpy as np
import pytest

from autonomy.plan_grid import GridMotionCheck
from autonomy.scenario import Area, Building, GeoOrigin, SunSpec, SunState
from autonomy.world import World

# One 100 m building on (100..140, 100..140); z = 65 m; sun due south at 45 deg, so the shadow at
# z runs 35 m north of the footprint: (100..140, 100..175). East edge of the shadow: x = 140.
WORLD = World((Building("b", ((100, 100), (140, 100), (140, 140), (100, 140)), 100.0),), 65.0,
              Area(0, 300, 0, 300), SunSpec(fixed=SunState(math.pi, math.radians(45))),
              GeoOrigin(0, 0), safety_radius_m=5.0)


def north_leg(east_m: float, check) -> bool:
    """A leg north along x = east_m beside the shadow but past the building's safety zone."""
    a = np.array([[east_m, 150.0]])
    b = np.array([[east_m, 170.0]])
    return bool(check(a, b, np.array([0.0]))[0])


def test_shadow_is_where_the_test_expects():
    assert not WORLD.sunlit(np.array([[139.0, 160.0]]))[0]
    assert WORLD.sunlit(np.array([[141.0, 160.0]]))[0]


def test_margin_keeps_plans_off_the_shadow_edge():
    tight = GridMotionCheck(WORLD)
    wide = GridMotionCheck(WORLD, shadow_margin_m=3.0)
    assert north_leg(142.5, tight)            # 2.5 m from shadow: fine without a margin
    assert not north_leg(142.5, wide)         # ...but inside a 3 m margin
    assert north_leg(149.0, wide)             # 9 m away: clear of the margin too
    assert not north_leg(139.0, tight)        # in shadow: never


def test_margin_must_be_a_distance():
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            GridMotionCheck(WORLD, shadow_margin_m=bad)
