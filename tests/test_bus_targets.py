"""The ground-target emulator (`sunpatrol targets`) as a real process on the fleet bus."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from autonomy.scenario import TargetSpec, Waypoint
from autonomy.scenario_load import load_scenario
from autonomy.trajectory import Trajectory
from busnet import REPO, SITL_CONFIG, endpoint, fleet_name, free_port, wait_for
from fleet.bus import BusConfig, FleetBus, ObserverRole
from fleet.codec import MAX_TRAJECTORY_POINTS
from sim_bridge.targets import target_state_at

SCENARIO = REPO / "config" / "scenarios" / "reference.yaml"


def test_predicted_path_is_the_known_trajectory_over_the_horizon():
    spec = TargetSpec(1, (Waypoint(0.0, 0.0, 0.0), Waypoint(10.0, 100.0, 0.0),
                          Waypoint(30.0, 100.0, 40.0)))
    traj = Trajectory.from_spec(spec)
    state = target_state_at(traj, 5.0, 20.0)
    assert (state.east_m, state.north_m) == (50.0, 0.0)
    assert (state.vel_east_m_s, state.vel_north_m_s) == (10.0, 0.0)
    assert [p.t_s for p in state.trajectory] == [5.0, 10.0, 25.0]
    for p in state.trajectory:
        assert (p.east_m, p.north_m) == traj.position(p.t_s)
    late = target_state_at(traj, 40.0, 20.0)   # after the last waypoint it stays put
    assert [(p.east_m, p.north_m) for p in late.trajectory] == [(100.0, 40.0)] * 2


def test_a_busy_window_is_cut_to_the_payload_limit():
    n = MAX_TRAJECTORY_POINTS * 2
    spec = TargetSpec(2, tuple(Waypoint(float(k), float(k), 0.0) for k in range(n)))
    state = target_state_at(Trajectory.from_spec(spec), 0.5, float(n))
    assert len(state.trajectory) <= MAX_TRAJECTORY_POINTS
    times = np.array([p.t_s for p in state.trajectory])
    assert np.all(np.diff(times) > 0)


def test_targets_cli_publishes_every_target_on_the_shared_clock():
    scenario = load_scenario(SCENARIO)
    fleet, port = fleet_name(), free_port()
    epoch, speedup = time.time() - 20.0, 4.0
    now = lambda: (time.time() - epoch) * speedup  # noqa: E731
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, ObserverRole(), now_s=now) as bus:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "targets", "--scenario", str(SCENARIO),
             "--zenoh-config", str(SITL_CONFIG), "--fleet", fleet, "--listen",
             "tcp/127.0.0.1:0", "--connect", endpoint(port), "--speedup", str(speedup),
             "--epoch", repr(epoch), "--rate", "4"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            ids = {t.id for t in scenario.targets}
            wait_for(lambda: set(bus.target_states()) == ids, 10.0)
            first = bus.target_states()
            wait_for(lambda: all(bus.target_states()[i].t_s > first[i].t_s for i in ids), 5.0)
            for spec in scenario.targets:
                state = bus.target_states()[spec.id]
                traj = Trajectory.from_spec(spec)
                assert abs(state.t_s - now()) < 2.0      # on the run's clock, sped up
                assert (state.east_m, state.north_m) == pytest.approx(traj.position(state.t_s))
                assert state.trajectory[0].t_s == state.t_s
                assert state.trajectory[-1].t_s == pytest.approx(
                    state.t_s + scenario.planner.horizon_s)
                for p in state.trajectory:
                    assert (p.east_m, p.north_m) == pytest.approx(traj.position(p.t_s))
            assert sum(bus.rejections().values()) == 0
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=10)
            assert proc.returncode == 0, err
            assert "published" in out
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


@pytest.mark.parametrize("extra, message", [
    (["--speedup", "0"], "--speedup"),
    (["--rate", "nan"], "--rate"),
    (["--fleet", "a/b"], "--fleet"),
    (["--zenoh-config", "/nonexistent.json5"], "file not found"),
])
def test_targets_cli_bad_arguments_are_one_line_exit_2(extra, message):
    args = ["--scenario", str(SCENARIO), "--zenoh-config", str(SITL_CONFIG)] + extra
    proc = subprocess.run([sys.executable, "-m", "fleet.cli", "targets", *args],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
