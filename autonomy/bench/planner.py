"""Benchmark: Alg. 1 planning time on the reference scenario (goal on the 2-core reference
machine: all 5 intercept paths of one Alg. 2 step in p50 <= 50 ms, p95 <= 250 ms), the
found rate, and the one-off cost of the planner's occupancy grid.

Each decision instance is a random legal UAV pose (in sun, clear of buildings) at a random
time in [0, T - horizon]; the planner plans to every target, as Alg. 2 does, with the
scenario's planner settings and the navigator's default motion check (the grid).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

import autonomy
from autonomy.plan_grid import GridMotionCheck
from autonomy.rrt import PlanStatus, plan_intercept, plan_intercepts
from autonomy.trajectory import Trajectory
from autonomy.vehicle import VehicleModel, VehicleState
from autonomy.world import World

SCENARIOS = Path(autonomy.__file__).resolve().parent.parent / "config" / "scenarios"
GOAL_P50_S = 0.050
GOAL_P95_S = 0.250


def _scenarios():
    from autonomy.scenario_load import load_scenario
    names = ["reference.yaml", "reference-15ms.yaml"]
    out = []
    for name in names:
        path = SCENARIOS / name
        if path.exists():
            out.append(load_scenario(path))
    if not out:
        from autonomy.bench.city import street_city
        out.append(street_city(np.random.default_rng(1)))
    return out


def _poses(world: World, check: GridMotionCheck, rng: np.random.Generator, count: int,
           t_max_s: float, altitude_m: float) -> list[VehicleState]:
    a = world.area
    poses = []
    while len(poses) < count:
        x = rng.uniform(a.east_min_m, a.east_max_m)
        y = rng.uniform(a.north_min_m, a.north_max_m)
        t = float(rng.uniform(0.0, t_max_s))
        p = np.array([[x, y]])
        if check(p, p + 1e-6, np.array([t]))[0]:
            poses.append(VehicleState(round(t), x, y, altitude_m,
                                      float(rng.uniform(-math.pi, math.pi))))
    return poses


def run(quick: bool) -> list[str]:
    lines = []
    n_decisions = 10 if quick else 60
    for scenario in _scenarios():
        world = World.from_scenario(scenario)
        # The world's own geometry (grown obstacles, shadow union) is not the grid's cost.
        world.obstacles, world.shadows(0.0)
        began = time.perf_counter()
        check = GridMotionCheck(world)
        check.grid(0.0)
        grid_s = time.perf_counter() - began
        spec = scenario.uavs[0]
        model = VehicleModel(max_speed_m_s=spec.max_speed_m_s,
                             max_yaw_rate_rad_s=spec.max_yaw_rate_rad_s, power=spec.power)
        trajectories = [Trajectory.from_spec(t) for t in scenario.targets]
        settings = scenario.planner
        rng = np.random.default_rng(12345)
        poses = _poses(world, check, rng, n_decisions,
                       max(0.0, scenario.duration_s - settings.horizon_s), scenario.altitude_m)
        lines.append(f"planner {scenario.name}: {len(trajectories)} targets x {len(poses)} "
                     f"decisions, V {spec.max_speed_m_s:g} m/s, speed policy "
                     f"{settings.speed_policy}")
        for label, shared in (("one shared tree (what the navigator runs)", True),
                              ("one tree per target", False)):
            wall_s, cpu_s, nodes, statuses = [], [], [], []
            for pose in poses:
                w0, c0 = time.perf_counter(), time.process_time()
                if shared:
                    plans = plan_intercepts(pose, trajectories, world, model,
                                            spec.footprint_radius_m, settings, rng,
                                            is_valid=check)
                    nodes.append(max(p.nodes for p in plans))
                else:
                    plans = [plan_intercept(pose, tr, world, model, spec.footprint_radius_m,
                                            settings, rng, is_valid=check)
                             for tr in trajectories]
                    nodes.append(sum(p.nodes for p in plans))
                wall_s.append(time.perf_counter() - w0)
                cpu_s.append(time.process_time() - c0)
                statuses.extend(p.status for p in plans)
            p50, p95 = np.percentile(wall_s, [50, 95])
            c50, c95 = np.percentile(cpu_s, [50, 95])
            found = sum(s is PlanStatus.FOUND for s in statuses)
            counts = {s.value: statuses.count(s) for s in PlanStatus if statuses.count(s)}
            verdict = "met" if p50 <= GOAL_P50_S and p95 <= GOAL_P95_S else "MISSED"
            lines.append(
                f"  {label}: all {len(trajectories)} plans of a decision p50 {1e3 * p50:.1f} ms,"
                f" p95 {1e3 * p95:.1f} ms wall (CPU {1e3 * c50:.1f} / {1e3 * c95:.1f} ms; goal"
                f" p50 <= {1e3 * GOAL_P50_S:.0f}, p95 <= {1e3 * GOAL_P95_S:.0f} ms: {verdict});"
                f" nodes per decision p50 {np.percentile(nodes, 50):.0f}; found {found}/"
                f"{len(statuses)} ({100.0 * found / len(statuses):.1f} %) {counts}")
        lines.append(f"  occupancy grid ({check.cell_m:g} m cells, margin "
                     f"{check.margin_m:.2f} m): built once per sun state in {1e3 * grid_s:.0f} ms")
    return lines
