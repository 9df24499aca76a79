"""`sunpatrol simulate SCENARIO --out DIR`: one mission in-process, written as a run directory."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from autonomy.errors import UserError

HELP = ("Run a mission in-process (no sockets, as fast as the CPU allows) and write a run "
        "directory with report and plots.")

POLICIES = ("nn_lambda", "nn_distance", "max_gamma", "random", "rollout", "rollout_planned")


@dataclass(frozen=True)
class SimulateConfig:
    scenario_path: Path
    out_dir: Path
    seed: int | None = None          # None: the scenario's own seed
    policy: str | None = None        # None: the scenario's planner.policy
    plots: bool = True
    dt_s: float = 0.25


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="run directory to write (created; an earlier run directory is "
                             "overwritten)")
    parser.add_argument("--seed", type=int, default=None,
                        help="random seed (default: the scenario's seed)")
    parser.add_argument("--policy", choices=POLICIES, default=None,
                        help="target-choice policy (default: the scenario's planner.policy)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--dt", type=float, default=0.25, metavar="SECONDS",
                        help="simulation time step (default 0.25 s; tracks are written at "
                             "every step)")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.dt) and 0.0 < args.dt <= 1.0):
        raise UserError(f"--dt must be in (0, 1] seconds, got {args.dt}")
    return main(SimulateConfig(Path(args.scenario), Path(args.out), args.seed, args.policy,
                               not args.no_plots, args.dt))


def main(config: SimulateConfig) -> int:
    from autonomy.bound import scenario_bound
    from autonomy.mission import NavigatorPilots, check_time_step, report_dict, simulate
    from autonomy.progress import Progress
    from autonomy.rundir import RunWriter
    from autonomy.scenario_load import check_mission_size, load_scenario, scenario_to_dict
    from autonomy.world import World

    scenario = load_scenario(config.scenario_path)
    try:
        check_time_step(scenario.duration_s, config.dt_s)
    except ValueError as exc:
        raise UserError(f"--dt: {exc}") from exc
    # The loader checked the mission's arrays at the default tick; a finer --dt makes more.
    check_mission_size(scenario, config.dt_s, file=str(config.scenario_path), option="--dt")
    seed = scenario.seed if config.seed is None else config.seed
    planner = scenario.planner
    if config.policy is not None:
        planner = dataclasses.replace(planner, policy=config.policy)
    # The scenario as run (seed and policy included) is what scenario.json records.
    scenario = dataclasses.replace(scenario, seed=seed, planner=planner)
    world = World.from_scenario(scenario)
    progress = Progress(f"simulate {scenario.name}")
    began = time.perf_counter()
    with RunWriter(config.out_dir, scenario_to_dict(scenario), [u.id for u in scenario.uavs],
                   [t.id for t in scenario.targets]) as writer:
        try:
            result = simulate(scenario, NavigatorPilots(), seed=seed, dt_s=config.dt_s,
                              world=world, recorder=writer,
                              progress=lambda f: progress(f, f"t={f * scenario.duration_s:.0f} s"))
        finally:
            progress.close()
        sim_wall_s = time.perf_counter() - began
        bound = scenario_bound(scenario)
        report = report_dict(result, scenario_file=str(config.scenario_path),
                             revisit_bound=bound)
        report["wall_time_s"] = sim_wall_s
        writer.close()
        plots = []
        if config.plots:
            from autonomy.plots import plot_run
            plots = plot_run(config.out_dir, scenario, world, report)
        report["plots"] = [str(p.relative_to(config.out_dir)) for p in plots]
        writer.finish(report)
    print(f"{scenario.name}: seed {seed}, policy {planner.policy}: max revisit "
          f"{result.max_revisit_s:.1f} s, mean {result.mean_revisit_s:.1f} s, with ends "
          f"{result.max_gap_with_ends_s:.1f} s (lower bound {bound.bound_s:.1f} s), collisions "
          f"{result.collisions}, min battery "
          f"{min(u.min_energy_j for u in result.uavs) / 3600.0:.1f} Wh, "
          f"simulated in {sim_wall_s:.2f} s")
    print(f"run directory: {config.out_dir}")
    sys.stdout.flush()
    return 0
