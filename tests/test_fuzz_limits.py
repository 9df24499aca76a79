"""Whatever `check` accepts, every command runs (issue 17 item 5).

A property test generates schema-level scenarios at the edges of every field bound (each
bound's minimum and maximum, the next float inside an open bound, and sometimes just outside)
and at the limits across fields (autonomy.scenario_load `MAX_*`: just under and just over),
and runs each through `sunpatrol check`, `sunpatrol simulate` (in-process, through the real
CLI entry point) and the validation `sunpatrol sim` does before it starts any process
(`fleet.cli_sim.sim_config`, then what its children do with the scenario it writes: load it
again, and the target emulator's bus message for each target's densest horizon). Each must
either run or reject the file with the loader's one-line error and exit 2; nothing else.

`simulate` is run only on missions that are cheap (generated durations are a few seconds
where the duration is not what is under test); a mission whose size is the point of the case
(a week-long duration, a mission just under `MAX_MISSION_SAMPLES`) is checked and
sim-validated, and for `simulate` its arrays are checked by the same loader (see
`test_limit_at_and_over`). The planner's free knobs (`deadline_s`, `max_nodes`) are small
unless they are the field under test.

Examples: SUNPATROL_FUZZ_LIMITS_EXAMPLES (default 100: ~15-30 s of CPU).
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from autonomy import scenario_load as sl
from autonomy.errors import ScenarioError, UserError
from autonomy.scenario_load import (PLANNER_BOUNDS, PLANNER_CHOICES, _POWER_BOUNDS,
                                    load_scenario, scenario_from_dict, scenario_to_dict)
from autonomy.trajectory import Trajectory
from fleet import codec
from fleet.cli import main as cli_main
from fleet.cli_sim import sim_config
from sim_bridge.targets import target_state_at
from tests.test_fuzz_config import expect_object_or_user_error

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("SUNPATROL_FUZZ_LIMITS_EXAMPLES", "100"))
CHEAP_DURATION_S = 5.0

# A small valid mission: 200 m x 200 m, one building, one UAV, two targets, 5 s.
BASE: dict = {
    "name": "edge",
    "origin": {"lat_deg": 40.73815, "lon_deg": -73.98997, "alt_m": 0.0},
    "area": {"east_min_m": 0.0, "east_max_m": 200.0, "north_min_m": 0.0, "north_max_m": 200.0},
    "altitude_m": 65.0,
    "duration_s": CHEAP_DURATION_S,
    "seed": 3,
    "sun": {"azimuth_deg": 135.0, "elevation_deg": 50.0},
    "buildings": [{"id": "b0", "height_m": 80.0,
                   "footprint_m": [[150.0, 150.0], [180.0, 150.0], [180.0, 180.0],
                                   [150.0, 180.0]]}],
    "uavs": [{"id": 0, "start": {"east_m": 40.0, "north_m": 40.0, "heading_deg": 0.0}}],
    "targets": [{"id": 0, "waypoints": [[0.0, 100.0, 60.0], [5.0, 110.0, 60.0]]},
                {"id": 1, "waypoints": [[0.0, 60.0, 120.0]]}],
    "planner": {"deadline_s": 0.02, "max_nodes": 200},
}

COMPUTED_SUN = {"start_utc": "2024-06-21T16:00:00Z", "varying": True, "update_period_s": 60.0}

# (path, lower, upper, lower_open, upper_open, integer) of every numeric field with a bound.
# Planner and power bounds come from the loader's own tables; the rest is docs/scenario.md.
_U = ("uavs", 0)
FIELDS: list[tuple[tuple, float, float, bool, bool, bool]] = [
    (("altitude_m",), 0.0, 10_000.0, True, False, False),
    (("duration_s",), 0.0, sl.MAX_DURATION_S, True, False, False),
    (("seed",), 0, 2**63 - 1, False, False, True),
    (("origin", "lat_deg"), -90.0, 90.0, False, False, False),
    (("origin", "lon_deg"), -180.0, 180.0, False, False, False),
    (("origin", "alt_m"), -500.0, 9000.0, False, False, False),
    (("area", "east_min_m"), -sl.MAX_AREA_COORD_M, 40.0, False, False, False),
    (("area", "north_min_m"), -sl.MAX_AREA_COORD_M, 40.0, False, False, False),
    (("area", "east_max_m"), 180.0, sl.MAX_AREA_COORD_M, False, False, False),
    (("area", "north_max_m"), 180.0, sl.MAX_AREA_COORD_M, False, False, False),
    (("sun", "azimuth_deg"), 0.0, 360.0, False, True, False),
    (("sun", "elevation_deg"), sl.MIN_SUN_ELEVATION_DEG, 90.0, False, False, False),
    (("buildings", 0, "height_m"), 0.0, 1000.0, True, False, False),
    (("buildings", 0, "footprint_m", 1, 0), 150.0 + 1e-6, 2 * sl.MAX_AREA_COORD_M,
     False, False, False),
    ((*_U, "start", "heading_deg"), -360.0, 360.0, False, False, False),
    ((*_U, "max_speed_m_s"), 0.0, 100.0, True, False, False),
    ((*_U, "max_yaw_rate_rad_s"), 0.0, 20.0, True, False, False),
    ((*_U, "footprint_radius_m"), 0.0, 100_000.0, True, False, False),
    ((*_U, "battery_capacity_wh"), 0.0, 100_000.0, True, False, False),
    ((*_U, "initial_energy_wh"), 0.0, 100.0, False, False, False),
    ((*_U, "solar", "efficiency"), 0.0, 1.0, False, False, False),
    ((*_U, "solar", "area_m2"), 0.0, 100.0, False, False, False),
    ((*_U, "solar", "irradiance_w_m2"), 0.0, 1500.0, False, False, False),
    *[((*_U, "power", k), lo, hi, lo_open, False, False)
      for k, (lo, hi, lo_open) in _POWER_BOUNDS.items()],
    (("targets", 0, "waypoints", 0, 0), 0.0, 5.0, False, True, False),
    *[(("planner", k), lo, hi, lo_open, hi_open, isinstance(lo, int))
      for k, (lo, hi, lo_open, hi_open) in PLANNER_BOUNDS.items()],
]
# Fields the test keeps small so that `simulate` stays cheap, unless they are under test.
COSTLY = {("duration_s",), ("planner", "deadline_s"), ("planner", "max_nodes")}


def edge_values(lo, hi, lo_open, hi_open, integer) -> list:
    """Each bound's edge inside the range, and one step outside it."""
    if integer:
        return [lo, lo + 1, hi - 1, hi, lo - 1, hi + 1]
    inside_lo = math.nextafter(lo, math.inf) if lo_open else lo
    inside_hi = math.nextafter(hi, -math.inf) if hi_open else hi
    return [inside_lo, inside_hi, lo + (hi - lo) * 1e-9, math.nextafter(lo, -math.inf)
            if not lo_open else lo, math.nextafter(hi, math.inf) if not hi_open else hi]


def _set(doc, path, value) -> None:
    node = doc
    for key in path[:-1]:
        node = node.setdefault(key, {}) if isinstance(key, str) else node[key]
    node[path[-1]] = value


def _targets(n: int, area: dict, t_s: float = 0.0) -> list[dict]:
    e = 0.5 * (area["east_min_m"] + area["east_max_m"])
    n_ = 0.5 * (area["north_min_m"] + area["north_max_m"])
    return [{"id": j, "waypoints": [[t_s, e, n_]]} for j in range(n)]


def _uavs(n: int) -> list[dict]:
    # A grid of starts in the sunlit south-west of the base area, 10 m apart.
    return [{"id": i, "start": {"east_m": 5.0 + 10.0 * (i % 10), "north_m": 5.0 + 10.0 * (i // 10)}}
            for i in range(n)]


def _near(limit: int, over: bool) -> int:
    return limit + 1 if over else limit


@st.composite
def cross_field(draw, doc: dict) -> str:
    """Set `doc` at (just under or just over) one limit across fields; returns its name."""
    over = draw(st.booleans())
    kind = draw(st.sampled_from(["steps", "steps_tiny", "target_steps", "grid", "samples",
                                 "uav_pairs", "horizon_waypoints", "tree", "sun_updates"]))
    p = doc["planner"]
    if kind == "steps":
        doc["targets"] = doc["targets"][:1]     # else MAX_HORIZON_TARGET_STEPS binds first
        p["horizon_s"] = draw(st.sampled_from([1.0, 200.0, 86400.0]))
        p["step_s"] = p["horizon_s"] / (sl.MAX_HORIZON_STEPS * (1.001 if over else 0.999))
    elif kind == "steps_tiny":                 # the case of the issue
        p["step_s"] = draw(st.sampled_from([1e-9, 5e-324]))
    elif kind == "target_steps":
        n = draw(st.sampled_from([1, 2, 5]))
        doc["targets"] = _targets(n, doc["area"])
        per_target = sl.MAX_HORIZON_TARGET_STEPS // (3 * n)
        p["rollout_depth"] = 3
        p["horizon_s"] = 100.0
        p["step_s"] = p["horizon_s"] / (per_target + (1 if over else -1))
    elif kind == "grid":
        side = math.sqrt(sl.MAX_PLAN_GRID_CELLS) + (1.0 if over else -1.0)
        doc["area"] = {"east_min_m": 0.0, "east_max_m": side, "north_min_m": 0.0,
                       "north_max_m": side}
    elif kind == "samples":
        n = draw(st.sampled_from([4, 9]))     # fewer: T would exceed its own bound
        doc["targets"] = _targets(n, doc["area"])
        ticks = _near(sl.MAX_MISSION_SAMPLES // (1 + n), over)
        doc["duration_s"] = (ticks - 1) * sl.MISSION_DT_S
    elif kind == "uav_pairs":
        u = draw(st.sampled_from([7, 20]))    # fewer: T would exceed its own bound
        doc["uavs"] = _uavs(u)
        ticks = _near(sl.MAX_MISSION_UAV_PAIR_SAMPLES // (u * (u - 1)), over)
        doc["duration_s"] = (ticks - 1) * sl.MISSION_DT_S
    elif kind == "horizon_waypoints":
        n = _near(sl.MAX_WAYPOINTS_PER_HORIZON, over)
        p["horizon_s"] = 100.0
        gap = 100.0 / (n - 0.5)      # n waypoints inside one open 100 s window, not n + 1
        doc["duration_s"] = CHEAP_DURATION_S
        doc["targets"][0]["waypoints"] = [[k * gap, 100.0 + (k % 7), 60.0]
                                          for k in range(n + 3)]
    elif kind == "tree":
        n = draw(st.sampled_from([1, 2]))
        doc["targets"] = _targets(n, doc["area"])
        share = 2 if n > 1 else 1
        p["max_nodes"] = min(PLANNER_BOUNDS["max_nodes"][1],
                             (sl.MAX_TREE_TARGET_FLAGS // (share * n)) + (1 if over else 0))
        p["deadline_s"] = 0.02
    else:
        doc["sun"] = dict(COMPUTED_SUN)
        updates = sl.MAX_SUN_UPDATES * (1.001 if over else 0.999)
        doc["duration_s"] = 3600.0
        doc["sun"]["update_period_s"] = doc["duration_s"] / updates
    return kind


@st.composite
def edge_scenarios(draw) -> tuple[dict, set]:
    """A document with a few fields at their edges and maybe one cross-field limit; and the
    set of costly things it sets (so the caller knows whether simulate is cheap)."""
    doc = copy.deepcopy(BASE)
    touched: set = set()
    if draw(st.booleans()):
        doc["sun"] = dict(COMPUTED_SUN)
    for path, lo, hi, lo_open, hi_open, integer in draw(
            st.lists(st.sampled_from(FIELDS), min_size=1, max_size=3, unique_by=lambda f: f[0])):
        if path[0] == "sun" and "start_utc" in doc["sun"]:
            path = ("sun", "update_period_s")
            lo, hi, lo_open, hi_open = 0.0, 86400.0, True, False
        _set(doc, path, draw(st.sampled_from(edge_values(lo, hi, lo_open, hi_open, integer))))
        touched.add(path)
    if draw(st.integers(0, 2)) == 0:
        kind = draw(cross_field(doc))
        touched.add(("cross", kind))
        event(f"limit {kind}")
    # Planning effort is capped by both deadline_s and max_nodes: never lift both at once.
    if {("planner", "deadline_s"), ("planner", "max_nodes")} <= touched:
        doc["planner"]["max_nodes"] = 200
    return doc, touched


def cheap(doc: dict) -> bool:
    a = doc["area"]
    try:
        cells = (a["east_max_m"] - a["east_min_m"]) * (a["north_max_m"] - a["north_min_m"])
        steps = doc["planner"].get("horizon_s", 200.0) / doc["planner"].get("step_s", 1.0)
        return (0 < doc["duration_s"] <= 10 * CHEAP_DURATION_S and len(doc["uavs"]) <= 3
                and len(doc["targets"]) <= 5 and cells <= 4e6 and steps <= sl.MAX_HORIZON_STEPS
                and doc["planner"].get("deadline_s", 0.5) * doc["planner"].get(
                    "max_nodes", 3000) <= 1e5)
    except (TypeError, ZeroDivisionError):
        return False


def run_cli(argv: list[str]) -> tuple[int, str]:
    """The real entry point in-process, with --debug: an internal error raises here."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli_main(["--debug", *argv])
    return code, err.getvalue()


def assert_ran_or_rejected(argv: list[str], ran: tuple[int, ...]) -> int:
    code, err = run_cli(argv)
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "error:" in lines[0], err
        assert "Traceback" not in err and "internal error" not in err
    else:
        assert code in ran, (code, err)
    return code


def sim_validation(path: Path, out: Path) -> None:
    """What `sunpatrol sim` does with a scenario before and as it starts its processes,
    without starting them: sim_config (load + launch config), the children's load of the
    scenario.yaml it writes, and the target emulator's bus message at each target's densest
    horizon window."""
    config = expect_object_or_user_error(lambda: sim_config(path, out=out), object)
    if config is None:
        return
    written = yaml.safe_dump(scenario_to_dict(config.scenario), sort_keys=False)
    again = scenario_from_dict(yaml.safe_load(written), file="sitl/scenario.yaml")
    h = again.planner.horizon_s
    for spec in again.targets:
        tr = Trajectory.from_spec(spec)
        inside = np.searchsorted(tr.t_s, tr.t_s + h, side="left") - np.arange(len(tr.t_s))
        t0 = float(np.nextafter(tr.t_s[int(inside.argmax())], -np.inf))
        codec.encode(target_state_at(tr, max(0.0, t0), h))


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(edge_scenarios())
def test_scenarios_at_the_edges_run_or_are_rejected_cleanly_by_every_command(case):
    doc, _touched = case
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "edge.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
        checked = assert_ran_or_rejected(["check", str(path)], ran=(0, 1))
        event(f"check exit {checked}")
        if checked != 2 and cheap(doc):
            simulated = assert_ran_or_rejected(["simulate", str(path), "--out",
                                                str(Path(tmp) / "out"), "--no-plots"], ran=(0,))
            event(f"simulate exit {simulated}")
        sim_validation(path, Path(tmp) / "sim")
        if checked == 2:
            # What check refuses, every command refuses with the same loader error.
            with pytest.raises(UserError):
                sim_config(path, out=Path(tmp) / "sim")


# ------------------------------------------------------------- each limit, at and over

def _doc_at(kind: str, over: bool) -> dict:
    doc = copy.deepcopy(BASE)
    p = doc["planner"]
    if kind == "MAX_HORIZON_STEPS":
        p["horizon_s"], p["step_s"] = 100.0, 100.0 / _near(sl.MAX_HORIZON_STEPS, over)
        doc["targets"] = _targets(1, doc["area"])
    elif kind == "MAX_HORIZON_TARGET_STEPS":
        doc["targets"] = _targets(4, doc["area"])
        p["rollout_depth"], p["horizon_s"] = 2, 100.0
        p["step_s"] = 100.0 / _near(sl.MAX_HORIZON_TARGET_STEPS // 8, over)
    elif kind == "MAX_PLAN_GRID_CELLS":
        side = math.isqrt(sl.MAX_PLAN_GRID_CELLS)      # 1 m cells: 4000 m x 4000 m
        doc["area"]["east_max_m"] = float(side + (1 if over else 0))
        doc["area"]["north_max_m"] = float(side)
    elif kind == "MAX_MISSION_SAMPLES":
        doc["targets"] = _targets(9, doc["area"])      # 10 samples per tick
        ticks = _near(sl.MAX_MISSION_SAMPLES // 10, over)
        doc["duration_s"] = (ticks - 1) * sl.MISSION_DT_S
    elif kind == "MAX_MISSION_UAV_PAIR_SAMPLES":
        doc["uavs"] = _uavs(10)
        doc["targets"] = _targets(1, doc["area"])
        doc["duration_s"] = (_near(sl.MAX_MISSION_UAV_PAIR_SAMPLES // 90, over) - 1) * 0.25
    elif kind == "MAX_COVERAGE_PAIRS":
        doc["uavs"] = _uavs(10)
        doc["duration_s"] = 1.0
        p["horizon_s"] = 1.0
        doc["targets"] = _targets(_near(sl.MAX_COVERAGE_PAIRS // 10, over), doc["area"])
    elif kind == "MAX_WAYPOINTS_PER_TARGET":
        n = _near(sl.MAX_WAYPOINTS_PER_TARGET, over)
        p["horizon_s"] = 1.0
        doc["duration_s"] = 1.0
        doc["targets"][0]["waypoints"] = [[k * 0.01, 100.0, 60.0] for k in range(n)]
    elif kind == "MAX_WAYPOINTS_PER_HORIZON":
        n = _near(sl.MAX_WAYPOINTS_PER_HORIZON, over)
        p["horizon_s"] = 10.0
        doc["targets"][0]["waypoints"] = [[k * 10.0 / (n - 0.5), 100.0, 60.0]
                                          for k in range(n + 5)]
    elif kind == "MAX_TREE_TARGET_FLAGS":
        doc["targets"] = _targets(11, doc["area"])     # 2 x max_nodes x 11 flags
        p["max_nodes"] = _near(sl.MAX_TREE_TARGET_FLAGS // 22, over)
    elif kind == "MAX_BUILDINGS":
        n = _near(sl.MAX_BUILDINGS, over)
        doc["buildings"] = [{"id": i, "height_m": 10.0, "footprint_m": [
            [1000.0 + 3 * (i % 300), 3 * (i // 300)], [1001.0 + 3 * (i % 300), 3 * (i // 300)],
            [1000.0 + 3 * (i % 300), 1.0 + 3 * (i // 300)]]} for i in range(n)]
    else:
        raise AssertionError(kind)
    return doc


LIMITS = ["MAX_HORIZON_STEPS", "MAX_HORIZON_TARGET_STEPS", "MAX_PLAN_GRID_CELLS",
          "MAX_MISSION_SAMPLES", "MAX_MISSION_UAV_PAIR_SAMPLES", "MAX_COVERAGE_PAIRS",
          "MAX_WAYPOINTS_PER_TARGET", "MAX_WAYPOINTS_PER_HORIZON", "MAX_TREE_TARGET_FLAGS"]


@pytest.mark.parametrize("kind", LIMITS)
def test_limit_at_and_over(kind):
    """At each limit the scenario loads; one past it, the loader names the limit."""
    ok = scenario_from_dict(_doc_at(kind, over=False), file="at.yaml")
    assert ok.name == "edge"
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(_doc_at(kind, over=True), file="over.yaml")
    text = str(info.value)
    assert kind in text and "\n" not in text and text.startswith("over.yaml: "), text


def test_building_count_over_the_limit_is_refused_before_parsing():
    doc = _doc_at("MAX_BUILDINGS", over=True)
    with pytest.raises(ScenarioError, match="MAX_BUILDINGS"):
        scenario_from_dict(doc, file="over.yaml")


def test_a_finer_simulate_dt_is_checked_against_the_mission_limits(tmp_path):
    doc = copy.deepcopy(BASE)
    doc["duration_s"] = 100_000.0          # 400 001 ticks at 0.25 s: loads
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    load_scenario(path)
    code, err = run_cli(["simulate", str(path), "--out", str(tmp_path / "out"), "--dt", "0.001"])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "MAX_MISSION_TICKS" in err and "--dt 0.001 s" in err


def test_planner_overrides_are_checked_against_the_limits():
    scenario = scenario_from_dict(copy.deepcopy(BASE), file="base.yaml")
    with pytest.raises(ScenarioError, match="MAX_HORIZON_STEPS"):
        sl.with_overrides(scenario, ("planner.step_s=1e-9",))


@pytest.mark.parametrize("name, field", [("MAX_WAYPOINTS", "targets"),
                                         ("MAX_BUILDING_VERTICES", "buildings"),
                                         ("MAX_BUILDINGS", "buildings")])
def test_count_limits_too_big_to_build_here(monkeypatch, name, field):
    """Limits whose real size takes long to generate, checked at a lowered value: the base
    has 3 waypoints, 4 vertices and 1 building."""
    at = {"MAX_WAYPOINTS": 3, "MAX_BUILDING_VERTICES": 4, "MAX_BUILDINGS": 1}[name]
    monkeypatch.setattr(sl, name, at)
    scenario_from_dict(copy.deepcopy(BASE), file="at.yaml")
    monkeypatch.setattr(sl, name, at - 1)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(copy.deepcopy(BASE), file="over.yaml")
    assert str(info.value).startswith(f"over.yaml: {field}: ") and name in str(info.value)


@pytest.mark.parametrize("command", ["check", "simulate"])
def test_step_of_a_nanosecond_is_a_clear_error_through_the_cli(tmp_path, command):
    """Issue 17 item 5 as measured: `planner.step_s: 1e-9` passed `check`, then `simulate`
    died with "internal error: MemoryError: Unable to allocate 1.46 TiB"."""
    import subprocess
    import sys

    text = (REPO / "config" / "scenarios" / "reference-2uav.yaml").read_text()
    assert "\n  step_s: 1.0\n" in text
    path = tmp_path / "nanostep.yaml"
    path.write_text(text.replace("\n  step_s: 1.0\n", "\n  step_s: 1e-9\n"), encoding="utf-8")
    argv = [sys.executable, "-m", "fleet.cli", command, str(path)]
    if command == "simulate":
        argv += ["--out", str(tmp_path / "out")]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"sunpatrol {command}: error: {path}: "
                               f"planner.horizon_s / planner.step_s: 2e+11 time steps per plan")
    assert "MAX_HORIZON_STEPS" in lines[0] and "1,000,000" in lines[0]
    assert not (tmp_path / "out").exists()
