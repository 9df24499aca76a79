"""The in-process mission simulator's bookkeeping, driven by simple pilots (tests/mission_helpers):
coverage and visits recomputed independently from the written tracks, eq. 12 from visits.csv,
collisions, shadow time, energy, determinism per seed."""

from __future__ import annotations

import dataclasses
import json
import math
from collections import defaultdict

import numpy as np
import pytest

from autonomy.coverage import Visit, merge_visits, revisit_time
from autonomy.mission import MERGE_GAP_FACTOR, coverage_matrix, report_dict, simulate
from autonomy.rundir import (RunWriter, read_csv, read_events, read_visits, target_track_path,
                             uav_track_path)
from autonomy.scenario import Pose
from autonomy.world import World
from tests.mission_helpers import ChasePilot, StraightPilot, small_city


def _run(tmp_path, scenario, pilot, seed, dt_s=0.5, name="run"):
    out = tmp_path / name
    with RunWriter(out, dataclasses.asdict(scenario), [u.id for u in scenario.uavs],
                   [t.id for t in scenario.targets]) as w:
        result = simulate(scenario, pilot, seed=seed, dt_s=dt_s, recorder=w)
        w.finish(report_dict(result))
    return out, result


@pytest.fixture(scope="module")
def chase_run(tmp_path_factory):
    # The chase pilot ignores buildings: keep every block below z so it cannot hit one.
    scenario = small_city(n_uavs=2, duration_s=200.0, tall_m=60.0)
    out, result = _run(tmp_path_factory.mktemp("chase"), scenario, ChasePilot, seed=11)
    return scenario, out, result


def test_report_keys_and_invariants(chase_run):
    scenario, out, result = chase_run
    report = json.loads((out / "report.json").read_text())
    for key in ("max_revisit_s", "mean_revisit_s", "max_gap_with_ends_s", "targets", "uavs",
                "planner", "seed", "policy"):
        assert key in report
    assert report["seed"] == 11
    assert [t["id"] for t in report["targets"]] == [t.id for t in scenario.targets]
    assert report["max_revisit_s"] == max(t["revisit_s"] for t in report["targets"])
    assert report["mean_revisit_s"] == pytest.approx(
        np.mean([t["revisit_s"] for t in report["targets"]]))
    for u in report["uavs"]:
        assert u["collisions"] == 0
        assert u["min_battery_j"] > 0.0
        assert u["distance_m"] > 0.0
        # In-process UAVs fly at z from t = 0: everything is the at-z phase, nothing transit.
        assert u["shadow_time_transit_s"] == 0.0 and u["time_in_building_transit_s"] == 0.0
        assert u["shadow_time_at_z_s"] == u["shadow_time_s"]
        assert u["time_in_building_at_z_s"] == u["time_in_building_s"]
        assert u["min_clearance_transit_m"] is None
        # Every block of this city is below z (tall_m=60): no wall to measure at z.
        assert u["min_clearance_at_z_m"] is None
        # The battery balance closes: start + harvest - use = final (unless clamped at full).
        assert u["final_energy_j"] <= (u["start_energy_j"] + u["energy_harvested_j"]
                                       - u["energy_used_j"] + 1e-6)
    planner = report["planner"]
    assert planner["plans"] == sum(u["plans"] for u in report["uavs"]) > 0
    events = read_events(out)
    for u in report["uavs"]:
        assert sum(1 for e in events if e.uav == u["id"] and e.kind == "chose") == u["plans"]
    assert planner["plan_time_p50_s"] <= planner["plan_time_p95_s"]


def test_visits_and_revisit_recomputed_from_tracks(chase_run):
    """Definition 1 applied to tracks/*.csv reproduces visits.csv, and eq. 12 over visits.csv
    reproduces the report: the run directory is self-consistent without our simulator."""
    scenario, out, result = chase_run
    world = World.from_scenario(scenario)
    dt = result.dt_s
    recomputed: dict[tuple[int, int], list[Visit]] = defaultdict(list)
    for u in scenario.uavs:
        ut = read_csv(uav_track_path(out, u.id))
        uxy = np.column_stack([ut["x_m"], ut["y_m"]])
        for t in scenario.targets:
            tt = read_csv(target_track_path(out, t.id))
            assert tt["t_s"] == ut["t_s"]
            txy = np.column_stack([tt["x_m"], tt["y_m"]])
            cov = (np.linalg.norm(uxy - txy, axis=1) <= u.footprint_radius_m) \
                & world.camera_los(uxy, txy)
            times = np.asarray(ut["t_s"])
            edges = np.diff(np.concatenate([[0], cov.astype(int), [0]]))
            for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1):
                recomputed[(t.id, u.id)].append(Visit(times[a], times[b]))
    written: dict[tuple[int, int], list[Visit]] = defaultdict(list)
    for v in read_visits(out):
        written[(v.target, v.uav)].append(Visit(v.t_s, v.end_s))
    assert sorted(written) == sorted(recomputed)
    for key in written:
        assert sorted(written[key]) == pytest.approx(sorted(recomputed[key]))
    report = json.loads((out / "report.json").read_text())
    assert sum(len(v) for v in written.values()) >= len(scenario.targets)
    for t in report["targets"]:
        mine = [v for (tid, _), vs in written.items() if tid == t["id"] for v in vs]
        merged = merge_visits(mine, MERGE_GAP_FACTOR * dt)
        assert t["revisit_s"] == pytest.approx(revisit_time(merged, scenario.duration_s))
        assert t["visit_times_s"] == pytest.approx([v.start_s for v in merged])


def test_tracks_at_least_1_hz_and_cover_the_mission(chase_run):
    scenario, out, result = chase_run
    t = np.asarray(read_csv(uav_track_path(out, 1))["t_s"])
    assert t[0] == 0.0 and t[-1] == pytest.approx(scenario.duration_s)
    assert np.max(np.diff(t)) <= 1.0


def test_same_seed_same_run_other_seed_other_run(tmp_path):
    scenario = small_city(n_uavs=2, duration_s=120.0)
    a, ra = _run(tmp_path, scenario, ChasePilot, seed=5, name="a")
    b, rb = _run(tmp_path, scenario, ChasePilot, seed=5, name="b")
    c, rc = _run(tmp_path, scenario, ChasePilot, seed=6, name="c")
    for u in scenario.uavs:
        assert uav_track_path(a, u.id).read_bytes() == uav_track_path(b, u.id).read_bytes()
    assert (a / "visits.csv").read_bytes() == (b / "visits.csv").read_bytes()
    assert ra.max_revisit_s == rb.max_revisit_s
    assert any(uav_track_path(a, u.id).read_bytes() != uav_track_path(c, u.id).read_bytes()
               for u in scenario.uavs)


def test_flying_through_a_tall_building_is_counted_as_a_collision():
    # Straight east along y = 150 crosses the 100 m tall block (x 100..200) at z = 65 m,
    # and the low 40 m block is not an obstacle at y = 340.
    base = small_city(n_uavs=2, duration_s=40.0)
    uavs = (dataclasses.replace(base.uavs[0], start=Pose(0.0, 150.0, 0.0)),
            dataclasses.replace(base.uavs[1], start=Pose(250.0, 340.0, 0.0)))
    scenario = dataclasses.replace(base, uavs=uavs)
    result = simulate(scenario, StraightPilot, seed=0, dt_s=0.5)
    hit, over_low = result.uavs
    assert hit.collisions == 1
    assert hit.time_in_building_s == pytest.approx(10.0, abs=1.0)   # 100 m at 10 m/s
    assert over_low.collisions == 0 and over_low.time_in_building_s == 0.0
    assert result.collisions == 1
    # At z the whole time: the entry is at z, none of it transit.
    assert hit.time_in_building_at_z_s == hit.time_in_building_s
    assert hit.time_in_building_transit_s == 0.0
    # Clearance is signed: the 5 m samples pass x = 150, the tall block's middle, 50 m from
    # its walls, so the deepest sample is -50 m.
    assert hit.min_clearance_at_z_m == pytest.approx(-50.0)
    # The 40 m block is below z and does not count; the tall block's corner (200, 200) is
    # nearest, seen from the start (250, 340), and the UAV flies away from it.
    assert over_low.min_clearance_at_z_m == pytest.approx(math.hypot(50.0, 140.0))
    assert hit.min_clearance_transit_m == over_low.min_clearance_transit_m == math.inf


def test_shadow_time_and_energy_bookkeeping():
    # Sun from the south-east: the tall block's shadow at 65 m lies north-west of it.
    base = small_city(n_uavs=1, duration_s=30.0)
    world = World.from_scenario(base)
    shadowed = dataclasses.replace(base, uavs=(dataclasses.replace(
        base.uavs[0], start=Pose(90.0, 260.0, -math.pi / 2)),))
    sunny = dataclasses.replace(base, uavs=(dataclasses.replace(
        base.uavs[0], start=Pose(400.0, 0.0, math.pi / 2)),))
    assert not world.sunlit(np.array([[90.0, 150.0]]))[0]
    rs = simulate(shadowed, StraightPilot, seed=0, dt_s=0.5).uavs[0]
    rl = simulate(sunny, StraightPilot, seed=0, dt_s=0.5).uavs[0]
    assert rl.shadow_time_s == 0.0 and rs.shadow_time_s > 0.0
    # Shadow at the mission altitude is the at-z figure (what the no-fly rule is about); the
    # in-process UAV never climbs or lands, so no shadow time is transit.
    assert rs.shadow_time_at_z_s == rs.shadow_time_s and rs.shadow_time_transit_s == 0.0
    assert rl.shadow_time_at_z_s == rl.shadow_time_transit_s == 0.0
    report = report_dict(simulate(shadowed, StraightPilot, seed=0, dt_s=0.5))["uavs"][0]
    assert report["shadow_time_at_z_s"] == report["shadow_time_s"] == rs.shadow_time_s
    assert report["shadow_time_transit_s"] == 0.0
    assert rs.energy_harvested_j < rl.energy_harvested_j
    power = base.uavs[0].power.power_w(10.0)
    assert rl.energy_used_j == pytest.approx(power * 30.0)
    assert rl.distance_m == pytest.approx(300.0)
    assert rl.min_energy_j < rl.start_energy_j


def test_bad_time_step_is_refused():
    for dt in (0.0, -1.0, float("nan"), 0.3):      # 0.3 s does not divide 200 s
        with pytest.raises(ValueError):
            simulate(small_city(duration_s=200.0), ChasePilot, seed=0, dt_s=dt)


def test_policy_override_reaches_the_pilots():
    seen = []

    def factory(scenario, world, trajectories, index, rng):
        seen.append(scenario.planner.policy)
        return StraightPilot(scenario, world, trajectories, index, rng)

    result = simulate(small_city(duration_s=10.0), factory, seed=0, policy="max_gamma")
    assert result.policy == "max_gamma" and seen == ["max_gamma", "max_gamma"]


def test_coverage_needs_range_and_line_of_sight_from_the_actual_height():
    # Over the east edge of the 40 m 'low' block (x 300..380), a target 30 m east on the
    # ground: seen from z = 65 m (the sight line clears the roof edge at 43 m), hidden from a
    # UAV that has sunk to 45 m (the line meets the edge at 30 m), out of range at 60 m.
    world = World.from_scenario(small_city())
    uav = np.array([[370.0, 340.0]])
    target = np.array([[400.0, 340.0], [430.0, 340.0]])
    radius = np.array([50.0])
    assert coverage_matrix(world, uav, target, radius).tolist() == [[True, False]]
    assert coverage_matrix(world, uav, target, radius, np.array([65.0])).tolist() == [[True, False]]
    assert coverage_matrix(world, uav, target, radius, np.array([45.0])).tolist() == [[False, False]]
