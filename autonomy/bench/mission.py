"""Benchmark: wall time of whole in-process missions (goal: the 500 s, 2-UAV reference mission
in <= 2 s on the 2-core reference machine), with the share spent planning."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import autonomy
from autonomy.mission import DEFAULT_DT_S, NavigatorPilots, simulate
from autonomy.scenario_load import load_scenario
from autonomy.world import World

SCENARIOS = Path(autonomy.__file__).resolve().parent.parent / "config" / "scenarios"
GOAL_S = 2.0


def run(quick: bool) -> list[str]:
    lines = []
    cases = [("reference-2uav.yaml", (1, 2, 3) if not quick else (1,))]
    if not quick:
        cases.append(("reference.yaml", (1, 2, 3)))
    for name, seeds in cases:
        scenario = load_scenario(SCENARIOS / name)
        walls, cpus, planning = [], [], []
        for seed in seeds:
            began = time.perf_counter()
            cpu_began = time.process_time()
            world = World.from_scenario(scenario)
            result = simulate(scenario, NavigatorPilots(), seed=seed, dt_s=DEFAULT_DT_S,
                              world=world)
            walls.append(time.perf_counter() - began)
            # CPU time of this process: what the wall time would be on an idle machine (the
            # loop is single-threaded), so a busy machine does not hide a regression.
            cpus.append(time.process_time() - cpu_began)
            # One planner call grows one tree for all of a decision's targets: its wall time
            # is the decision time (per-plan times overlap).
            planning.append(sum(result.planner.decision_times_s))
        verdict = ""
        if len(scenario.uavs) == 2:
            verdict = f" (goal <= {GOAL_S:.0f} s: {'met' if max(walls) <= GOAL_S else 'MISSED'})"
        lines.append(
            f"mission {scenario.name}: {scenario.duration_s:.0f} s, {len(scenario.uavs)} UAV(s), "
            f"dt {DEFAULT_DT_S} s, {len(seeds)} seed(s): wall p50 {np.median(walls):.2f} s, "
            f"max {max(walls):.2f} s{verdict}, CPU p50 {np.median(cpus):.2f} s; of the wall "
            f"time planning p50 {np.median(planning):.2f} s, "
            f"the rest (physics, coverage, navigator bookkeeping) p50 "
            f"{np.median(np.subtract(walls, planning)):.2f} s; "
            f"{len(result.planner.decision_times_s)} planner calls in the last run")
    return lines
