import numpy as np
import pytest

from autonomy.scenario import TargetSpec, Waypoint
from autonomy.trajectory import Trajectory


def traj():
    return Trajectory.from_spec(TargetSpec(3, (Waypoint(10, 0, 0), Waypoint(20, 100, 0),
                                               Waypoint(40, 100, 50))))


def test_piecewise_linear_and_held_at_ends():
    tr = traj()
    assert tr.position(0) == (0, 0)
    assert tr.position(15) == pytest.approx((50, 0))
    assert tr.position(30) == pytest.approx((100, 25))
    assert tr.position(99) == (100, 50)
    np.testing.assert_allclose(tr.positions(np.array([15.0, 30.0])), [[50, 0], [100, 25]])


def test_velocity_per_segment():
    tr = traj()
    assert tr.velocity(12) == pytest.approx((10, 0))
    assert tr.velocity(25) == pytest.approx((0, 2.5))
    assert tr.velocity(5) == (0, 0) and tr.velocity(40) == (0, 0)
