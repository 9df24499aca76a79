"""Alg. 1 (RRT intercept): re-simulated plans stay legal and reach coverage, across random
cities and seeds; statuses; determinism; the grid check is conservative."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from autonomy.bench.city import street_city
from autonomy.plan_grid import GridMotionCheck
from autonomy.rrt import (InterceptPlan, PlanStatus, WorldMotionCheck, is_valid,
                          motion_triangles, move_many, plan_intercept, plan_intercepts)
from autonomy.scenario import (Area, Building, GeoOrigin, PlannerSettings, Scenario, SunSpec,
                               SunState, TargetSpec, Waypoint)
from autonomy.trajectory import Trajectory
from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState, move, step
from autonomy.world import World

Z = 65.0
R = 50.0
FINE = 10          # re-simulation sub-steps per planner step


def box(bid, x0, y0, x1, y1, h, holes=()):
    return Building(bid, ((x0, y0), (x1, y0), (x1, y1), (x0, y1)), h, holes)


def scatter_scenario(rng: np.random.Generator, size_m: float = 600.0) -> Scenario:
    """Random axis-aligned boxes anywhere (overlaps allowed), about half taller than z, a random
    sun, and one target on a random polyline."""
    buildings = []
    for i in range(int(rng.integers(10, 25))):
        w, d = rng.uniform(15, 70, 2)
        x, y = rng.uniform(0, size_m - w), rng.uniform(0, size_m - d)
        buildings.append(box(f"s{i}", x, y, x + w, y + d, float(rng.uniform(30, 120))))
    sun = SunState(float(rng.uniform(0, 2 * math.pi)), math.radians(rng.uniform(35, 75)))
    t, wps = 0.0, []
    for _ in range(8):
        wps.append(Waypoint(t, *(float(v) for v in rng.uniform(0, size_m, 2))))
        t += float(rng.uniform(40, 120))
    return Scenario("scatter", GeoOrigin(0.0, 0.0), Area(0.0, size_m, 0.0, size_m), Z, 500.0, 0,
                    SunSpec(fixed=sun), tuple(buildings), (), (TargetSpec(0, tuple(wps)),))


def valid_start(world: World, rng: np.random.Generator, t_s: float = 0.0,
                check=None) -> VehicleState:
    check = check or WorldMotionCheck(world)
    a = world.area
    for _ in range(1000):
        x, y = rng.uniform(a.east_min_m + 10, a.east_max_m - 10), \
            rng.uniform(a.north_min_m + 10, a.north_max_m - 10)
        p = np.array([[x, y]])
        if check(p, p + 1e-3, np.array([t_s]))[0]:
            return VehicleState(t_s, x, y, Z, float(rng.uniform(-math.pi, math.pi)))
    raise AssertionError("no valid start found")


def resimulate(plan: InterceptPlan, world: World, model: VehicleModel, start: VehicleState,
               target: Trajectory):
    """Replay the plan's controls with the physics step; assert every sub-step is legal and
    the path points are reproduced; return the final state."""
    s = replace(start, energy_j=1e9)
    dt = plan.step_s / FINE
    for a, b in zip(plan.path[:-1], plan.path[1:]):
        assert a.t_s == pytest.approx(s.t_s, abs=1e-9)
        assert (s.east_m, s.north_m) == pytest.approx((a.east_m, a.north_m), abs=1e-6)
        assert abs(a.speed_m_s) <= model.max_speed_m_s + 1e-12
        assert abs(a.yaw_rate_rad_s) <= model.max_yaw_rate_rad_s + 1e-12
        for _ in range(FINE):
            s = step(s, UnicycleCommand(a.speed_m_s, a.yaw_rate_rad_s), dt, model, world)
            xy = np.array([[s.east_m, s.north_m]])
            assert world.in_area(xy)[0], "left the area D"
            assert world.sunlit(xy, s.t_s)[0], f"in shadow at t={s.t_s:.2f}"
            assert s.sunlit, "physics step says shadow"
            # Inside a prism (eq. 7) at altitude z means inside a building taller than z.
            assert not world.inside_building(np.array([[s.east_m, s.north_m, Z]]))[0], \
                f"inside a building at t={s.t_s:.2f}"
        assert (s.east_m, s.north_m) == pytest.approx((b.east_m, b.north_m), abs=1e-6)
    return s


def assert_reaches(plan: InterceptPlan, final: VehicleState, world: World, target: Trajectory):
    assert plan.intercept_t_s == pytest.approx(final.t_s)
    q = np.array([target.position(plan.intercept_t_s)])
    assert math.hypot(final.east_m - q[0, 0], final.north_m - q[0, 1]) <= R + 1e-6
    assert world.camera_los(np.array([[final.east_m, final.north_m]]), q)[0]


def model_for(v_max=10.0):
    return VehicleModel(max_speed_m_s=v_max, max_yaw_rate_rad_s=0.5)


SETTINGS = PlannerSettings(deadline_s=5.0, max_nodes=3000)


@pytest.mark.parametrize("city_seed", range(20))
def test_resimulated_plans_are_legal_and_reach_coverage(city_seed):
    rng = np.random.default_rng(city_seed)
    if city_seed % 2:
        sc = street_city(rng, size_m=600.0, blocks=5, n_targets=2)
    else:
        sc = scatter_scenario(rng)
    world = World.from_scenario(sc)
    grid = GridMotionCheck(world)
    model = model_for(15.0 if city_seed % 3 == 0 else 10.0)
    found = 0
    for j, spec in enumerate(sc.targets):
        target = Trajectory.from_spec(spec)
        for check in (None, grid):
            start = valid_start(world, rng, float(rng.uniform(0, 100)), check)
            plan = plan_intercept(start, target, world, model, R, SETTINGS,
                                  np.random.default_rng(1000 * city_seed + j), is_valid=check)
            if not plan.found:
                assert plan.status in (PlanStatus.NODE_BUDGET, PlanStatus.NO_TARGET_IN_HORIZON)
                continue
            found += 1
            assert plan.path[0].t_s == start.t_s
            assert plan.length_m == pytest.approx(
                sum(abs(p.speed_m_s) for p in plan.path) * plan.step_s)
            final = resimulate(plan, world, model, start, target)
            assert_reaches(plan, final, world, target)
    assert found >= 1


def test_found_rate_over_many_cases():
    cases, found = 0, 0
    for seed in range(24):
        rng = np.random.default_rng(500 + seed)
        sc = street_city(rng, size_m=600.0, blocks=5, n_targets=1)
        world = World.from_scenario(sc)
        grid = GridMotionCheck(world)
        start = valid_start(world, rng, check=grid)
        plan = plan_intercept(start, Trajectory.from_spec(sc.targets[0]), world, model_for(), R,
                              SETTINGS, np.random.default_rng(seed), is_valid=grid)
        cases += 1
        found += plan.found
    assert found / cases >= 0.85, f"found {found}/{cases}"


def open_scenario(buildings=(), sun=SunState(0.0, math.radians(60))) -> Scenario:
    wps = (Waypoint(0.0, 300.0, 300.0), Waypoint(100.0, 400.0, 300.0))
    return Scenario("open", GeoOrigin(0.0, 0.0), Area(0.0, 600.0, 0.0, 600.0), Z, 500.0, 0,
                    SunSpec(fixed=sun), tuple(buildings), (), (TargetSpec(0, wps),))


def test_same_rng_state_gives_the_same_plan_and_another_seed_may_differ():
    rng = np.random.default_rng(3)
    sc = street_city(rng, size_m=600.0, blocks=5, n_targets=1)
    world = World.from_scenario(sc)
    start = valid_start(world, rng)
    target = Trajectory.from_spec(sc.targets[0])
    a = plan_intercept(start, target, world, model_for(), R, SETTINGS, np.random.default_rng(7))
    b = plan_intercept(start, target, world, model_for(), R, SETTINGS, np.random.default_rng(7))
    assert a.status == b.status and a.path == b.path and a.nodes == b.nodes


def test_backs_up_when_the_target_is_behind():
    world = World.from_scenario(open_scenario())
    start = VehicleState(0.0, 420.0, 300.0, Z, 0.0)      # facing east, target west of it
    target = Trajectory(0, np.array([0.0, 500.0]), np.array([250.0, 250.0]),
                        np.array([300.0, 300.0]))
    plan = plan_intercept(start, target, world, model_for(), R, SETTINGS,
                          np.random.default_rng(0))
    assert plan.found
    assert plan.path[0].speed_m_s < 0, "a negative speed is the quick way back (paper, eq. 2)"


def test_target_enclosed_by_a_tall_ring_is_not_found_within_budget():
    ring = box("ring", 200.0, 200.0, 400.0, 400.0, 150.0,
               holes=(((290.0, 290.0), (310.0, 290.0), (310.0, 310.0), (290.0, 310.0)),))
    sc = replace(open_scenario([ring]), sun=SunSpec(fixed=SunState(0.0, math.radians(89.0))))
    world = World.from_scenario(sc)
    target = Trajectory(0, np.array([0.0]), np.array([300.0]), np.array([300.0]))
    start = VehicleState(0.0, 50.0, 50.0, Z, 0.0)
    plan = plan_intercept(start, target, world, model_for(), R,
                          replace(SETTINGS, max_nodes=400), np.random.default_rng(0))
    assert plan.status is PlanStatus.NODE_BUDGET
    assert not plan.found and plan.path == () and plan.intercept_t_s is None
    assert plan.nodes == 400 and "400" in plan.reason


def test_deadline_uses_the_injected_clock():
    ring = box("ring", 200.0, 200.0, 400.0, 400.0, 150.0,
               holes=(((290.0, 290.0), (310.0, 290.0), (310.0, 310.0), (290.0, 310.0)),))
    world = World.from_scenario(open_scenario([ring]))
    ticks = iter(range(10_000))
    fake = lambda: 0.01 * next(ticks)      # 10 ms per read
    plan = plan_intercept(VehicleState(0.0, 50.0, 50.0, Z, 0.0),
                          Trajectory(0, np.array([0.0]), np.array([300.0]), np.array([300.0])),
                          world, model_for(), R, replace(SETTINGS, deadline_s=0.05),
                          np.random.default_rng(0), clock=fake)
    assert plan.status is PlanStatus.DEADLINE
    assert plan.plan_time_s >= 0.05


def test_start_inside_a_tall_building_or_in_shadow_is_invalid():
    tower = box("t", 100.0, 100.0, 150.0, 150.0, 120.0)
    world = World.from_scenario(open_scenario([tower], SunState(0.0, math.radians(45))))
    target = Trajectory.from_spec(open_scenario().targets[0])
    inside = VehicleState(0.0, 125.0, 125.0, Z, 0.0)
    plan = plan_intercept(inside, target, world, model_for(), R, SETTINGS,
                          np.random.default_rng(0))
    assert plan.status is PlanStatus.START_INVALID
    # Sun from the north: the tower's shadow at z lies south of it, (120-65)/tan 45 = 55 m.
    shaded = VehicleState(0.0, 125.0, 80.0, Z, 0.0)
    assert not world.sunlit(np.array([[125.0, 80.0]]))[0]
    plan = plan_intercept(shaded, target, world, model_for(), R, SETTINGS,
                          np.random.default_rng(0))
    assert plan.status is PlanStatus.START_INVALID


def test_target_out_of_reach_within_the_horizon():
    world = World.from_scenario(open_scenario())
    target = Trajectory(0, np.array([0.0]), np.array([590.0]), np.array([590.0]))
    plan = plan_intercept(VehicleState(0.0, 10.0, 10.0, Z, 0.0), target, world, model_for(), R,
                          replace(SETTINGS, horizon_s=20.0), np.random.default_rng(0))
    assert plan.status is PlanStatus.NO_TARGET_IN_HORIZON


def test_already_covering_is_found_with_a_zero_length_path():
    world = World.from_scenario(open_scenario())
    plan = plan_intercept(VehicleState(5.0, 310.0, 300.0, Z, 0.0),
                          Trajectory(0, np.array([0.0]), np.array([300.0]), np.array([300.0])),
                          world, model_for(), R, SETTINGS, np.random.default_rng(0))
    assert plan.found and plan.length_m == 0.0 and plan.intercept_t_s == 5.0


def test_injected_check_is_obeyed():
    world = World.from_scenario(open_scenario())
    calls = []

    def south_only(a, b, t):
        calls.append(len(a))
        return (a[:, 1] <= 320.0) & (b[:, 1] <= 320.0) & world.in_area(a) & world.in_area(b)

    target = Trajectory(0, np.array([0.0]), np.array([500.0]), np.array([360.0]))
    plan = plan_intercept(VehicleState(0.0, 100.0, 100.0, Z, 0.0), target, world, model_for(),
                          R, SETTINGS, np.random.default_rng(1), is_valid=south_only)
    assert calls and plan.found
    dense = [move(p.east_m, p.north_m, p.heading_rad, p.speed_m_s, p.yaw_rate_rad_s, f / 10)
             for p in plan.path[:-1] for f in range(11)]
    assert max(y for _, y, _ in dense) <= 320.0 + 1e-9


def test_arc_lies_in_its_triangles():
    rng = np.random.default_rng(0)
    m = 200
    x, y, th = rng.uniform(-50, 50, m), rng.uniform(-50, 50, m), rng.uniform(-4, 4, m)
    v, w = rng.choice([-10.0, 10.0], m), rng.uniform(-0.5, 0.5, m)
    starts, ends, corners = motion_triangles(x, y, th, v, w, 1.0, substeps=4)
    for frac in np.linspace(0.0, 1.0, 41):
        px, py, _ = move_many(x, y, th, v, w, frac)
        sub = min(3, int(frac * 4))
        # Triangle sub: corners P_sub, T_sub, P_sub+1 (layout of motion_triangles).
        a = corners[:, sub]
        t = corners[:, 5 + sub]
        b = corners[:, sub + 1]
        p = np.column_stack([px, py])

        def cross(o, u, q):
            return (u[:, 0] - o[:, 0]) * (q[:, 1] - o[:, 1]) - (u[:, 1] - o[:, 1]) * (q[:, 0] - o[:, 0])

        c1, c2, c3 = cross(a, t, p), cross(t, b, p), cross(b, a, p)
        tol = 1e-7
        inside = ((c1 >= -tol) & (c2 >= -tol) & (c3 >= -tol)) | \
                 ((c1 <= tol) & (c2 <= tol) & (c3 <= tol))
        assert inside.all()
    assert starts.shape == ends.shape == (m, 12, 2)


def test_grid_check_is_conservative():
    rng = np.random.default_rng(11)
    sc = street_city(rng, size_m=600.0, blocks=5, n_targets=1)
    world = World.from_scenario(sc)
    grid = GridMotionCheck(world)
    exact = WorldMotionCheck(world)
    m = 3000
    x, y = rng.uniform(0, 600, m), rng.uniform(0, 600, m)
    th = rng.uniform(-math.pi, math.pi, m)
    v, w = rng.choice([-10.0, 10.0], m), rng.choice([-0.5, -0.25, 0.0, 0.25, 0.5], m)
    g = is_valid(grid, x, y, th, v, w, np.zeros(m), 1.0)
    e = is_valid(exact, x, y, th, v, w, np.zeros(m), 1.0)
    assert not (g & ~e).any(), "grid said valid where the exact check did not"
    assert g.sum() >= 0.7 * e.sum(), "grid far too pessimistic"


def test_one_shared_tree_plans_every_target_legally():
    rng = np.random.default_rng(21)
    sc = street_city(rng, size_m=600.0, blocks=5, n_targets=4)
    world = World.from_scenario(sc)
    grid = GridMotionCheck(world)
    trajs = [Trajectory.from_spec(t) for t in sc.targets]
    start = valid_start(world, rng, 30.0, grid)
    plans = plan_intercepts(start, trajs, world, model_for(), R, SETTINGS,
                            np.random.default_rng(2), is_valid=grid)
    again = plan_intercepts(start, trajs, world, model_for(), R, SETTINGS,
                            np.random.default_rng(2), is_valid=grid)
    assert [p.path for p in plans] == [p.path for p in again]
    assert [p.target_id for p in plans] == [t.target_id for t in trajs]
    assert sum(p.found for p in plans) >= 3
    for plan, target in zip(plans, trajs):
        if plan.found:
            assert_reaches(plan, resimulate(plan, world, model_for(), start, target), world,
                           target)
    # The tree only grows: a plan settled later saw at least as many vertices.
    order = sorted((p for p in plans if p.found), key=lambda p: p.plan_time_s)
    assert [p.nodes for p in order] == sorted(p.nodes for p in order)
    shaded = plan_intercepts(VehicleState(0.0, -10.0, 0.0, Z, 0.0), trajs, world, model_for(),
                             R, SETTINGS, np.random.default_rng(2))
    assert all(p.status is PlanStatus.START_INVALID for p in shaded)


def test_scanline_raster_equals_point_in_polygon():
    import shapely
    from shapely.geometry import Polygon
    from autonomy.plan_grid import rasterize

    rng = np.random.default_rng(5)
    parts = []
    for _ in range(12):
        cx, cy = rng.uniform(20, 180, 2)
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(5, 30, n)
        parts.append(Polygon(np.column_stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)])))
    ring = Polygon([(60, 60), (140, 60), (140, 140), (60, 140)],
                   holes=[[(80, 80), (120, 80), (120, 120), (80, 120)]])
    geom = shapely.unary_union(parts + [ring]).buffer(0.7)
    for cell in (1.0, 0.7, 2.5):
        nx, ny = int(210 / cell), int(190 / cell)
        gx, gy = np.meshgrid(-5 + cell * (np.arange(nx) + 0.5), 3 + cell * (np.arange(ny) + 0.5),
                             indexing="ij")
        ref = shapely.intersects_xy(geom, gx, gy)
        got = rasterize(geom, -5.0, 3.0, cell, nx, ny)
        assert got.shape == ref.shape and (got == ref).all()


@pytest.mark.parametrize("use_grid", [False, True])
def test_moving_sun_plans_respect_the_shadow_of_each_moment(use_grid):
    # Low evening sun moving fast (30 s updates): long shadows that sweep across the streets.
    rng = np.random.default_rng(8)
    sc = street_city(rng, size_m=600.0, blocks=5, n_targets=3)
    sc = replace(sc, origin=GeoOrigin(40.74, -73.99),
                 sun=SunSpec(start_utc_iso="2026-06-21T22:30:00Z", varying=True,
                             update_period_s=30.0))
    world = World.from_scenario(sc)
    assert world.sun_state(0.0) != world.sun_state(150.0)
    check = GridMotionCheck(world) if use_grid else None
    found = 0
    for j, spec in enumerate(sc.targets):
        target = Trajectory.from_spec(spec)
        start = valid_start(world, rng, 10.0, check)
        plan = plan_intercept(start, target, world, model_for(), R, SETTINGS,
                              np.random.default_rng(j), is_valid=check)
        if plan.found:
            found += 1
            assert_reaches(plan, resimulate(plan, world, model_for(), start, target), world,
                           target)
    assert found >= 2
