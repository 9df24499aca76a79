"""`sunpatrol bench`: print this machine's figures, suite by suite.

A suite is a module exposing `run(quick: bool) -> list[str]` (the lines to print); suites are
imported only when they run, so one suite's import cost or failure does not touch another.
"""

from __future__ import annotations

import argparse
import importlib
import time
from dataclasses import dataclass

from autonomy.errors import UserError

HELP = ("Print this machine's figures: LoS checks/s, planning time, mission speed, plot time, "
        "fleet load at 1x.")

# name -> module; run in this order.
SUITES: dict[str, str] = {
    "los": "autonomy.bench.los",
    "mission": "autonomy.bench.mission",
    "plots": "autonomy.bench.plots",
    "planner": "autonomy.bench.planner",
    "emulator": "sim_bridge.bench",
    "sitl": "fleet.bench_sim",
    "agreement": "fleet.bench_agreement",
    "load": "fleet.bench_load",
}


@dataclass(frozen=True)
class BenchConfig:
    suites: tuple[str, ...]
    quick: bool


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--only", metavar="NAME", action="append", default=None,
                        help=f"run only this suite (repeatable): {', '.join(SUITES)}")
    parser.add_argument("--quick", action="store_true",
                        help="smaller batches and fewer repeats: a smoke run, not a figure")


def run(args: argparse.Namespace) -> int:
    names = tuple(args.only) if args.only else tuple(SUITES)
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        raise UserError(f"unknown suite {', '.join(unknown)} (choose from {', '.join(SUITES)})")
    return main(BenchConfig(names, bool(args.quick)))


def main(config: BenchConfig) -> int:
    for name in config.suites:
        began = time.perf_counter()
        module = importlib.import_module(SUITES[name])
        for line in module.run(config.quick):
            print(line, flush=True)
        print(f"[{name}: {time.perf_counter() - began:.1f} s]", flush=True)
    return 0
