"""Agreement: `sunpatrol sim` (every process real: recorder, target emulator, vehicle
emulators, onboard services, MAVLink over UDP, zenoh on loopback) and the in-process simulator
on the same scenario and seed give the same max revisit time within the stated tolerance
(docs/deploy.md): 25 % of the in-process value plus the SITL take-off time (in-process UAVs
start at altitude)."""

from __future__ import annotations

import io
import json
from dataclasses import replace

import numpy as np
import pytest

from autonomy.mission import NavigatorPilots, simulate
from autonomy.rundir import read_csv
from fleet.cli_sim import EMBEDDED_SCENARIO, embedded_file, sim_config
from fleet.launcher import main

RELATIVE_TOLERANCE = 0.25
SPEEDUP = 20.0


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "flaky through the onboard service (issue 5), not the recording: 2026-12-14, reference-2uav "
    "seed 1 at x20, in-process 211.8 s; 8 SITL runs 218.8, 226.2, 247.5, 256.2, 267.0, 279.2 "
    "(pass) and 322.2, 362.5 (fail: a UAV entered a building / flew into shadow and stopped "
    "patrolling); the recorder agrees with the UAVs' own zenoh visit reports to 0.2 s"))
def test_sitl_max_revisit_agrees_with_the_in_process_simulator(tmp_path):
    config = sim_config(None, out=tmp_path / "sitl", speedup=SPEEDUP, plots=False)
    config = replace(config, progress_stream=io.StringIO(), show_progress=False)
    scenario = config.scenario
    in_process = simulate(scenario, NavigatorPilots(), seed=scenario.seed)
    code = main(config)
    report = json.loads((tmp_path / "sitl" / "report.json").read_text())
    assert report["sitl"]["complete"]
    takeoff_s = 0.0
    for uav in scenario.uavs:
        track = read_csv(tmp_path / "sitl" / "tracks" / f"uav-{uav.id}.csv")
        up = np.flatnonzero(np.asarray(track["z_m"]) >= scenario.altitude_m - 5.0)
        assert len(up), f"UAV {uav.id} never reached altitude"
        takeoff_s = max(takeoff_s, float(track["t_s"][up[0]]))
    allowed = RELATIVE_TOLERANCE * in_process.max_revisit_s + takeoff_s
    sitl = report["max_revisit_s"]
    print(f"{EMBEDDED_SCENARIO}: in-process max revisit {in_process.max_revisit_s:.1f} s, SITL "
          f"{sitl:.1f} s (x{SPEEDUP:g}, exit {code}, take-off {takeoff_s:.1f} s), allowed "
          f"difference {allowed:.1f} s")
    assert abs(sitl - in_process.max_revisit_s) <= allowed, report["sitl"]["safety"]
    assert embedded_file(EMBEDDED_SCENARIO).is_file()
