"""Alg. 2/3 choice rules: uncertainty shapes, lambda = gamma / L, policies, partition (eq. 17)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, strategies as st

from autonomy.choice import candidates, choose, partition, score, uncertainty
from autonomy.rrt import InterceptPlan, PathPoint, PlanStatus
from autonomy.scenario import PlannerSettings


def plan(target_id: int, length_m: float, found: bool = True) -> InterceptPlan:
    status = PlanStatus.FOUND if found else PlanStatus.NODE_BUDGET
    path = (PathPoint(0.0, 0.0, 0.0, 0.0, 10.0, 0.0),) if found else ()
    return InterceptPlan(status, target_id, path, length_m if found else 0.0,
                         length_m / 10.0 if found else None, 10, 0.001, "test")


@pytest.mark.parametrize("shape", ["linear", "quadratic", "step"])
@given(sigma=st.floats(0, 50), last=st.one_of(st.none(), st.floats(0, 400)),
       t1=st.floats(0, 500), dt=st.floats(0, 100))
def test_uncertainty_is_zero_for_sigma_then_non_decreasing(shape, sigma, last, t1, dt):
    s = PlannerSettings(uncertainty=shape, sigma_s=sigma)
    base = 0.0 if last is None else last
    if base <= t1 <= base + sigma:
        assert uncertainty(t1, last, s) == 0.0
    assert uncertainty(t1 + dt, last, s) >= uncertainty(t1, last, s)


def test_uncertainty_shapes_and_never_visited_counts_from_zero():
    lin = PlannerSettings(uncertainty="linear", sigma_s=10.0)
    assert uncertainty(50.0, 20.0, lin) == pytest.approx(20.0)
    assert uncertainty(50.0, None, lin) == pytest.approx(40.0)
    quad = PlannerSettings(uncertainty="quadratic")
    assert uncertainty(30.0, 20.0, quad) == pytest.approx(100.0)
    step = PlannerSettings(uncertainty="step", sigma_s=5.0)
    assert uncertainty(24.0, 20.0, step) == 0.0 and uncertainty(26.0, 20.0, step) == 1.0
    with pytest.raises(ValueError):
        uncertainty(1.0, None, PlannerSettings(uncertainty="cubic"))


def test_nn_lambda_trades_uncertainty_against_path_length():
    plans = [plan(0, 100.0), plan(1, 400.0)]
    rng = np.random.default_rng(0)
    # gamma/L: 30/100 = 0.3 vs 200/400 = 0.5: the farther but staler target wins.
    assert choose(plans, {0: 30.0, 1: 200.0}, "nn_lambda", rng).target_id == 1
    assert choose(plans, {0: 50.0, 1: 100.0}, "nn_lambda", rng).target_id == 0
    # distance-only NN ignores gamma; max gamma ignores distance.
    assert choose(plans, {0: 30.0, 1: 200.0}, "nn_distance", rng).target_id == 0
    assert choose(plans, {0: 300.0, 1: 200.0}, "max_gamma", rng).target_id == 0


def test_ties_go_to_the_shorter_path_then_the_smaller_id():
    rng = np.random.default_rng(0)
    assert choose([plan(3, 500.0), plan(2, 200.0)], {3: 0.0, 2: 0.0}, "nn_lambda",
                  rng).target_id == 2
    assert choose([plan(3, 200.0), plan(2, 200.0)], {3: 0.0, 2: 0.0}, "nn_lambda",
                  rng).target_id == 2


def test_a_target_without_a_plan_is_never_chosen():
    rng = np.random.default_rng(0)
    plans = [plan(0, 100.0, found=False), plan(1, 900.0)]
    for policy in ("nn_lambda", "nn_distance", "max_gamma", "random"):
        assert choose(plans, {0: 1e6, 1: 1.0}, policy, rng).target_id == 1
    assert choose([plan(0, 1.0, found=False)], {0: 1.0}, "nn_lambda", rng) is None
    assert choose([], {}, "nn_lambda", rng) is None


def test_random_policy_follows_the_generator():
    plans = [plan(i, 100.0 + i) for i in range(5)]
    gam = {i: 1.0 for i in range(5)}
    a = [choose(plans, gam, "random", np.random.default_rng(9)).target_id for _ in range(3)]
    b = [choose(plans, gam, "random", np.random.default_rng(9)).target_id for _ in range(3)]
    assert a == b
    picks = {choose(plans, gam, "random", np.random.default_rng(s)).target_id
             for s in range(40)}
    assert len(picks) >= 4


def test_zero_length_plan_does_not_divide_by_zero():
    assert np.isfinite(score(plan(0, 0.0), 5.0, "nn_lambda"))
    with pytest.raises(ValueError):
        score(plan(0, 1.0), 1.0, "greedy")


def test_partition_nearest_uav_and_ties_to_smaller_id():
    uavs = {2: (100.0, 0.0), 1: (0.0, 0.0)}
    targets = {10: (10.0, 0.0), 11: (90.0, 0.0), 12: (50.0, 0.0), 13: (50.0, 30.0)}
    parts = partition(uavs, targets)
    assert parts == {1: (10, 12, 13), 2: (11,)}


@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=1,
                max_size=4),
       st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), max_size=8))
def test_partition_assigns_each_target_exactly_once_to_a_nearest_uav(uav_pts, tgt_pts):
    uavs = {i: p for i, p in enumerate(uav_pts)}
    targets = {100 + j: p for j, p in enumerate(tgt_pts)}
    parts = partition(uavs, targets)
    assert set(parts) == set(uavs)
    owned = [t for ts in parts.values() for t in ts]
    assert sorted(owned) == sorted(targets)
    for u, ts in parts.items():
        for t in ts:
            d = {h: np.hypot(*(np.subtract(uavs[h], targets[t]))) for h in uavs}
            assert d[u] <= min(d.values())


def test_candidates_exclude_others_claims_and_empty_partition_falls_back():
    parts = {0: (1, 2), 1: (3,)}
    assert candidates(0, parts, {1: 2}, [1, 2, 3]) == (1,)
    # Own claim does not exclude; the fallback takes every target not claimed by others.
    assert candidates(1, {0: (1, 2, 3), 1: ()}, {0: 2}, [1, 2, 3]) == (1, 3)
    assert candidates(1, {0: (1,), 1: ()}, {0: 1}, [1]) == ()
