"""`sunpatrol bench --only agreement`: does the SITL fleet fly the algorithm as the in-process
simulator does, whatever the machine's load?

For each seed, `sunpatrol simulate` (in-process) and `sunpatrol sim` (SITL: MAVLink, zenoh,
every process) fly reference-2uav; the max revisit of both is compared per seed and on the
mean. Each SITL case runs on a quiet machine and with one busy-loop process per core (a busy
laptop), at x20 and x40, and a x10 busy case gives the control loop's figures: setpoint gaps
(from the vehicles' .tlogs, vehicle seconds) against the guided timeout, the guard's hover
share, and airborne shadow and building entries.

Goals (issue 12): mean within 5 % at x20 and 10 % at x40, each seed within 10 % at x20; setpoint
gap p99 < 0.5 s and max < GUID_TIMEOUT at x10 under load; 0 airborne shadow and building
entries. Printed, not asserted: a figure is read, not a pass/fail of a timed test.

    python -m fleet.bench_agreement [--seeds 1-5] [--speedup 20 40] [--load quiet busy]
`quick` (CI): one seed, x20, quiet, a 150 s mission.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

GUIDED_TIMEOUT_S = 3.0          # the emulator's GUID_TIMEOUT default (sim_bridge.params)
QUICK_DURATION_S = 150.0
_COUNTS = ("setpoints", "guard_stops", "guard_slowdowns", "decisions_prepared",
           "decisions_adopted", "decisions_live")


def _spin() -> None:
    while True:
        pass


class BusyLoad:
    """One busy-loop process per core while the block runs: the load a busy laptop adds."""

    def __init__(self, on: bool) -> None:
        self.on = on
        self.procs: list[multiprocessing.Process] = []

    def __enter__(self) -> "BusyLoad":
        if self.on:
            for _ in range(os.cpu_count() or 1):
                p = multiprocessing.Process(target=_spin, daemon=True)
                p.start()
                self.procs.append(p)
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
            p.join(timeout=5.0)


def _scenario(scenario, duration_s: float | None, overrides: tuple[str, ...]):
    """The scenario with planner.KEY=VALUE overrides (both harnesses) and the duration."""
    from autonomy.scenario_load import with_overrides
    s = with_overrides(scenario, overrides)
    return s if duration_s is None else dataclasses.replace(s, duration_s=duration_s)


def in_process(seed: int, duration_s: float | None, overrides: tuple[str, ...]) -> float:
    from autonomy.mission import NavigatorPilots, simulate
    from fleet.cli_sim import sim_config
    scenario = _scenario(sim_config(None).scenario, duration_s, overrides)
    return simulate(scenario, NavigatorPilots(), seed=seed).max_revisit_s


def sitl(seed: int, speedup: float, busy: bool, duration_s: float | None, work: Path,
         overrides: tuple[str, ...]) -> dict:
    from fleet.bench_sim import onboard_counts
    from fleet.cli_sim import sim_config
    from fleet.launcher import main

    out = work / f"sim-{seed}-x{speedup:g}-{'busy' if busy else 'quiet'}"
    config = sim_config(None, out=out, speedup=speedup, seed=seed, tlog=True, plots=False)
    config = dataclasses.replace(config, scenario=_scenario(config.scenario, duration_s,
                                                            overrides))
    config = dataclasses.replace(config, progress_stream=io.StringIO(), show_progress=False)
    load_before = os.getloadavg()[0]
    with BusyLoad(busy):
        code = main(config)
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() \
        else None
    result = {"exit": code, "load": load_before, "report": report,
              "counts": onboard_counts(out / "logs", _COUNTS)}
    return result


def _case_lines(seeds, speedup: float, busy: bool, duration_s, work: Path,
                inproc: dict[int, float], overrides: tuple[str, ...]) -> list[str]:
    rows, sitl_values, ratios = [], [], []
    gaps_p99, gaps_max, shadow, building, hovers, setpoints = [], [], 0, 0, 0, 0
    adopted = live = 0
    for seed in seeds:
        r = sitl(seed, speedup, busy, duration_s, work, overrides)
        rep = r["report"]
        if rep is None:
            rows.append(f"    seed {seed}: no report (exit {r['exit']})")
            continue
        s = rep["sitl"]
        value = rep["max_revisit_s"]
        sitl_values.append(value)
        ratio = value / inproc[seed] - 1.0
        ratios.append(ratio)
        g = s.get("setpoint_gaps", {}).values()
        gaps_p99 += [x["gap_p99_s"] for x in g if x.get("gap_p99_s") is not None]
        gaps_max += [x["gap_max_s"] for x in g if x.get("gap_max_s") is not None]
        shadow += sum(s.get("shadow_entries", []))
        building += sum(u.get("collisions", 0) for u in rep["uavs"])
        c = r["counts"]
        hovers += c["guard_stops"]
        setpoints += c["setpoints"]
        adopted += c["decisions_adopted"]
        live += c["decisions_live"]
        rows.append(f"    seed {seed}: SITL {value:6.1f} s  in-process {inproc[seed]:6.1f} s  "
                    f"{ratio:+6.1%}  (load {r['load']:.1f} at start; safety: "
                    f"{'; '.join(s.get('safety', [])) or 'ok'})")
    head = f"agreement x{speedup:g} {'busy (one busy loop per core)' if busy else 'quiet'}:"
    if not sitl_values:
        return [head + " no SITL report"] + rows
    mean_in = statistics.mean(inproc[s] for s in seeds)
    mean_sitl = statistics.mean(sitl_values)
    lines = [f"{head} mean max revisit SITL {mean_sitl:.1f} s vs in-process {mean_in:.1f} s "
             f"({mean_sitl / mean_in - 1.0:+.1%}); worst seed {max(ratios, key=abs):+.1%}"]
    lines += rows
    if gaps_max:
        lines.append(f"    setpoint gaps (vehicle s): p99 worst UAV {max(gaps_p99):.2f}, max "
                     f"{max(gaps_max):.2f} (guided timeout {GUIDED_TIMEOUT_S:g} s: "
                     f"{sum(m >= GUIDED_TIMEOUT_S for m in gaps_max)} of {len(gaps_max)} "
                     f"UAV runs reached it)")
    lines.append(f"    guard hovers {hovers} of {setpoints} setpoints "
                 f"({hovers / max(1, setpoints):.2%}); decisions taken over from plan-ahead "
                 f"{adopted}, made at the survey {live}; airborne shadow entries {shadow}, "
                 f"building entries {building}")
    return lines


def measure(seeds, speedups, loads, duration_s: float | None,
            overrides: tuple[str, ...] = ()) -> list[str]:
    inproc = {seed: in_process(seed, duration_s, overrides) for seed in seeds}
    lines = [f"agreement: reference-2uav, seeds {seeds[0]}-{seeds[-1]}, in-process max revisit "
             + ", ".join(f"{inproc[s]:.1f}" for s in seeds) + " s"]
    with tempfile.TemporaryDirectory(prefix="sunpatrol-bench-agreement-") as tmp:
        for speedup in speedups:
            for load in loads:
                lines += _case_lines(seeds, speedup, load == "busy", duration_s, Path(tmp),
                                     inproc, overrides)
    return lines


def run(quick: bool) -> list[str]:
    if quick:
        return measure([1], [20.0], ["quiet"], QUICK_DURATION_S)
    return (measure([1, 2, 3, 4, 5], [20.0, 40.0], ["quiet", "busy"], None)
            + measure([1], [10.0], ["busy"], None))


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-", 1)
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fleet.bench_agreement",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=_seeds, default=[1, 2, 3, 4, 5])
    parser.add_argument("--speedup", type=float, nargs="+", default=[20.0])
    parser.add_argument("--load", nargs="+", choices=("quiet", "busy"), default=["quiet"])
    parser.add_argument("--duration", type=float, default=None, help="mission seconds")
    parser.add_argument("--set", action="append", default=[], metavar="planner.KEY=VALUE",
                        help="a planner setting for both harnesses (repeatable)")
    args = parser.parse_args(argv)
    began = time.perf_counter()
    for line in measure(args.seeds, args.speedup, args.load, args.duration, tuple(args.set)):
        print(line, flush=True)
    print(f"[agreement: {time.perf_counter() - began:.1f} s]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
