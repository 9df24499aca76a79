"""Plan-ahead (autonomy.ahead): the decision after a visit is prepared from the plan's end while
the UAV flies, taken over at the survey with the candidates and gammas of then, and flown as one
continuous path; the paper's timing stays available as planner.plan_ahead: false."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from autonomy import ahead
from autonomy.mission import NavigatorPilots, simulate
from autonomy.navigator import EventKind, FleetView, Mode, Navigator, uav_rng
from autonomy.scenario import PlannerSettings
from autonomy.scenario_load import load_scenario
from autonomy.vehicle import step
from tests.test_navigator import MODEL, R, open_world_with_targets, state, views

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


def chosen(nav, t_s=0.0, s=None):
    world, trajs, sc = open_world_with_targets()
    s = s or state(300.0, 300.0)
    out = nav.update(t_s, s, FleetView(), views(trajs, t_s))
    assert out.mode is Mode.PURSUE
    return world, trajs, s, out


def navigator(plan_ahead=True):
    world, trajs, sc = open_world_with_targets()
    settings = replace(sc.planner, plan_ahead=plan_ahead)
    return Navigator(0, world, MODEL, R, settings, np.random.default_rng(0))


def test_a_decision_is_prepared_from_the_end_of_the_plan_being_flown():
    nav = navigator()
    world, trajs, s, out = chosen(nav)
    assert nav.needs_preparation()
    plan = nav.state.plan
    before = nav.stats.plans
    prepared = nav.prepare(s, FleetView(), views(trajs, 0.0))
    assert prepared is not None and prepared.after is plan
    # From the intercept vertex: its time, place and heading.
    assert prepared.from_s == plan.intercept_t_s
    end = plan.path[-1]
    assert (prepared.start.east_m, prepared.start.north_m) == (end.east_m, end.north_m)
    assert prepared.start.heading_rad == end.heading_rad
    # One plan per other target, each starting where and when the current one ends; the NN
    # itself (taken as visited then) is no candidate.
    planned = {p.target_id for p in prepared.plans}
    assert planned == {t.target_id for t in trajs} - {out.nn}
    for p in prepared.plans:
        assert p.path[0].t_s == plan.intercept_t_s
        assert math.hypot(p.path[0].east_m - end.east_m, p.path[0].north_m - end.north_m) < 1e-9
    nav.offer(prepared, plan)
    assert not nav.needs_preparation()
    assert nav.stats.prepared == 1 and nav.stats.plans == before + len(prepared.plans)


def test_the_paper_timing_prepares_nothing():
    nav = navigator(plan_ahead=False)
    chosen(nav)
    assert not nav.needs_preparation()


def fly_to_survey(nav, trajs, world, s, dt_s=0.5, limit_s=200.0, last=None):
    """Fly the plan until its NN is surveyed (the shared last visit set when within R)."""
    last = dict(last or {})
    t = s.t_s
    nn = nav.state.nn
    while t < limit_s:
        q = trajs[nn].position(t)
        if math.hypot(s.east_m - q[0], s.north_m - q[1]) <= R:
            last[nn] = t
            return s, t, last
        out = nav.update(t, s, FleetView(last_visit_s=dict(last)), views(trajs, t))
        assert out.nn == nn
        s = step(s, out.command, dt_s, MODEL, world)
        t = s.t_s
    raise AssertionError("never surveyed")


def test_the_prepared_decision_is_taken_over_at_the_survey_as_one_continuous_path():
    nav = navigator()
    world, trajs, s, out = chosen(nav)
    old = nav.state.plan
    nav.offer(nav.prepare(s, FleetView(), views(trajs, 0.0)), old)
    prepared = nav.state.ahead
    s, t, last = fly_to_survey(nav, trajs, world, s)
    assert t <= prepared.from_s + ahead.LATE_SURVEY_S
    out = nav.update(t, s, FleetView(last_visit_s=last), views(trajs, t))
    chose = [e for e in out.events if e.kind is EventKind.CHOSE]
    assert len(chose) == 1 and chose[0].detail.endswith("(planned ahead)")
    assert nav.stats.adopted == 1 and nav.state.mode is Mode.PURSUE
    plan = nav.state.plan
    new = next(p for p in prepared.plans if p.target_id == out.nn)
    # The rest of the old path, then the new one, on one step grid: the tracker reads it
    # across the switch; the vehicle keeps flying the old path until the old intercept.
    times = [p.t_s for p in plan.path]
    assert np.allclose(np.diff(times), plan.step_s)
    assert [(p.east_m, p.north_m) for p in plan.path[-len(new.path):]] == \
        [(p.east_m, p.north_m) for p in new.path]
    if t <= old.intercept_t_s:
        assert plan.point_at(t) == (old.point_at(t) if t < old.intercept_t_s else new.path[0])
        assert plan.point_at(new.path[0].t_s) == new.path[0]
        assert [p for p in plan.path if p.t_s < new.path[0].t_s] == \
            [p for p in old.path[:-1] if p.t_s + old.step_s > t]
    else:
        # Surveyed after the vertex: the new path starts now, not in the past.
        assert plan.path[0].t_s == t
    assert plan.intercept_t_s >= new.intercept_t_s and plan.target_id == out.nn


def test_a_late_survey_starts_the_prepared_path_then():
    nav = navigator()
    world, trajs, s, out = chosen(nav)
    old = nav.state.plan
    prepared = nav.prepare(s, FleetView(), views(trajs, 0.0))
    new = prepared.plans[0]
    late = ahead.bridge(old, new, new.start_t_s + 1.5)
    assert late.path[0].t_s == new.start_t_s + 1.5
    assert late.intercept_t_s == new.intercept_t_s + 1.5
    assert [(p.east_m, p.north_m, p.speed_m_s) for p in late.path] == \
        [(p.east_m, p.north_m, p.speed_m_s) for p in new.path]


def test_the_choice_at_the_survey_uses_the_visits_of_then():
    """A target visited by someone else since the preparation has a gamma near zero: the
    choice among the prepared plans, made again at the survey, does not pick it."""
    nav = navigator()
    world, trajs, s, out = chosen(nav)
    old = nav.state.plan
    prepared = nav.prepare(s, FleetView(last_visit_s={}), views(trajs, 0.0))
    nav.offer(prepared, old)
    first = prepared.nn
    assert first is not None
    s, t, last = fly_to_survey(nav, trajs, world, s)
    last[first] = t - 0.5          # a peer saw the prepared choice just now
    out = nav.update(t, s, FleetView(last_visit_s=last), views(trajs, t))
    assert nav.stats.adopted == 1
    assert out.nn not in (first, None)


def test_a_late_survey_drops_the_preparation_and_decides_then():
    nav = navigator()
    world, trajs, s, out = chosen(nav)
    old = nav.state.plan
    prepared = nav.prepare(s, FleetView(), views(trajs, 0.0))
    assert ahead.holds(prepared, old, prepared.from_s)
    assert not ahead.holds(prepared, old, prepared.from_s + ahead.LATE_SURVEY_S + 0.1)
    replanned = replace(old)
    assert not ahead.holds(prepared, replanned, prepared.from_s)   # made for another plan
    nav.offer(prepared, replanned)     # the plan flown changed meanwhile: not kept
    assert nav.state.ahead is None and nav.stats.prepared == 1


def test_in_process_runs_take_prepared_decisions_and_repeat_exactly():
    sc = load_scenario(REPO / "config" / "scenarios" / "reference-2uav.yaml")
    # A deadline the node budget always beats: then nothing but the seed decides (with the
    # default CPU-time deadline, the 1-2 % of plans that reach it may stop a node apart).
    sc = replace(sc, duration_s=150.0,
                 planner=replace(sc.planner, deadline_s=600.0, plan_ahead=True))
    a = simulate(sc, NavigatorPilots(), seed=3)
    b = simulate(sc, NavigatorPilots(), seed=3)
    assert a.planner.prepared > 0 and 0 < a.planner.adopted <= a.planner.prepared
    assert a.max_revisit_s == b.max_revisit_s
    assert np.array_equal(a.coverage, b.coverage)
    paper = replace(sc, planner=replace(sc.planner, plan_ahead=False))
    c = simulate(paper, NavigatorPilots(), seed=3)
    assert c.planner.prepared == 0 and c.planner.adopted == 0


def test_both_harnesses_draw_from_the_same_stream_per_uav():
    a, b = uav_rng(7, 1), np.random.default_rng([7, 1])
    assert a.integers(0, 2**32, 5).tolist() == b.integers(0, 2**32, 5).tolist()
    assert uav_rng(7, 0).integers(0, 2**32) != uav_rng(7, 1).integers(0, 2**32)


def test_the_paper_timing_is_the_default():
    assert PlannerSettings().plan_ahead is False
