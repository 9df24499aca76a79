"""The onboard service against the real emulator and target emulator: separate processes,
real UDP MAVLink, real zenoh sessions on 127.0.0.1 with multicast scouting off."""

from __future__ import annotations

import json
import signal
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from autonomy.coverage import merge_visits, visits_from_samples
from autonomy.onboard.store import MissionStore
from autonomy.scenario_load import load_scenario
from autonomy.trajectory import Trajectory
from autonomy.world import World
from tests.onboard_helpers import (SCENARIO, ZENOH, Run, free_udp_port, read_tlog,
                                   track_xy)

SPEEDUP = 8.0
GUID_TIMEOUT_S = 3.0        # the emulator's default
# Lost link: 3 s of vehicle time, but at least 1 s of wall time (config defaults).
LINK_TIMEOUT_S = max(3.0, 1.0 * SPEEDUP)
STOP_WALL_S = LINK_TIMEOUT_S / SPEEDUP + 1.0


class NotifyListener:
    """A fake systemd: a real AF_UNIX datagram socket, read by a thread as systemd would."""

    def __init__(self, tmp_path):
        self.path = tmp_path / "notify.sock"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))
        self.sock.settimeout(0.1)
        self.messages: list[str] = []
        self._run = True
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while self._run:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except socket.timeout:
                continue
            except OSError:
                return

    def close(self) -> None:
        self._run = False
        self._thread.join(timeout=2)
        self.sock.close()


def _raw_session(run: Run) -> zenoh.Session:
    config = zenoh.Config.from_file(str(ZENOH))
    config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{run.zenoh_port}"]))
    return zenoh.open(config)


def _coverage_visits(scenario, world, t, xy, up, merge_gap_s):
    """Definition 1 recomputed from the vehicle's own telemetry."""
    radius = scenario.uavs[1].footprint_radius_m
    out = {}
    for spec in scenario.targets:
        q = Trajectory.from_spec(spec).positions(t)
        near = (np.hypot(*(xy - q).T) <= radius) & (up > 1.0)
        flags = near.copy()
        if near.any():
            flags[near] = world.camera_los(xy[near], q[near])
        out[spec.id] = merge_visits(visits_from_samples(t, flags), merge_gap_s)
    return out


def _matches(a, b, tol_s: float) -> bool:
    return any(abs(x.start_s - y.start_s) <= tol_s and abs(x.end_s - y.end_s) <= tol_s
               for x in a for y in b)


@pytest.mark.slow
def test_one_service_surveys_notifies_and_ends_by_its_action_on_sigterm(tmp_path):
    run = Run.new(tmp_path, SPEEDUP)
    port = free_udp_port()
    tlog = tmp_path / "v1.tlog"
    notify = NotifyListener(tmp_path)
    state = tmp_path / "state"
    targets = run.targets()
    vehicle = run.vehicle(1, port, tlog)
    # end_s far away: on a loaded machine start-up may eat much of the scenario's T.
    config = run.config("onboard.yaml", end_action="hold", end_s=5000.0)
    service = run.onboard(1, port, config, state,
                          env={"NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "2000000"})
    session = None
    try:
        service.wait_event("ready", 90)
        time.sleep(0.2)
        assert any("READY=1" in n for n in notify.messages)
        service.wait_event("airborne", 120)
        # Bad payloads from a raw session: garbage, wrong version, spoofed id, oversized.
        session = _raw_session(run)
        time.sleep(1.0)
        prefix = f"sunpatrol/{run.fleet}"
        bad = [(f"{prefix}/uav/7/state", b"\xff not json"),
               (f"{prefix}/uav/7/state", json.dumps({"v": 99, "type": "uav_state"}).encode()),
               (f"{prefix}/uav/7/claim", json.dumps({"v": 1, "type": "claim", "uav_id": 0,
                                                     "t_s": 1.0, "target_id": 1,
                                                     "intercept_t_s": 2.0}).encode()),
               (f"{prefix}/target/3/state", b"x" * 70000)]
        for _ in range(10):           # over a second: the routes to the service settle
            for key, data in bad:
                session.put(key, data)
            time.sleep(0.1)
        service.wait_event("visit", 90)
        # Link loss: the autopilot falls silent for longer than 3 s of vehicle time; the
        # service notices, keeps trying, and resumes from the vehicle's state when it is back.
        vehicle.signal(signal.SIGSTOP)
        time.sleep(STOP_WALL_S)
        vehicle.signal(signal.SIGCONT)
        service.wait_event("link_lost", 20)
        service.wait_event("resume_in_flight", 30)
        service.wait_event("mission", 30, where=lambda e: len(service.events("mission")) > 1)
        time.sleep(1.0)
        # In flight: SIGTERM ends it (end action, bus closed) within 5 s (issue 19).
        sent = time.monotonic()
        service.signal(signal.SIGTERM)
        assert service.wait(30) == 0
        took = time.monotonic() - sent
        print(f"in flight: SIGTERM -> exit {took:.2f} s")
        assert took <= 5.0, took
        time.sleep(0.2)
    finally:
        if session is not None:
            session.close()
        service.stop()
        time.sleep(1.0)          # let the vehicle log its LOITER heartbeats
        vehicle.stop()
        targets.stop()
        notify.close()

    joined = "\n".join(notify.messages)
    assert "READY=1" in joined and "WATCHDOG=1" in joined and "STOPPING=1" in joined
    assert joined.index("READY=1") < joined.index("STOPPING=1")
    assert "STATUS=" in joined
    end = service.events("end_action")[-1]
    assert end["action"] == "hold" and end["mode"] == "LOITER" and end["result"] == "ACCEPTED"
    summary = service.events("fleet_summary")[-1]
    assert int(summary["rejected"]) >= len(bad)
    for reason in ("malformed", "unknown_version", "spoofed", "oversized"):
        assert reason in summary["reasons"]

    scenario = load_scenario(SCENARIO)
    samples = read_tlog(tlog, run.epoch, {"GLOBAL_POSITION_INT", "HEARTBEAT",
                                          "SET_POSITION_TARGET_LOCAL_NED"})
    t, xy, up = track_xy(samples, scenario.origin)
    assert up.max() > 0.95 * scenario.altitude_m
    # The vehicle ended in LOITER (custom_mode 5), as the configured end action says.
    modes = [s.msg.custom_mode for s in samples if s.kind == "HEARTBEAT"
             and s.msg.get_srcSystem() == 2]
    assert modes[-1] == 5
    # Setpoints: >= 10 Hz of vehicle time while flying the mission, gaps below GUID_TIMEOUT.
    sp = np.array([s.t_s for s in samples if s.kind == "SET_POSITION_TARGET_LOCAL_NED"])
    assert len(sp) > 50
    gaps = np.diff(sp)
    # The one long gap is the link loss (the vehicle was stopped), none other.
    lost_s = float(service.events("link_lost")[-1]["t_s"])
    long = np.flatnonzero(gaps >= GUID_TIMEOUT_S)
    assert len(long) <= 1
    for k in long:
        assert sp[k] - 1.0 <= lost_s <= sp[k + 1] + 1.0
    gaps = np.delete(gaps, long)
    assert np.median(gaps) <= 0.1 + 0.02

    recorded = MissionStore(state, 1).loaded
    assert recorded.skipped == 0 and recorded.visits
    world = World.from_scenario(scenario)
    truth = _coverage_visits(scenario, world, t, xy, up, merge_gap_s=0.35)
    # Every visit the service recorded is one the telemetry shows, and vice versa (within
    # the telemetry period and the link latency at this speed-up), up to the SIGTERM.
    t_stop = max(v.end_s for vs in recorded.visits.values() for v in vs)
    tol = 1.5    # telemetry period + link latency at x8 on a loaded machine (sim s)
    # Around the link loss the service saw nothing: there a visit need only overlap.
    blind = (lost_s - LINK_TIMEOUT_S - tol, lost_s + STOP_WALL_S * SPEEDUP + 5.0)

    def in_blind(v) -> bool:
        return v.start_s <= blind[1] and v.end_s >= blind[0]

    def overlaps(v, others) -> bool:
        return any(v.start_s <= o.end_s and o.start_s <= v.end_s for o in others)

    for tid, visits in recorded.visits.items():
        for v in visits:
            if in_blind(v):
                assert overlaps(v, truth[tid]), (tid, v, truth[tid])
            else:
                assert _matches([v], truth[tid], tol), (tid, v, truth[tid])
    for tid, visits in truth.items():
        for v in visits:
            if v.end_s < t_stop - tol and v.end_s - v.start_s > 1.0 and not in_blind(v):
                assert _matches([v], recorded.visits.get(tid, ()), tol), (tid, v, recorded)


def test_ready_waits_for_the_autopilot_and_sigterm_without_one_exits_cleanly(tmp_path):
    run = Run.new(tmp_path, 1.0, start_in_s=0.0)
    notify = NotifyListener(tmp_path)
    # Someone to hear it on the bus: without a peer it waits for the bus, not the autopilot.
    targets = run.targets()
    service = run.onboard(0, free_udp_port(), run.config("onboard.yaml"), tmp_path / "state",
                          env={"NOTIFY_SOCKET": str(notify.path)})
    try:
        service.wait_event("connecting", 60)
        time.sleep(3.0)                  # the bus is up, but no autopilot heartbeat comes
        assert not any("READY=1" in m for m in notify.messages)
        assert any("STATUS=waiting for the autopilot" in m for m in notify.messages)
        service.signal(signal.SIGTERM)
        assert service.wait(30) == 0
        time.sleep(0.2)
    finally:
        service.stop()
        targets.stop()
        notify.close()
    assert any("STOPPING=1" in m for m in notify.messages)
    assert not any("READY=1" in m for m in notify.messages)
    assert service.events("exit")[-1]["why"] == "signal"
