"""`sunpatrol check`: the report's figures, its exit codes and its JSON form."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from autonomy.check import check_scenario
from autonomy.scenario_load import load_scenario
from autonomy.world import World

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "config" / "scenarios"


def sunpatrol(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


@pytest.mark.parametrize("name", ["reference.yaml", "reference-15ms.yaml", "reference-2uav.yaml",
                                  "broadway.yaml"])
def test_committed_scenarios_are_feasible(name):
    proc = sunpatrol("check", str(SCENARIOS / name))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.rstrip().endswith("feasible")
    assert "v_opt 10.21 m/s, P_opt 126.0 W" in proc.stdout


def test_report_figures_for_the_reference():
    s = load_scenario(SCENARIOS / "reference.yaml")
    r = check_scenario(s)
    assert r.buildings_total == len(s.buildings)
    assert r.buildings_obstacles == sum(b.height_m > 65.0 for b in s.buildings)
    # Shadow share against a Monte-Carlo estimate with the world's own point test.
    rng = np.random.default_rng(0)
    pts = rng.uniform([s.area.east_min_m, s.area.north_min_m],
                      [s.area.east_max_m, s.area.north_max_m], size=(20_000, 2))
    dark = 1.0 - World.from_scenario(s).sunlit(pts, 0.0).mean()
    assert r.shadow_fraction_start == pytest.approx(dark, abs=0.01)
    assert r.shadow_fraction_max == r.shadow_fraction_start    # fixed sun
    (u,) = r.uavs
    assert u.initial_energy_j == s.uavs[0].battery_capacity_j
    expected = (u.initial_energy_j + 500.0 * 100.0 * math.sin(s.sun.fixed.elevation_rad)
                - 500.0 * u.cruise_power_w)
    assert u.margin_j == pytest.approx(expected)
    # "a modest margin": positive, but less than the battery itself.
    assert 0.0 < u.margin_j < u.initial_energy_j


def test_json_output_and_infeasible_exit_1(tmp_path):
    doc = yaml.safe_load((SCENARIOS / "reference.yaml").read_text())
    doc["uavs"][0]["battery_capacity_wh"] = 5.0
    bad = tmp_path / "weak.yaml"
    bad.write_text(yaml.safe_dump(doc))
    proc = sunpatrol("check", str(bad), "--json")
    assert proc.returncode == 1, proc.stderr
    report = json.loads(proc.stdout)
    assert report["feasible"] is False
    assert report["uavs"][0]["margin_j"] < 0
    assert "UAV 0: eq. 15 margin" in report["reasons"][0]
    text = sunpatrol("check", str(bad))
    assert text.returncode == 1 and "infeasible: UAV 0" in text.stdout


def test_no_uavs_is_infeasible(tmp_path):
    doc = yaml.safe_load((SCENARIOS / "reference.yaml").read_text())
    doc["uavs"] = []
    p = tmp_path / "empty.yaml"
    p.write_text(yaml.safe_dump(doc))
    proc = sunpatrol("check", str(p), "--json")
    assert proc.returncode == 1
    assert json.loads(proc.stdout)["reasons"] == ["the scenario has no UAVs"]


def test_varying_sun_reports_the_range_over_the_mission():
    r = check_scenario(load_scenario(SCENARIOS / "broadway.yaml"))
    assert not r.sun_fixed and 0.0 < r.shadow_fraction_start <= r.shadow_fraction_max < 1.0
    assert r.buildings_total == 67
