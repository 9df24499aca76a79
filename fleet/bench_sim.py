"""`sunpatrol bench --only sitl`: whole SITL fleets, every process included.

Cases:
- reference: the embedded 2-UAV reference scenario (500 s) at x40: wall time, achieved
  speed-up, CPU seconds per process;
- city10: a generated city with 10 UAVs, 50 targets and >= 200 buildings (500 s) at x5:
  the same, plus the setpoint gaps the vehicles saw (from their .tlogs, sim seconds) against
  the guided timeout.
`quick` cuts both missions to 60 s (a smoke run, not a figure).
"""

from __future__ import annotations

import dataclasses
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from autonomy.scenario_load import load_scenario

GUIDED_TIMEOUT_S = 3.0          # the emulator's GUID_TIMEOUT default (sim_bridge.params)
CITY10_GENERATE = ("--seed", "3", "--uavs", "10", "--targets", "50", "--size", "2000,2000",
                   "--density", "0.7", "--duration", "500")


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
    p99 = [g["gap_p99_s"] for g in gaps.values() if g["gap_p99_s"] is not None]
    mx = [g["gap_max_s"] for g in gaps.values() if g["gap_max_s"] is not None]
    if p99:
        lines.append(f"  setpoint gaps (sim s): p99 worst UAV {max(p99):.2f}, max {max(mx):.2f} "
                     f"(guided timeout {GUIDED_TIMEOUT_S:g} s: "
                     f"{sum(m > GUIDED_TIMEOUT_S for m in mx)} UAVs exceeded it); vehicle max "
                     f"lag {max(lags) if lags else 0:.2f} s")
    return lines


def run(quick: bool) -> list[str]:
    lines = []
    with tempfile.TemporaryDirectory(prefix="sunpatrol-bench-sitl-") as tmp:
        work = Path(tmp)
        lines += _case("reference", None, 40.0, quick, work)
        city = work / "city10.yaml"
        subprocess.run([sys.executable, "-m", "fleet.cli", "generate", *CITY10_GENERATE,
                        "--out", str(city)], check=True, capture_output=True)
        assert len(load_scenario(city).buildings) >= 200
        lines += _case("city10", city, 5.0, quick, work)
    return lines
