"""Benchmark: time to draw a run directory's two PNGs (`autonomy.plots`) for a city of more
than 1,000 buildings (goal: both plots in <= 2 s on the 2-core reference machine).

City: `sunpatrol generate --seed 5 --size 2400,2400 --lots 3 --density 0.7` (1,240 rectangular
buildings of 30-120 m, z = 65 m, fixed sun, 5 targets, 1 UAV, 500 s: five 100 s panels). The
repository has no OpenStreetMap export that large (the Broadway one has 67 footprints), and what the plot costs grows with the number of polygons drawn, so a
generated city of about the size of the measured OSM one (1,238 buildings) stands in for it.

The mission is flown once, in-process, into a temporary run directory; only the plots are
timed: `plot_panels` (panels.png) and `plot_revisit` (revisit.png), wall and CPU time of this
process, p50 over the repeats. `quick` flies a 100 s mission (one panel) and draws once: a
smoke run, not a figure.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from autonomy.generate import CityParams, generate_city
from autonomy.mission import DEFAULT_DT_S, NavigatorPilots, report_dict, simulate
from autonomy.rundir import RunWriter
from autonomy.scenario_load import scenario_to_dict
from autonomy.world import World

GOAL_S = 2.0
SEED = 5
# The same city as `sunpatrol generate --seed 5 --size 2400,2400 --lots 3 --density 0.7`.
CITY = CityParams(name="plots-city", width_m=2400.0, height_m=2400.0, lots_per_block=3,
                  building_probability=0.7, seed=SEED)
REPEATS = 3


def city(quick: bool = False):
    params = dataclasses.replace(CITY, duration_s=100.0) if quick else CITY
    return generate_city(params, np.random.default_rng(SEED))


def fly(scenario, world: World, run_dir: Path) -> dict:
    """The mission into `run_dir` as `sunpatrol simulate --no-plots` writes it; the report."""
    with RunWriter(run_dir, scenario_to_dict(scenario), [u.id for u in scenario.uavs],
                   [t.id for t in scenario.targets]) as writer:
        result = simulate(scenario, NavigatorPilots(), seed=scenario.seed, dt_s=DEFAULT_DT_S,
                          world=world, recorder=writer)
        report = report_dict(result)
        writer.close()
        writer.finish(report)
    return report


def run(quick: bool) -> list[str]:
    # Imported here: the matplotlib import is not part of what a plot costs per run.
    from autonomy.plots import plot_panels, plot_revisit

    scenario = city(quick)
    world = World.from_scenario(scenario)
    panels_wall, panels_cpu, revisit_wall, revisit_cpu = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="sunpatrol-bench-plots-") as tmp:
        run_dir = Path(tmp) / "run"
        report = fly(scenario, world, run_dir)
        # The first call also computes the world's shadows (cached per sun state): as in
        # `sunpatrol simulate`, whose plots follow the mission with the same world, so it is
        # counted like the others.
        for _ in range(1 if quick else REPEATS):
            began, cpu_began = time.perf_counter(), time.process_time()
            plot_panels(run_dir, scenario, world)
            panels_wall.append(time.perf_counter() - began)
            panels_cpu.append(time.process_time() - cpu_began)
            began, cpu_began = time.perf_counter(), time.process_time()
            plot_revisit(run_dir, scenario, report)
            revisit_wall.append(time.perf_counter() - began)
            revisit_cpu.append(time.process_time() - cpu_began)
        sizes_kb = [(run_dir / "plots" / n).stat().st_size / 1024 for n in ("panels.png",
                                                                           "revisit.png")]
    total = np.add(panels_wall, revisit_wall)
    verdict = "" if quick else (f" (goal <= {GOAL_S:.0f} s: "
                                f"{'met' if np.median(total) <= GOAL_S else 'MISSED'})")
    n_panels = int(np.ceil(scenario.duration_s / 100.0 - 1e-9))
    return [
        f"plots {scenario.name}: {len(scenario.buildings)} buildings, {n_panels} panel(s), "
        f"{len(scenario.targets)} targets, {len(panels_wall)} repeat(s): "
        f"panels.png wall p50 {np.median(panels_wall):.2f} s (CPU {np.median(panels_cpu):.2f} s), "
        f"revisit.png wall p50 {np.median(revisit_wall):.2f} s "
        f"(CPU {np.median(revisit_cpu):.2f} s), both p50 {np.median(total):.2f} s{verdict}; "
        f"PNGs {sizes_kb[0]:.0f} kB + {sizes_kb[1]:.0f} kB"]
