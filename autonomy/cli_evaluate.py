"""`sunpatrol evaluate SCENARIO... [--seeds N] [--policies ...] [--set planner.K=V]
[--vary planner.K=V1,V2] [--json]`."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from autonomy.errors import UserError

HELP = ("Run scenarios x seeds x policies in-process and print a table of max revisit and "
        "plan time.")

POLICIES = ("nn_lambda", "nn_distance", "max_gamma", "random", "rollout", "rollout_planned")


@dataclass(frozen=True)
class EvaluateConfig:
    scenario_paths: tuple[Path, ...]
    seeds: tuple[int, ...]
    policies: tuple[str, ...]
    workers: int = 2
    as_json: bool = False
    dt_s: float = 0.25
    overrides: tuple[str, ...] = ()     # "planner.KEY=VALUE", applied to every run
    vary: str | None = None             # "planner.KEY=V1,V2,...": one set of rows per value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario YAML files")
    parser.add_argument("--seeds", type=int, default=20, metavar="N",
                        help="number of seeds per scenario and policy (default 20)")
    parser.add_argument("--first-seed", type=int, default=0, metavar="S",
                        help="seeds are S, S+1, ..., S+N-1 (default 0)")
    parser.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES),
                        metavar="POLICY",
                        help=f"target-choice policies (default: all of {', '.join(POLICIES)})")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes (default: 2, or 1 on a 1-core machine; "
                             "never more than the machine's cores)")
    parser.add_argument("--dt", type=float, default=0.25, metavar="SECONDS",
                        help="simulation time step (default 0.25 s)")
    parser.add_argument("--set", action="append", default=[], metavar="planner.KEY=VALUE",
                        dest="overrides",
                        help="override a planner setting of every scenario for every run "
                             "(repeatable; validated as in a scenario file), e.g. "
                             "--set planner.energy_reserve_j=7200")
    parser.add_argument("--vary", default=None, metavar="planner.KEY=V1,V2,...",
                        help="run every scenario, policy and seed once per value of one "
                             "planner setting, one row per value (same seeds), e.g. "
                             "--vary planner.shadow_rule=no_margin,energy_margin")
    parser.add_argument("--json", action="store_true",
                        help="print the summary and every run as JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UserError(f"--seeds must be at least 1, got {args.seeds}")
    if args.workers < 1:
        raise UserError(f"--workers must be at least 1, got {args.workers}")
    if not (math.isfinite(args.dt) and 0.0 < args.dt <= 1.0):
        raise UserError(f"--dt must be in (0, 1] seconds, got {args.dt}")
    seeds = tuple(range(args.first_seed, args.first_seed + args.seeds))
    policies = tuple(dict.fromkeys(args.policies))
    # More processes than cores only adds contention (and inflates the plan times).
    workers = min(args.workers, os.cpu_count() or 1)
    return main(EvaluateConfig(tuple(Path(p) for p in args.scenarios), seeds, policies,
                               workers, args.json, args.dt, tuple(args.overrides), args.vary))


def _variants(vary: str | None) -> list[dict]:
    from autonomy.scenario_load import parse_override

    if vary is None:
        return [{}]
    key, sep, values = vary.partition("=")
    if not sep or not values.strip():
        raise UserError(f"--vary: expected planner.KEY=V1,V2,..., got {vary!r}")
    out = [dict([parse_override(f"{key}={v.strip()}")]) for v in values.split(",")]
    if len({repr(v) for v in out}) != len(out):
        raise UserError(f"--vary: a value is repeated in {vary!r}")
    return out


def main(config: EvaluateConfig) -> int:
    from autonomy.bound import scenario_bound
    from autonomy.evaluate import evaluate, format_table, jobs_for, summarise, summary_json
    from autonomy.mission import check_time_step
    from autonomy.progress import Progress
    from autonomy.scenario_load import (check_mission_size, load_scenario, parse_override,
                                        with_overrides)

    overrides = dict(parse_override(o) for o in config.overrides)
    variants = _variants(config.vary)
    bounds = {}
    for path in config.scenario_paths:
        # A bad file, time step or override fails here, with its own message, before any run.
        scenario = load_scenario(path)
        for v in variants:
            with_overrides(scenario, overrides | v)
        try:
            check_time_step(scenario.duration_s, config.dt_s)
        except ValueError as exc:
            raise UserError(f"{path}: --dt: {exc}") from exc
        check_mission_size(scenario, config.dt_s, file=str(path), option="--dt")
        bounds[str(path)] = scenario_bound(scenario).bound_s
    jobs = jobs_for(config.scenario_paths, config.seeds, config.policies, config.dt_s,
                    overrides=overrides, variants=variants)
    progress = Progress("evaluate")
    try:
        runs = evaluate(jobs, workers=config.workers,
                        on_done=lambda n, total: progress(n / total, f"{n}/{total} runs"))
    finally:
        progress.close()
    summary = summarise(runs, bounds)
    if config.as_json:
        json.dump(summary_json(summary, runs), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_table(summary))
        print(f"\n{len(config.seeds)} seeds ({config.seeds[0]}..{config.seeds[-1]}) per "
              f"scenario and policy; max rev = the mission's max over targets of eq. 12; "
              f"plan times are the planning thread's CPU time ({config.workers} worker(s)); gap = max "
              f"revisit counting the start and end (max_gap_with_ends_s), bound = a lower "
              f"bound on it (autonomy.bound), ratio = gap mean / bound; shadow s = mean over "
              f"runs of the most any UAV spent in shadow; final min Wh = lowest battery at T.")
    return 0
