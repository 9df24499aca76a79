"""Revisit metric (eq. 12) with the paper's end rules, and the visit merge."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from autonomy.coverage import (Visit, covered, max_gap_with_ends_s, merge_visits, revisit_time,
                               visits_from_samples)

T = 500.0


def test_no_visit_is_T():
    assert revisit_time([], T) == T


def test_one_visit_is_T_minus_last_seen():
    assert revisit_time([Visit(100.0, 120.0)], T) == pytest.approx(380.0)


def test_gap_between_consecutive_visits():
    visits = [Visit(10, 20), Visit(100, 110), Visit(300, 305)]
    assert revisit_time(visits, T) == pytest.approx(190.0)
    assert max_gap_with_ends_s(visits, T) == pytest.approx(195.0)


def test_overlapping_reports_from_two_uavs_are_one_visit():
    visits = [Visit(10, 30), Visit(25, 40), Visit(200, 210)]
    assert merge_visits(visits) == [Visit(10, 40), Visit(200, 210)]
    assert revisit_time(visits, T) == pytest.approx(160.0)


def test_samples_to_stretches():
    t = np.arange(0, 10, 1.0)
    flags = np.array([0, 1, 1, 0, 0, 1, 0, 0, 1, 1], dtype=bool)
    assert visits_from_samples(t, flags) == [Visit(1, 2), Visit(5, 5), Visit(8, 9)]


def test_sampling_gap_does_not_split_a_stretch():
    assert merge_visits([Visit(0, 1), Visit(1.5, 3)], merge_gap_s=0.5) == [Visit(0, 3)]
    assert len(merge_visits([Visit(0, 1), Visit(1.6, 3)], merge_gap_s=0.5)) == 2


def test_covered_needs_distance_and_los():
    uav = np.array([[0.0, 0.0], [500.0, 0.0]])
    tgt = np.array([[30.0, 40.0], [60.0, 0.0], [500.0, 10.0]])
    los = np.ones((2, 3), dtype=bool)
    los[1, 2] = False
    out = covered(uav, tgt, 50.0, los)
    assert out.tolist() == [[True, False, False], [False, False, False]]


intervals = st.lists(st.tuples(st.floats(0, T), st.floats(0, 50)).map(
    lambda p: Visit(p[0], min(T, p[0] + p[1]))), max_size=12)


@given(intervals, st.randoms())
def test_merge_is_order_independent_and_idempotent(visits, rnd):
    shuffled = list(visits) + list(visits)
    rnd.shuffle(shuffled)
    assert merge_visits(shuffled) == merge_visits(visits)
    assert merge_visits(merge_visits(visits)) == merge_visits(visits)
    assert revisit_time(shuffled, T) == revisit_time(visits, T)
