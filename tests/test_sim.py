"""`sunpatrol sim`: the launcher, the recorder and the GCS-side MAVLink decoder.

The fleet tests start real processes (`sunpatrol record`, `sunpatrol targets`, `sunpatrol
vehicle`) talking over real UDP and real zenoh sessions on 127.0.0.1; the onboard service is a
stand-in (tests/sim_standin.py) that flies a fixed circle, so the recorder's output can be
checked against geometry. The agreement test at the end runs the real onboard service.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from autonomy.rundir import read_csv, read_visits
from autonomy.scenario import (Area, Building, GeoOrigin, Pose, Scenario, SunSpec, SunState,
                               TargetSpec, UavSpec, Waypoint)
from autonomy.scenario_load import load_scenario, scenario_to_dict
from autonomy.vehicle import VehicleState
from autonomy.world import World
from fleet import mavlink_gcs as gcs
from fleet.launcher import free_port
from fleet.recorder import FleetRecorder, RecorderConfig, safety_violations
from sim_bridge.mavlink_codec import Encoder, GeoFrame
from sim_bridge.telemetry import MsgId, battery_report

REPO = Path(__file__).resolve().parent.parent
STANDIN = Path(__file__).resolve().parent / "sim_standin.py"
HARNESS = Path(__file__).resolve().parent / "sim_harness.py"
ALTITUDE_M = 65.0
CIRCLE_SPEED_M_S, CIRCLE_RATE_RAD_S = 5.0, 0.1      # what the stand-in flies


def small_city(duration_s: float = 60.0) -> Scenario:
    """Two UAVs circling (radius 50 m, centres 50 m north of their starts); target 0 sits near
    UAV 0's circle, target 1 walks slowly far from both, a 30 m building blocks nothing."""
    uavs = (UavSpec(0, Pose(200.0, 200.0, 0.0), battery_capacity_j=20 * 3600.0),
            UavSpec(1, Pose(400.0, 400.0, 0.0), battery_capacity_j=20 * 3600.0))
    targets = (TargetSpec(0, (Waypoint(0.0, 200.0, 210.0),)),
               TargetSpec(1, (Waypoint(0.0, 900.0, 100.0), Waypoint(60.0, 900.0, 160.0))))
    buildings = (Building("low", ((700.0, 700.0), (740.0, 700.0), (740.0, 740.0),
                                  (700.0, 740.0)), 30.0),)
    return Scenario("sim-test", GeoOrigin(40.7395, -73.9895, 10.0), Area(0.0, 1000.0, 0.0, 1000.0),
                    ALTITUDE_M, duration_s, 7, SunSpec(fixed=SunState(math.radians(180.0),
                                                                      math.radians(60.0))),
                    buildings, uavs, targets)


@pytest.fixture(scope="module")
def city_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("city") / "sim-test.yaml"
    path.write_text(yaml.safe_dump(scenario_to_dict(small_city()), sort_keys=False))
    return path


def launch(city: Path, out: Path, *, speedup: float = 10.0, mode: str = "", tlog: bool = False,
           extra: list[str] = ()):
    """The launcher in its own process (tests/sim_harness.py: `sunpatrol sim` with the
    stand-in onboard service)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "SUNPATROL_STANDIN": mode}
    cmd = [sys.executable, str(HARNESS), str(city), str(out), repr(speedup), str(STANDIN)]
    if tlog:
        cmd.append("--tlog")
    cmd += list(extra)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True)


def pids_alive(pids) -> list[int]:
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # A zombie is dead for our purpose (its parent reaps it); only running ones count.
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.append(pid)
    return alive


def descendants(pid: int) -> list[int]:
    """Every live process below `pid` (by parent links, whatever their session)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(entry.name)] = int(fields[1])
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out += kids
        frontier += kids
    return out


def communicate_watching(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str, set[int]]:
    """Wait for `proc`, noting every process that ran below it."""
    import threading
    seen: set[int] = set()
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            seen.update(descendants(proc.pid))
            done.wait(0.3)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        done.set()
        watcher.join()
    return stdout, stderr, seen


# ------------------------------------------------------------------ pieces, no processes

def test_embedded_files_are_the_repository_ones():
    data = REPO / "fleet" / "data"
    for copy, original in ((data / "reference-2uav.yaml",
                            REPO / "config" / "scenarios" / "reference-2uav.yaml"),
                           (data / "sitl-peer.json5", REPO / "config" / "zenoh" / "sitl-peer.json5")):
        assert copy.read_bytes() == original.read_bytes(), \
            f"package data out of date: cp {original.relative_to(REPO)} {copy.relative_to(REPO)}"
    from fleet.cli_sim import EMBEDDED_SCENARIO, embedded_file
    assert load_scenario(embedded_file(EMBEDDED_SCENARIO)).name == "reference-2uav"


def _snapshot(scenario: Scenario, state: VehicleState, t_s: float):
    from sim_bridge.messages import FlightMode, LandedState, SystemStatus
    from sim_bridge.telemetry import Home, Snapshot
    uav = scenario.uavs[0]
    battery = battery_report(state.energy_j, uav.battery_capacity_j, state.power_w,
                             state.solar_w, 1234.0, 50.0, 22.2, 20.0)
    return Snapshot(t_s, t_s, 1_700_000_000.0 + t_s, state, FlightMode.GUIDED, True,
                    LandedState.IN_AIR, SystemStatus.ACTIVE, Home(0.0, 0.0, 0.0), battery,
                    False, 2, 0)


@pytest.mark.parametrize("heading", [0.0, 1.0, math.pi / 2, -2.5, 3.1])
def test_gcs_decoder_reads_the_emulator_codec_in_our_frame(heading):
    scenario = small_city()
    uav = scenario.uavs[0]
    state = VehicleState(t_s=12.5, east_m=123.4, north_m=-56.7, up_m=65.0, heading_rad=heading,
                         speed_m_s=-3.5, yaw_rate_rad_s=0.2, energy_j=0.37 * uav.battery_capacity_j,
                         solar_w=77.0, sunlit=True)
    enc = Encoder(GeoFrame(scenario.origin), sysid=1)
    snap = _snapshot(scenario, state, 12.5)
    dec = gcs.GcsDecoder()
    items = []
    for msg in (MsgId.LOCAL_POSITION_NED, MsgId.ATTITUDE, MsgId.BATTERY_STATUS,
                MsgId.NAMED_VALUE_FLOAT, MsgId.SYSTEM_TIME, MsgId.HEARTBEAT):
        for frame in enc.stream(msg, snap):
            items += dec.decode(frame, ("127.0.0.1", 1))
    by_type = {}
    for it in items:
        by_type.setdefault(type(it), []).append(it)
    p = by_type[gcs.Position][0]
    assert (p.east_m, p.north_m, p.up_m) == pytest.approx((123.4, -56.7, 65.0), abs=1e-3)
    assert p.boot_s == pytest.approx(12.5)
    a = by_type[gcs.Attitude][0]
    assert math.cos(a.heading_rad - heading) == pytest.approx(1.0, abs=1e-6)
    assert a.yaw_rate_rad_s == pytest.approx(0.2, abs=1e-6)
    # signed speed along the heading, as the run directory's v_m_s
    v = p.vel_east_m_s * math.cos(a.heading_rad) + p.vel_north_m_s * math.sin(a.heading_rad)
    assert v == pytest.approx(-3.5, abs=1e-5)
    b = by_type[gcs.Battery][0]
    energy = gcs.energy_from_voltage_j(b.voltage_v, 22.2, uav.battery_capacity_j)
    assert energy == pytest.approx(state.energy_j, rel=1e-3)
    named = {n.name: n.value for n in by_type[gcs.NamedValue]}
    assert named["SOLAR_W"] == pytest.approx(77.0)
    assert (named["SUNLIT"], named["BLDG_HITS"]) == (1.0, 2.0)
    assert by_type[gcs.SystemTime][0].unix_s == pytest.approx(1_700_000_012.5)
    assert by_type[gcs.Heartbeat][0].armed
    assert dec.rejected == 0


def test_gcs_decoder_counts_garbage_and_never_raises():
    dec = gcs.GcsDecoder()
    rng = np.random.default_rng(3)
    for n in range(300):
        blob = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        if n % 3 == 0:
            blob = b"\xfd" + blob      # looks like a MAVLink 2 start
        assert isinstance(dec.decode(blob, ("127.0.0.1", n % 5)), list)
    assert dec.accepted == 0


def _recorder(scenario: Scenario) -> FleetRecorder:
    from fleet.bus import BusConfig
    cfg = RecorderConfig(scenario=scenario, out_dir=Path("unused"), gcs_host="127.0.0.1",
                         gcs_port=0, bus=BusConfig(Path("unused.json5")), epoch_unix_s=0.0)
    return FleetRecorder(cfg, None, World.from_scenario(scenario))


def test_recorder_flags_a_building_entry_and_a_shadow_entry_from_telemetry():
    """Synthetic typed telemetry (as the decoder yields it): UAV 0 flies east at altitude
    through a tall building and its shadow; the recorder's summary must count both."""
    base = small_city(duration_s=20.0)
    tower = Building("tower", ((300.0, 180.0), (340.0, 180.0), (340.0, 220.0), (300.0, 220.0)),
                     120.0)
    scenario = Scenario(base.name, base.origin, base.area, base.altitude_m, 20.0, 1, base.sun,
                        (tower,), base.uavs, base.targets)
    rec = _recorder(scenario)
    world = rec.world
    for k in range(81):
        t = k * 0.25
        east = 200.0 + 10.0 * t
        sunlit = bool(world.sunlit_at(east, 200.0, ALTITUDE_M, t))
        for sysid, (e, n) in ((1, (east, 200.0)), (2, (400.0, 400.0))):
            rec.on_telemetry(gcs.Position(sysid, t, e, n, ALTITUDE_M, 10.0, 0.0), time.monotonic())
            rec.on_telemetry(gcs.Attitude(sysid, t, 0.0, 0.0), time.monotonic())
            rec.on_telemetry(gcs.NamedValue(sysid, t, "SUNLIT", 1.0 if sysid == 2 or sunlit
                                            else 0.0), time.monotonic())
    rec.write_rows_until(20.0)
    assert rec.rows_written == 81
    uavs = rec.summaries()
    assert uavs[0].collisions == 1 and uavs[1].collisions == 0
    assert rec.shadow_entries[0] >= 1 and rec.shadow_entries[1] == 0
    rules = safety_violations(scenario, uavs, rec.shadow_entries, [0, 0])
    assert any("UAV 0 entered a building" in r for r in rules)
    assert any("UAV 0 flew into shadow" in r for r in rules)
    assert not any("UAV 1" in r for r in rules)
    assert uavs[0].distance_m == pytest.approx(200.0, rel=1e-6)


def test_recorder_counts_a_take_off_through_shadow_as_transit_not_at_z(tmp_path):
    """UAV 0 takes off from a street in a tower's shadow (sun due south at 60 deg: at its
    start the shadow reaches up to 33.4 m), then flies south at z into the tower's shadow at z
    (it reaches 31.8 m north of the tower). The take-off's shadow must be transit, the
    flight's at z; clearance counts a 10 m shed only on the ground. The rows go to a real run
    directory, and the split is recomputed from its track file as docs/outputs.md says."""
    from autonomy.flight_phase import AT_ALTITUDE_TOLERANCE_M
    from autonomy.rundir import RunWriter
    from fleet.bus import BusConfig
    base = small_city(duration_s=50.0)
    tower = Building("tower", ((300.0, 180.0), (340.0, 180.0), (340.0, 220.0), (300.0, 220.0)),
                     120.0)
    shed = Building("shed", ((330.0, 275.0), (340.0, 275.0), (340.0, 285.0), (330.0, 285.0)),
                    10.0)
    uavs = (UavSpec(0, Pose(320.0, 270.0, 0.0), battery_capacity_j=20 * 3600.0),
            UavSpec(1, Pose(400.0, 400.0, 0.0), battery_capacity_j=20 * 3600.0))
    scenario = Scenario(base.name, base.origin, base.area, base.altitude_m, 50.0, 1, base.sun,
                        (tower, shed), uavs, base.targets)
    out = tmp_path / "run"
    cfg = RecorderConfig(scenario=scenario, out_dir=out, gcs_host="127.0.0.1", gcs_port=0,
                         bus=BusConfig(Path("unused.json5")), epoch_unix_s=0.0)
    world = World.from_scenario(scenario)

    def uav0(t: float) -> tuple[float, float, float, float]:
        """north, up, north velocity: 2 s on the ground, climb at 2.5 m/s to z (t = 28 s),
        south at 2 m/s to 30 m from the tower's north wall (t = 43 s), hover."""
        if t < 28.0:
            return 270.0, min(ALTITUDE_M, max(0.0, 2.5 * (t - 2.0))), 0.0
        if t < 43.0:
            return 270.0 - 2.0 * (t - 28.0), ALTITUDE_M, -2.0
        return 240.0, ALTITUDE_M, 0.0

    with RunWriter(out, scenario_to_dict(scenario), [0, 1], [t.id for t in scenario.targets]) \
            as writer:
        rec = FleetRecorder(cfg, writer, world)
        for k in range(201):
            t = k * 0.25
            north, up, v_north = uav0(t)
            for sysid, (e, n, u, vn) in ((1, (320.0, north, up, v_north)),
                                         (2, (400.0, 400.0, ALTITUDE_M, 0.0))):
                lit = world.sunlit_at(e, n, u, t)
                rec.on_telemetry(gcs.Position(sysid, t, e, n, u, 0.0, vn), time.monotonic())
                rec.on_telemetry(gcs.Attitude(sysid, t, -math.pi / 2, 0.0), time.monotonic())
                rec.on_telemetry(gcs.NamedValue(sysid, t, "SUNLIT", 1.0 if lit else 0.0),
                                 time.monotonic())
        rec.write_rows_until(50.0)
        assert rec.rows_written == 201
        rec.close_open_visits()
        writer.close()
        report = rec.report(1.0, 0)
        writer.finish(report)
    u0, u1 = report["uavs"]
    # In shadow on the ground and while climbing below 33.4 m: t = 0.25 .. 15.25 s (61 rows).
    assert u0["shadow_time_transit_s"] == pytest.approx(15.25, abs=0.3)
    # At z: from y < 251.8 m (t > 37.1 s) to the end, 13 s.
    assert u0["shadow_time_at_z_s"] == pytest.approx(13.0, abs=0.3)
    assert u0["shadow_time_s"] == pytest.approx(u0["shadow_time_at_z_s"]
                                                + u0["shadow_time_transit_s"])
    # Only the flight at z is a shadow entry against the no-margin rule; the take-off is not.
    assert report["sitl"]["shadow_entries"] == [1, 0]
    # At z only the tower counts: 20 m from its north wall at the end. On the ground the shed
    # (10 m) is a wall too: hypot(10, 5) from the start.
    assert u0["min_clearance_at_z_m"] == pytest.approx(20.0, abs=1e-6)
    assert u0["min_clearance_transit_m"] == pytest.approx(math.hypot(10.0, 5.0), abs=1e-6)
    assert u0["time_in_building_s"] == u0["time_in_building_at_z_s"] == 0.0
    # UAV 1 reports z from t = 0 on: no transit sample, so no transit clearance.
    assert u1["shadow_time_s"] == u1["shadow_time_transit_s"] == 0.0
    assert u1["min_clearance_transit_m"] is None
    assert u1["min_clearance_at_z_m"] == pytest.approx(math.hypot(60.0, 180.0), abs=1e-6)
    # Recomputed from the run directory: tracks/uav-0.csv's z_m and sunlit, dt = 0.25 s.
    track = read_csv(out / "tracks" / "uav-0.csv")
    z, lit = np.asarray(track["z_m"])[1:], np.asarray(track["sunlit"])[1:] > 0.5
    at_z = np.abs(z - ALTITUDE_M) <= AT_ALTITUDE_TOLERANCE_M
    on_disk = json.loads((out / "report.json").read_text())["uavs"][0]
    assert on_disk["shadow_time_at_z_s"] == pytest.approx(0.25 * (~lit & at_z).sum())
    assert on_disk["shadow_time_transit_s"] == pytest.approx(0.25 * (~lit & ~at_z).sum())
    assert on_disk == u0


# ------------------------------------------------------------------ whole fleet, processes

def _check_run_directory(out: Path, scenario: Scenario) -> dict:
    report = json.loads((out / "report.json").read_text())
    for key in ("max_revisit_s", "mean_revisit_s", "max_gap_with_ends_s", "collisions",
                "targets", "uavs", "planner", "plots", "seed", "duration_s", "dt_s"):
        assert key in report
    # The bound comes from the scenario alone, so a SITL report carries it as simulate's does.
    bound = report["revisit_bound"]
    assert bound is not None and 0.0 < bound["bound_s"] <= report["max_gap_with_ends_s"]
    grid = np.arange(0.0, scenario.duration_s + 1e-9, 0.25)
    tracks = {}
    for uav in scenario.uavs:
        tracks[uav.id] = read_csv(out / "tracks" / f"uav-{uav.id}.csv")
        assert np.allclose(tracks[uav.id]["t_s"], grid)
    targets = {}
    for t in scenario.targets:
        targets[t.id] = read_csv(out / "tracks" / f"target-{t.id}.csv")
        assert np.allclose(targets[t.id]["t_s"], grid)
    for p in report["plots"]:
        assert (out / p).stat().st_size > 1000
    return report, tracks, targets


def test_sim_records_the_fleet_and_leaves_nothing_behind(city_file, tmp_path):
    scenario = load_scenario(city_file)
    out = tmp_path / "run"
    proc = launch(city_file, out, speedup=10.0, tlog=True)
    deadline = time.monotonic() + 60
    while not (out / "sitl" / "run.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    run = json.loads((out / "sitl" / "run.json").read_text())
    # A hostile sender on the recorder's GCS port: a frame with a broken checksum, a frame
    # from a system id that is not in the fleet, and noise. Counted, ignored, run unharmed.
    enc = Encoder(GeoFrame(scenario.origin), sysid=1)
    snap = _snapshot(scenario, VehicleState(t_s=1.0, east_m=0.0, north_m=0.0, up_m=65.0,
                                            heading_rad=0.0), 1.0)
    good = enc.stream(MsgId.LOCAL_POSITION_NED, snap)[0]
    stranger = Encoder(GeoFrame(scenario.origin), sysid=77).stream(MsgId.LOCAL_POSITION_NED,
                                                                  snap)[0]
    time.sleep(max(0.0, run["epoch_unix_s"] - time.time()) + 0.5)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(5):
            s.sendto(good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]]), ("127.0.0.1", run["ports"]["gcs_udp"]))
            s.sendto(stranger, ("127.0.0.1", run["ports"]["gcs_udp"]))
            s.sendto(b"\xfd\x09garbage" * 3, ("127.0.0.1", run["ports"]["gcs_udp"]))
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr + stdout
    report, tracks, targets = _check_run_directory(out, scenario)
    sitl = report["sitl"]
    assert sitl["complete"] and sitl["safety"] == []
    assert sitl["mavlink_rejected"] >= 5
    names = {p["name"] for p in sitl["processes"]}
    assert names == {"recorder", "targets", "vehicle-0", "vehicle-1", "onboard-0", "onboard-1"}
    for name in names:
        log = out / "logs" / f"{name}.log"
        assert log.exists()
        if not name.startswith("onboard"):          # the stand-in says nothing
            assert log.stat().st_size > 0
    assert all(p["returncode"] == 0 or p["name"].startswith("onboard") for p in sitl["processes"])
    # What the vehicles did, as the recorder saw it: a climb to z, then the stand-in's circle.
    for uav in scenario.uavs:
        tr = tracks[uav.id]
        flying = np.asarray(tr["z_m"]) >= ALTITUDE_M - 0.5
        assert flying[-1] and flying.sum() > 40
        v = np.asarray(tr["v_m_s"])[flying][8:]
        w = np.asarray(tr["omega_rad_s"])[flying][8:]
        assert np.allclose(v, CIRCLE_SPEED_M_S, atol=0.05)
        assert np.allclose(w, CIRCLE_RATE_RAD_S, atol=1e-3)
        x, y = np.asarray(tr["x_m"])[flying][8:], np.asarray(tr["y_m"])[flying][8:]
        heading = np.asarray(tr["heading_rad"])[flying][8:]
        # the centre of curvature is R = v / omega to the left of the heading, and stays put
        cx, cy = x - 50.0 * np.sin(heading), y + 50.0 * np.cos(heading)
        assert np.ptp(cx) < 1.0 and np.ptp(cy) < 1.0
    # Targets: their true trajectories (what the target emulator published over zenoh).
    for spec in scenario.targets:
        from autonomy.trajectory import Trajectory
        expect = Trajectory.from_spec(spec).positions(np.asarray(targets[spec.id]["t_s"]))
        assert np.allclose(np.c_[targets[spec.id]["x_m"], targets[spec.id]["y_m"]], expect,
                           atol=1e-3)
    # Coverage recomputed from the CSVs exactly as docs/outputs.md says, against visits.csv.
    world = World.from_scenario(scenario)
    for spec in scenario.targets:
        covered = np.zeros(len(tracks[0]["t_s"]), dtype=bool)
        for uav in scenario.uavs:
            tr, tg = tracks[uav.id], targets[spec.id]
            uxy = np.c_[tr["x_m"], tr["y_m"]]
            txy = np.c_[tg["x_m"], tg["y_m"]]
            near = (np.linalg.norm(uxy - txy, axis=1) <= uav.footprint_radius_m) & \
                (np.asarray(tr["z_m"]) >= ALTITUDE_M - 5.0)
            los = world.camera_los(uxy, txy)
            covered |= near & los
        rows = [v for v in read_visits(out) if v.target == spec.id]
        from_csv = np.zeros_like(covered)
        for v in rows:
            from_csv |= (np.asarray(tracks[0]["t_s"]) >= v.t_s - 1e-9) & \
                (np.asarray(tracks[0]["t_s"]) <= v.end_s + 1e-9)
        assert np.array_equal(covered, from_csv)
    assert report["targets"][0]["visits"] >= 1          # target 0 sits by UAV 0's circle
    assert report["targets"][1]["visits"] == 0 and report["targets"][1]["revisit_s"] == 60.0
    gaps = sitl["setpoint_gaps"]
    assert set(gaps) == {"0", "1"} and all(g["setpoints"] > 50 for g in gaps.values())
    # Every child is gone, and so are its ports.
    assert pids_alive([p["pid"] for p in sitl["processes"]]) == []
    hub = json.loads((out / "sitl" / "zenoh-hub.json5").read_text())["listen"]["endpoints"][0]
    with socket.socket() as s:
        # TIME_WAIT connections are allowed with SO_REUSEADDR; a listener still open is not.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", int(hub.rsplit(":", 1)[1])))
        s.listen()
    assert "max revisit" in stdout and "recorder" in stdout
    # Phases: the vehicles take off from the ground (transit) and fly the mission at z; the
    # only building (30 m) is below z, so it is a wall only on the ground, straight below the
    # vertical take-off: from (200, 200) and (400, 400) to its corner (700, 700).
    for uav, u in zip(scenario.uavs, report["uavs"]):
        assert u["shadow_time_s"] == pytest.approx(u["shadow_time_at_z_s"]
                                                   + u["shadow_time_transit_s"])
        assert u["time_in_building_s"] == u["time_in_building_transit_s"] == 0.0
        assert u["min_clearance_at_z_m"] is None
        assert u["min_clearance_transit_m"] == pytest.approx(
            math.hypot(700.0 - uav.start.east_m, 700.0 - uav.start.north_m), abs=0.5)
    # The table shows them per UAV, in the report's figures.
    lines = stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:1] == ["UAV"])
    assert "shadow@z s" in lines[header] and "shadow tr s" in lines[header]
    assert "clear@z m" in lines[header] and "clear tr m" in lines[header]
    for u, line in zip(report["uavs"], lines[header + 1:]):
        cells = line.split()
        assert cells[0] == str(u["id"])
        assert float(cells[6]) == pytest.approx(u["shadow_time_at_z_s"], abs=0.05)
        assert float(cells[7]) == pytest.approx(u["shadow_time_transit_s"], abs=0.05)
        assert cells[8] == "-"
        assert float(cells[9]) == pytest.approx(u["min_clearance_transit_m"], abs=0.05)


def test_a_crashing_service_is_restarted_and_still_fails_the_run_with_one_line(
        city_file, tmp_path):
    # Restarted as its unit would be (tests/test_supervisor.py has the start limit), the run
    # goes on to T and keeps its report; the crash nobody asked for still fails the run.
    out = tmp_path / "crash"
    proc = launch(city_file, out, speedup=10.0, mode="crash")
    stdout, stderr, seen = communicate_watching(proc, 120)
    assert proc.returncode == 1
    reason = [ln for ln in stderr.splitlines() if ln.startswith("sunpatrol sim:")]
    assert len(reason) == 1 and "onboard-" in reason[0] and "code 3" in reason[0]
    assert "Traceback" not in stderr
    report = json.loads((out / "report.json").read_text())
    assert report["supervision"]["unplanned"]
    scenario = json.loads((out / "scenario.json").read_text())
    assert scenario["name"] == "sim-test"
    for uav in (0, 1):
        cols = read_csv(out / "tracks" / f"uav-{uav}.csv")       # header + whole rows only
        assert len(cols["t_s"]) == len(cols["energy_j"])
    assert len(seen) >= 6 and pids_alive(seen) == []


def test_sigint_stops_every_child_even_stubborn_ones(city_file, tmp_path):
    out = tmp_path / "interrupted"
    proc = launch(city_file, out, speedup=5.0, mode="stubborn")
    deadline = time.monotonic() + 60
    logs = out / "logs"
    while time.monotonic() < deadline and not (logs / "onboard-1.log").exists():
        time.sleep(0.1)
    time.sleep(6.0)        # into the mission: the stand-ins and their children are running
    children = descendants(proc.pid)
    assert len(children) >= 8    # launcher, 6 processes, 2 stubborn grandchildren
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "sunpatrol sim: interrupted" in stderr
    assert pids_alive(children) == []
    assert not (out / "report.json").exists()
    cols = read_csv(out / "tracks" / "uav-0.csv")
    assert len(cols["t_s"]) > 0 and np.all(np.diff(cols["t_s"]) > 0)


def test_cli_errors_are_one_line(tmp_path):
    def run(*args):
        p = subprocess.run([sys.executable, "-m", "fleet.cli", "sim", *args],
                           capture_output=True, text=True, timeout=60)
        return p.returncode, p.stderr.strip().splitlines()

    rc, err = run(str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "a"))
    assert rc == 2 and len(err) == 1 and "missing.yaml" in err[0]
    rc, err = run("--speedup", "0", "--out", str(tmp_path / "b"))
    assert rc == 2 and len(err) == 1 and "--speedup" in err[0]
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    rc, err = run("--out", str(busy))
    assert rc == 2 and len(err) == 1 and "not a run directory" in err[0]
    assert (busy / "notes.txt").read_text() == "mine"
    rc, err = run("--zenoh-config", str(REPO / "deploy" / "zenoh" / "router-client.json5"),
                  "--out", str(tmp_path / "c"))
    assert rc == 2 and len(err) == 1 and "peer-mode" in err[0]
    assert not (tmp_path / "c").exists()


def test_record_cli_errors_are_one_line(tmp_path, city_file):
    zcfg = REPO / "fleet" / "data" / "sitl-peer.json5"
    base = ["--scenario", str(city_file), "--out", str(tmp_path / "r"), "--zenoh-config",
            str(zcfg)]
    for extra, needle in ((["--gcs", "udpout:127.0.0.1:5"], "udpin:HOST:PORT"),
                          (["--gcs", "udpin:127.0.0.1:5", "--dt", "0.7"], "--dt"),
                          (["--gcs", "udpin:127.0.0.1:5", "--fleet", "a/b"], "--fleet")):
        p = subprocess.run([sys.executable, "-m", "fleet.cli", "record", *base, *extra],
                           capture_output=True, text=True, timeout=60)
        err = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(err) == 1 and needle in err[0], p.stderr
    assert not (tmp_path / "r").exists()


def test_progress_prints_a_line_per_tenth_of_the_mission_off_a_terminal():
    import io
    from fleet.progress import FleetProgress
    scenario = small_city(duration_s=100.0)
    stream = io.StringIO()
    progress = FleetProgress(scenario, stream)
    for k in range(401):
        t = k * 0.25
        progress.update({"t_s": t, "duration_s": 100.0, "visits": k // 50,
                         "max_revisit_s": t, "battery_pct": [100 - t / 10, 99.0], "uavs": [0, 1]})
    progress.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 11
    times = [float(ln.split("t=")[1].split("/")[0]) for ln in lines]
    assert times == sorted(times) and times[0] == 0.0 and times[-1] == 100.0
    assert "U0:90%" in lines[-1] and "U1:99%" in lines[-1] and "visits   8" in lines[-1]


def test_free_ports_are_bindable():
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        port = free_port(kind)
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", port))


def test_children_stop_when_the_launcher_is_killed_outright(city_file, tmp_path):
    """SIGKILL leaves the launcher no time to clean up: its children, each in its own session,
    must still go (parent-death signal) instead of flying on as orphans."""
    out = tmp_path / "orphans"
    proc = launch(city_file, out, speedup=5.0)
    deadline = time.monotonic() + 60
    while not (out / "sitl" / "run.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    pids = [p["pid"] for p in json.loads((out / "sitl" / "run.json").read_text())["processes"]]
    assert len(pids) == 6 and len(pids_alive(pids)) == 6
    proc.kill()
    proc.wait(timeout=10)
    deadline = time.monotonic() + 20
    while pids_alive(pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert pids_alive(pids) == []


def test_recorder_series_forget_what_written_rows_no_longer_need():
    # The recorder drops samples behind the written rows (they held the whole run in memory:
    # ~190 MB/h for 10 UAVs); every later read must give what it gave before.
    from fleet.recorder import _Series
    full, trimmed = _Series(), _Series()
    for k in range(200):
        t = 0.1 * k + 0.003
        for s in (full, trimmed):
            s.add(t, (float(k), 2.0 * k))
    trimmed.forget_before(12.0)
    assert len(trimmed.t) < 90 and trimmed.t[0] <= 12.0 < trimmed.t[1]
    for t in np.arange(12.0, 20.5, 0.05):
        assert trimmed.held(t) == full.held(t)
        assert trimmed.interpolated(t) == pytest.approx(full.interpolated(t))
    trimmed.forget_before(-5.0)            # nothing written yet: nothing dropped
    assert trimmed.t[0] <= 12.0
