"""`sunpatrol bench --only sitl`: whole SITL fleets, every process included.

Cases:
- reference: the embedded 2-UAV reference scenario (500 s) at x40: wall time, achieved
  speed-up, CPU seconds per process;
- city10: a generated city with 10 UAVs, 50 targets and >= 200 buildings (500 s) at x5:
  the same, plus the setpoint gaps the vehicles saw (from their .tlogs, sim seconds) against
  the guided timeout, and the onboard services' guard and slow-loop counts;
- city5, city2 (full runs only): the same city and targets with 5 and 2 UAVs at x5, for the
  scaling with the number of UAVs.
`quick` cuts the missions to 60 s and runs reference and city10 only (a smoke run, not a
figure).
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from autonomy.scenario_load import load_scenario

GUIDED_TIMEOUT_S = 3.0          # the emulator's GUID_TIMEOUT default (sim_bridge.params)
CITY10_GENERATE = ("--seed", "3", "--uavs", "10", "--targets", "50", "--size", "2000,2000",
                   "--density", "0.7", "--duration", "500")
SCALING_UAVS = (5, 2)           # more cities like city10, with fewer UAVs (full runs only)
_EXIT_COUNTS = ("guard_stops", "guard_slowdowns", "slow_control_loops", "link_losses")


def onboard_counts(logs: Path, names: tuple[str, ...] = _EXIT_COUNTS) -> dict[str, int]:
    """Sums of the onboard services' `event=exit` counters (docs/onboard.md)."""
    out = dict.fromkeys(names, 0)
    for path in logs.glob("onboard-*.log"):
        for line in path.read_text(errors="replace").splitlines():
            if "event=exit" in line:
                for name in names:
                    m = re.search(rf"\b{name}=(\d+)", line)
                    out[name] += int(m.group(1)) if m else 0
    return out


def _case(name: str, scenario_path: Path | None, speedup: float, quick: bool,
          work: Path) -> list[str]:
    from fleet.cli_sim import sim_config
    from fleet.launcher import main

    config = sim_config(scenario_path, out=work / name, speedup=speedup, tlog=True)
    if quick:
        config = dataclasses.replace(config, scenario=dataclasses.replace(config.scenario,
                                                                          duration_s=60.0))
    s = config.scenario
    config = dataclasses.replace(config, progress_stream=io.StringIO(), show_progress=False)
    began = time.perf_counter()
    code = main(config)
    wall = time.perf_counter() - began
    lines = [f"sitl {name}: {len(s.uavs)} UAVs, {len(s.targets)} targets, "
             f"{len(s.buildings)} buildings, T = {s.duration_s:g} s at x{speedup:g}: "
             f"{wall:.1f} s wall = {s.duration_s / wall:.1f}x real time, exit {code}"]
    report_path = work / name / "report.json"
    if not report_path.exists():
        return lines + [f"sitl {name}: no report"]
    r = json.loads(report_path.read_text())
    sitl = r["sitl"]
    tl = sitl.get("wall_timeline_s", {})
    lines.append(f"  wall: start-up {tl.get('epoch', 0):.1f} s, mission "
                 f"{tl.get('mission_end', 0) - tl.get('epoch', 0):.1f} s, recorder end "
                 f"(report, plots) {tl.get('recorder_done', 0) - tl.get('mission_end', 0):.1f} s"
                 f"; max revisit {r['max_revisit_s']:.1f} s; safety: "
                 f"{'; '.join(sitl['safety']) or 'ok'}")
    by_role: dict[str, list[float]] = {}
    for p in sitl["processes"]:
        by_role.setdefault(p["role"], []).append(p["cpu_s"])
    total = sum(sum(v) for v in by_role.values())
    parts = ", ".join(f"{role} {sum(v):.1f} s ({len(v)} x {sum(v) / len(v):.1f})"
                      for role, v in by_role.items())
    lines.append(f"  CPU: {total:.1f} s total = {total / s.duration_s * 1000:.0f} ms per sim s "
                 f"(= {total / wall:.2f} cores); {parts}")
    lags = [p["vehicle_max_lag_s"] for p in sitl["processes"] if p["vehicle_max_lag_s"] is not None]
    gaps = sitl.get("setpoint_gaps", {})
    p50 = [g["gap_p50_s"] for g in gaps.values() if g["gap_p50_s"] is not None]
    p99 = [g["gap_p99_s"] for g in gaps.values() if g["gap_p99_s"] is not None]
    mx = [g["gap_max_s"] for g in gaps.values() if g["gap_max_s"] is not None]
    if p99:
        n_sp = sum(g["setpoints"] for g in gaps.values())
        lines.append(f"  setpoint gaps (sim s): p50 median UAV {statistics.median(p50):.2f}, "
                     f"p99 median UAV {statistics.median(p99):.2f}, worst UAV {max(p99):.2f}, "
                     f"max {max(mx):.2f} (guided timeout {GUIDED_TIMEOUT_S:g} s: "
                     f"{sum(m > GUIDED_TIMEOUT_S for m in mx)} of {len(mx)} UAVs exceeded it); "
                     f"{n_sp / len(gaps) / s.duration_s:.1f} setpoints per UAV per sim s; "
                     f"vehicle max lag {max(lags) if lags else 0:.2f} s")
    counts = onboard_counts(work / name / "logs")
    lines.append("  onboard: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return lines


def run(quick: bool) -> list[str]:
    lines = []
    with tempfile.TemporaryDirectory(prefix="sunpatrol-bench-sitl-") as tmp:
        work = Path(tmp)
        lines += _case("reference", None, 40.0, quick, work)
        lines += _case("city10", _city(work, 10), 5.0, quick, work)
        if not quick:
            for uavs in SCALING_UAVS:
                lines += _case(f"city{uavs}", _city(work, uavs), 5.0, quick, work)
    return lines


def _city(work: Path, uavs: int) -> Path:
    city = work / f"city{uavs}.yaml"
    args = list(CITY10_GENERATE)
    args[args.index("--uavs") + 1] = str(uavs)
    subprocess.run([sys.executable, "-m", "fleet.cli", "generate", *args, "--out", str(city)],
                   check=True, capture_output=True)
    assert len(load_scenario(city).buildings) >= 200
    return city
