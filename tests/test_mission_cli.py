"""`sunpatrol simulate` and `sunpatrol evaluate` as a user runs them: real processes, real files,
the real planner and navigator, on the reference city (shortened to keep the suite lean)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from autonomy.coverage import merge_visits, revisit_time, Visit
from autonomy.mission import MERGE_GAP_FACTOR
from autonomy.rundir import (read_csv, read_events, read_visits, target_track_path,
                             uav_track_path)
from autonomy.scenario_load import load_scenario, scenario_from_dict, scenario_to_dict
from autonomy.world import World

REPO = Path(__file__).resolve().parent.parent
REFERENCE_2UAV = REPO / "config" / "scenarios" / "reference-2uav.yaml"


def _sunpatrol(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory) -> Path:
    """The 2-UAV reference city with a 200 s mission: JSON is YAML, so the resolved dict is a
    valid scenario file."""
    data = scenario_to_dict(load_scenario(REFERENCE_2UAV))
    data["duration_s"] = 200.0
    data["name"] = "reference-2uav-200s"
    # Only the planner's wall-clock deadline depends on the machine's load; with a generous one
    # the node budget alone bounds each plan and the run is a pure function of the seed.
    data["planner"]["deadline_s"] = 30.0
    data.pop("source_file", None)
    path = tmp_path_factory.mktemp("scn") / "short.yaml"
    path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def cli_run(short_scenario, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "run"
    proc = _sunpatrol("simulate", str(short_scenario), "--out", str(out), "--seed", "7")
    assert proc.returncode == 0, proc.stderr
    assert "max revisit" in proc.stdout
    return out


def test_cli_writes_a_complete_run_directory(cli_run, short_scenario):
    out = cli_run
    report = json.loads((out / "report.json").read_text())
    scenario = scenario_from_dict(json.loads((out / "scenario.json").read_text()))
    assert scenario.seed == 7 and report["seed"] == 7
    assert report["policy"] == scenario.planner.policy
    assert report["collisions"] == 0
    for u in report["uavs"]:
        assert u["collisions"] == 0 and u["time_in_building_s"] == 0.0
        assert u["min_battery_j"] > 0.0
    assert report["planner"]["plans"] >= 1
    assert 0.0 <= report["planner"]["failure_rate"] <= 1.0
    events = read_events(out)
    chosen = [e for e in events if e.kind == "chose"]
    assert chosen and all(e.target in {t.id for t in scenario.targets} for e in chosen)
    assert {e.uav for e in chosen} <= {u.id for u in scenario.uavs}
    for name in report["plots"]:
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_cli_run_is_self_consistent(cli_run):
    """Coverage recomputed from the tracks with the scenario.json city reproduces visits.csv,
    and eq. 12 over visits.csv reproduces report.json."""
    out = cli_run
    scenario = scenario_from_dict(json.loads((out / "scenario.json").read_text()))
    report = json.loads((out / "report.json").read_text())
    world = World.from_scenario(scenario)
    recomputed = set()
    for u in scenario.uavs:
        ut = read_csv(uav_track_path(out, u.id))
        uxy = np.column_stack([ut["x_m"], ut["y_m"]])
        assert max(np.diff(ut["t_s"])) <= 1.0 and ut["t_s"][-1] == pytest.approx(200.0)
        for t in scenario.targets:
            tt = read_csv(target_track_path(out, t.id))
            txy = np.column_stack([tt["x_m"], tt["y_m"]])
            cov = (np.hypot(*(uxy - txy).T) <= u.footprint_radius_m) \
                & world.camera_los(uxy, txy)
            edges = np.diff(np.concatenate([[0], cov.astype(int), [0]]))
            for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1):
                recomputed.add((t.id, u.id, round(ut["t_s"][a], 3), round(ut["t_s"][b], 3)))
    written = {(v.target, v.uav, round(v.t_s, 3), round(v.end_s, 3)) for v in read_visits(out)}
    assert written == recomputed
    for t in report["targets"]:
        mine = [Visit(a, b) for (j, _, a, b) in written if j == t["id"]]
        merged = merge_visits(mine, MERGE_GAP_FACTOR * report["dt_s"])
        assert t["revisit_s"] == pytest.approx(revisit_time(merged, scenario.duration_s))
    assert report["max_revisit_s"] == max(t["revisit_s"] for t in report["targets"])


def test_same_seed_gives_the_same_tracks(cli_run, short_scenario, tmp_path):
    out = tmp_path / "again"
    proc = _sunpatrol("simulate", str(short_scenario), "--out", str(out), "--seed", "7",
                      "--no-plots")
    assert proc.returncode == 0, proc.stderr
    scenario = load_scenario(short_scenario)
    for u in scenario.uavs:
        assert uav_track_path(out, u.id).read_bytes() == uav_track_path(cli_run, u.id).read_bytes()
    assert (out / "visits.csv").read_bytes() == (cli_run / "visits.csv").read_bytes()
    assert not (out / "plots").exists() or not list((out / "plots").glob("*.png"))


def test_bad_input_is_one_clear_line(tmp_path, short_scenario):
    proc = _sunpatrol("simulate", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    (tmp_path / "notes.txt").write_text("mine")
    proc = _sunpatrol("simulate", str(short_scenario), "--out", str(tmp_path))
    assert proc.returncode == 2 and "not a run directory" in proc.stderr
    proc = _sunpatrol("evaluate", str(short_scenario), "--seeds", "0")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_evaluate_prints_a_table_and_json(short_scenario):
    proc = _sunpatrol("evaluate", str(short_scenario), "--seeds", "2", "--policies",
                      "nn_lambda", "random", "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert [s["policy"] for s in data["summary"]] == ["nn_lambda", "random"]
    assert len(data["runs"]) == 4 and {r["seed"] for r in data["runs"]} == {0, 1}
    for s in data["summary"]:
        worst = [r["max_revisit_s"] for r in data["runs"] if r["policy"] == s["policy"]]
        assert s["max_revisit_mean_s"] == pytest.approx(np.mean(worst))
        assert s["collisions"] == 0


def test_evaluate_table(short_scenario):
    proc = _sunpatrol("evaluate", str(short_scenario), "--seeds", "1", "--policies", "max_gamma")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "max rev p90 s" in lines[0] and "plan p50 ms" in lines[0]
    assert lines[2].split()[:3] == ["reference-2uav-200s", "max_gamma", "1"]


def test_interrupted_simulation_leaves_a_valid_directory(short_scenario, tmp_path):
    """Ctrl-C mid-run: exit 130, the tracks recorded so far are complete CSV rows, no report."""
    data = json.loads(short_scenario.read_text())
    data["duration_s"] = 3000.0          # long enough that the signal lands mid-run
    long_file = tmp_path / "long.yaml"
    long_file.write_text(json.dumps(data))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "simulate", str(long_file),
                             "--out", str(out), "--no-plots"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    track = out / "tracks" / f"uav-{data['uavs'][0]['id']}.csv"
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline and proc.poll() is None:
        if track.exists() and track.stat().st_size > 20_000:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert not (out / "report.json").exists()
    assert json.loads((out / "scenario.json").read_text())["duration_s"] == 3000.0
    rows = read_csv(track)
    n = len(rows["t_s"])
    assert n > 100 and all(len(col) == n for col in rows.values())
    assert rows["t_s"][-1] < 3000.0
    assert np.all(np.diff(rows["t_s"]) > 0)
    read_visits(out)
    read_events(out)
