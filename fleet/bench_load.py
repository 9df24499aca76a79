"""`sunpatrol bench --only load`: whole SITL fleets at 1x real time, and the soak.

Issue 7's load goals, measured on a real `sunpatrol sim` run (every process of the fleet):

- setpoint gap p99 < 200 ms: gaps between the setpoints each vehicle emulator received (its
  .tlog; at 1x a sim second is a wall second);
- fleet state delivery p99 < 100 ms: an observer `FleetBus` in this process, joined to the
  run's zenoh hub, takes `now - t_s` of every `uav_state` it receives (same host, same clock,
  so the figure is publish-to-callback latency plus the service's stamping delay);
- memory growth < 10 MB/h per process: RSS of every process of the run from /proc, sampled
  every few seconds; growth is the least-squares slope after a warm-up (imports, planner grid
  and world caches are built in the first seconds and are not growth).

Cases: `load10` (10 UAVs) and `load20` (20 UAVs: 20 vehicle emulators and 20 onboard services),
120 s each; `quick` runs `load10` for 40 s only (a smoke run: a 40 s slope says little about
memory growth). The 1-hour soak is the same measurement run by hand:

    python -m fleet.bench_load --uavs 10 --duration 3600

Linux only (RSS from /proc/<pid>/status).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SETPOINT_GAP_GOAL_S = 0.200
DELIVERY_GOAL_S = 0.100
GROWTH_GOAL_MB_H = 10.0
TARGETS = 20
SAMPLE_EVERY_S = 2.0


@dataclass(frozen=True)
class LoadCase:
    name: str
    uavs: int
    duration_s: float
    targets: int = TARGETS
    seed: int = 3
    # The generator's 15 Wh default empties in ~15 min in this city (battery failsafe at
    # 886 s, measured): a soak must outlast that, so the fleet carries more.
    battery_wh: float = 200.0


def _generate(case: LoadCase, path: Path) -> None:
    subprocess.run([sys.executable, "-m", "fleet.cli", "generate", "--seed", str(case.seed),
                    "--uavs", str(case.uavs), "--targets", str(case.targets),
                    "--size", "2000,2000", "--density", "0.7",
                    "--battery-wh", repr(case.battery_wh),
                    "--duration", repr(case.duration_s), "--out", str(path)],
                   check=True, capture_output=True)


def _rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def growth_mb_per_h(samples: list[tuple[float, int]], warmup_s: float) -> float | None:
    """Least-squares slope of RSS (kB) over wall time (s) after the warm-up, in MB/h."""
    if not samples:
        return None
    t0 = samples[0][0]
    pts = [(t - t0, kb) for t, kb in samples if t - t0 >= warmup_s]
    if len(pts) < 3:
        return None
    t = np.array([p[0] for p in pts])
    kb = np.array([p[1] for p in pts], dtype=float)
    slope_kb_s = np.polyfit(t, kb, 1)[0]
    return float(slope_kb_s * 3600.0 / 1024.0)


class _Delivery:
    """Observer on the run's bus: latency of every uav_state received (wall seconds)."""

    def __init__(self, speedup: float):
        self.speedup = speedup
        self.lags_s: list[float] = []
        self.per_uav: dict[int, int] = {}
        self._lock = threading.Lock()
        self.now_s = None

    def on_state(self, state) -> None:
        lag = (self.now_s() - state.t_s) / self.speedup
        with self._lock:
            self.lags_s.append(lag)
            self.per_uav[state.uav_id] = self.per_uav.get(state.uav_id, 0) + 1


# The service's own defaults (the 1x reopen race this bench found is fixed in the service:
# reconnect_period_s 5 s and a heartbeat at once after each reopen).
ONBOARD_SETTINGS: dict = {}


def _monitor(out: Path, end_s: float, done: threading.Event, result: dict,
             sample_every_s: float, progress) -> None:
    """In a thread while the launcher runs: observer bus on the run's hub, RSS samples."""
    from fleet.bus import BusConfig, FleetBus, Handlers, ObserverRole
    from autonomy.clock import SimClock

    run_json = out / "sitl" / "run.json"
    while not run_json.exists():
        if done.wait(0.1):
            return
    run = json.loads(run_json.read_text())
    clock = SimClock(epoch_unix_s=run["epoch_unix_s"], speedup=run["speedup"])
    delivery = _Delivery(run["speedup"])
    delivery.now_s = clock.now_s
    result["delivery"] = delivery
    rss: dict[str, list[tuple[float, int]]] = result["rss"]
    pids = {p["name"]: p["pid"] for p in run["processes"]}
    config = BusConfig(out / "sitl" / "zenoh-peer.json5", fleet=run["fleet"])
    began = time.monotonic()
    with FleetBus(config, ObserverRole(), now_s=clock.now_s,
                  handlers=Handlers(on_uav_state=delivery.on_state)):
        last_print = time.monotonic()
        while not done.is_set():
            wall = time.time()
            if clock.now_s() > end_s:
                # Shutdown (SIGTERM, end actions, report) frees memory: not part of the run.
                break
            for name, pid in pids.items():
                kb = _rss_kb(pid)
                if kb is not None:
                    rss.setdefault(name, []).append((wall, kb))
            now = time.monotonic()
            if progress is not None and now - last_print > 60.0:
                last_print = now
                print(f"[{out.name}] {now - began:.0f} s wall, sim t = {clock.now_s():.0f} s, "
                      f"{len(delivery.lags_s)} states received", file=progress, flush=True)
            done.wait(sample_every_s)


def run_case(case: LoadCase, work: Path, *, sample_every_s: float = SAMPLE_EVERY_S,
             progress=None) -> dict:
    """Run one fleet at 1x (`sunpatrol sim`'s launcher, in this process's main thread: it
    handles SIGINT/SIGTERM) and return its figures (see `format_case`)."""
    import dataclasses
    import io

    from fleet.cli_sim import sim_config
    from fleet.launcher import main as launch

    scenario = work / f"{case.name}.yaml"
    _generate(case, scenario)
    out = work / case.name
    config = sim_config(scenario, out=out, speedup=1.0, tlog=True, plots=False,
                        fleet=case.name, onboard_settings=ONBOARD_SETTINGS)
    config = dataclasses.replace(config, progress_stream=io.StringIO(), show_progress=False)
    result: dict = {"rss": {}, "delivery": _Delivery(1.0)}
    done = threading.Event()
    monitor = threading.Thread(target=_monitor, daemon=True,
                               args=(out, case.duration_s, done, result, sample_every_s, progress))
    monitor.start()
    began = time.monotonic()
    stdout = sys.stdout
    try:
        sys.stdout = io.StringIO()      # the launcher's result table: not a bench line
        code = launch(config)
    finally:
        sys.stdout = stdout
        done.set()
        monitor.join(timeout=30)
    wall = time.monotonic() - began
    report_path = out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    sitl = report.get("sitl", {})
    delivery = result["delivery"]
    from fleet.mavlink_gcs import setpoint_times_from_tlog

    all_gaps = []
    for tlog in sorted((out / "tlogs").glob("*.tlog")):
        times = setpoint_times_from_tlog(tlog)
        all_gaps += list(np.diff(times)) if len(times) > 1 else []
    return {"all_gaps_s": all_gaps, "case": case, "exit": code, "wall_s": wall,
            "delivery_s": delivery.lags_s, "states_per_uav": dict(delivery.per_uav),
            "rss": result["rss"], "gaps": sitl.get("setpoint_gaps", {}),
            "processes": sitl.get("processes", []), "safety": sitl.get("safety", []),
            "load": os.getloadavg()}


def format_case(r: dict, warmup_s: float) -> list[str]:
    case: LoadCase = r["case"]
    lines = [f"load {case.name}: {case.uavs} UAVs, {case.targets} targets, T = "
             f"{case.duration_s:g} s at 1x: {r['wall_s']:.0f} s wall, sim exit {r['exit']}, "
             f"load average {r['load'][0]:.1f} (shared machine)"]
    gaps = r["gaps"]
    p99 = [g["gap_p99_s"] for g in gaps.values() if g.get("gap_p99_s") is not None]
    mx = [g["gap_max_s"] for g in gaps.values() if g.get("gap_max_s") is not None]
    if p99:
        worst = max(p99)
        lines.append(f"  setpoint gap p99: worst UAV {worst * 1e3:.0f} ms, median UAV "
                     f"{float(np.median(p99)) * 1e3:.0f} ms, max {max(mx) * 1e3:.0f} ms over "
                     f"{len(p99)} vehicles (goal p99 < {SETPOINT_GAP_GOAL_S * 1e3:.0f} ms: "
                     f"{'met' if worst < SETPOINT_GAP_GOAL_S else 'NOT met'})")
        g = np.array(r["all_gaps_s"])
        # The vehicle stamps a frame with its physics tick (0.1 s), so gaps are multiples of
        # the tick: 0.2 s is one tick that received no setpoint.
        lines.append(f"  setpoint gaps all vehicles (n = {len(g)}, resolution = the 0.1 s "
                     f"vehicle tick): >= 0.2 s {np.mean(g >= 0.15) * 100:.2f} %, >= 0.3 s "
                     f"{np.mean(g >= 0.25) * 100:.3f} %, >= 1 s {np.sum(g >= 0.95)}")
    else:
        lines.append("  setpoint gaps: no .tlog figures (run failed?)")
    lags = np.array(r["delivery_s"])
    if len(lags):
        p99d = float(np.percentile(lags, 99))
        lines.append(f"  fleet state delivery (uav_state, n = {len(lags)} from "
                     f"{len(r['states_per_uav'])} UAVs): p50 {np.percentile(lags, 50) * 1e3:.1f}"
                     f" ms, p99 {p99d * 1e3:.1f} ms, max {lags.max() * 1e3:.1f} ms (goal p99 < "
                     f"{DELIVERY_GOAL_S * 1e3:.0f} ms: "
                     f"{'met' if p99d < DELIVERY_GOAL_S else 'NOT met'})")
    else:
        lines.append("  fleet state delivery: no uav_state received")
    by_role: dict[str, list[tuple[str, float | None, int]]] = {}
    for name, samples in r["rss"].items():
        role = name.split("-")[0]
        by_role.setdefault(role, []).append(
            (name, growth_mb_per_h(samples, warmup_s), max(kb for _, kb in samples)))
    worst_growth = None
    for role, items in sorted(by_role.items()):
        growth = [g for _, g, _ in items if g is not None]
        peak = max(kb for _, _, kb in items) / 1024.0
        if growth:
            worst_growth = max(growth + ([worst_growth] if worst_growth is not None else []))
            lines.append(f"  memory {role} ({len(items)}): RSS peak {peak:.0f} MB, growth after "
                         f"{warmup_s:.0f} s warm-up {min(growth):+.1f} .. {max(growth):+.1f} MB/h")
        else:
            lines.append(f"  memory {role} ({len(items)}): RSS peak {peak:.0f} MB, too few "
                         f"samples for a slope")
    if worst_growth is not None:
        lines.append(f"  memory growth worst process {worst_growth:+.1f} MB/h (goal < "
                     f"{GROWTH_GOAL_MB_H:g} MB/h: "
                     f"{'met' if worst_growth < GROWTH_GOAL_MB_H else 'NOT met'}"
                     f"{'; a short run: the slope is not a soak figure' if case.duration_s < 1800 else ''})")
    cpu = [(p["role"], p["cpu_s"]) for p in r["processes"]]
    if cpu:
        total = sum(c for _, c in cpu)
        lines.append(f"  CPU all processes {total:.0f} s = {total / r['wall_s']:.2f} cores; "
                     f"safety: {'; '.join(r['safety']) or 'ok'}")
    return lines


def _warmup(duration_s: float) -> float:
    return min(300.0, max(15.0, 0.2 * duration_s))


def run(quick: bool) -> list[str]:
    cases = ([LoadCase("load10", 10, 40.0)] if quick else
             [LoadCase("load10", 10, 120.0), LoadCase("load20", 20, 120.0)])
    lines = []
    with tempfile.TemporaryDirectory(prefix="sunpatrol-bench-load-") as tmp:
        for case in cases:
            lines += format_case(run_case(case, Path(tmp)), _warmup(case.duration_s))
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fleet.bench_load",
                                     description="One SITL fleet at 1x: setpoint gaps, state "
                                                 "delivery and memory growth (the soak).")
    parser.add_argument("--uavs", type=int, default=10)
    parser.add_argument("--targets", type=int, default=TARGETS)
    parser.add_argument("--duration", type=float, default=3600.0, metavar="S")
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="work in DIR (kept: run directory, logs, tlogs) instead of a "
                             "temporary directory")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE",
                        help="also write the RSS samples and summary figures to FILE")
    args = parser.parse_args(argv)
    if not (1 <= args.uavs <= 64 and 1 <= args.targets <= 500 and 10 <= args.duration <= 86400):
        parser.error("--uavs in [1, 64], --targets in [1, 500], --duration in [10, 86400]")
    case = LoadCase(f"soak{args.uavs}", args.uavs, args.duration, args.targets)
    with tempfile.TemporaryDirectory(prefix="sunpatrol-soak-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        r = run_case(case, work, progress=sys.stderr)
    lines = format_case(r, _warmup(args.duration))
    print("\n".join(lines), flush=True)
    if args.json is not None:
        lags = r["delivery_s"]
        args.json.write_text(json.dumps({
            "lines": lines, "rss_samples": r["rss"], "gaps": r["gaps"],
            "delivery_p99_s": float(np.percentile(lags, 99)) if lags else None,
            "processes": r["processes"]}, indent=1))
    return 0 if r["exit"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
