"""Benchmark suite of the SITL vehicle emulator (`sunpatrol bench --only emulator`).

Figures: free-running ticks/s and MAVLink frames/s of one emulator (telemetry at the default
rates to a real UDP socket), hence the highest speed-up it can sustain; inbound frames decoded
per second; and a real `sunpatrol vehicle` process at a fixed speed-up driven by a ground station
streaming setpoints, reporting how far its physics fell behind the shared clock.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autonomy.scenario import Scenario
from autonomy.scenario_load import load_scenario, scenario_to_dict
from sim_bridge.clock import SimClock
from sim_bridge.emulator import Emulator, EmulatorConfig
from sim_bridge.mavlink_codec import Decoder, GeoFrame, uses_fastcrc

REFERENCE = Path(__file__).resolve().parent.parent / "config" / "scenarios" / "reference.yaml"
MASK_VEL_YAW_RATE = 0b0000_0101_1100_0111
GCS_SYSID, GCS_COMPID = 255, 190


def _sink() -> socket.socket:
    """A real UDP receiver that drops what it gets (the kernel discards on a full buffer)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _free_running(scenario: Scenario, seconds_sim: float) -> tuple[float, float, float]:
    """(ticks, frames, sim s) per CPU second of the tick pipeline with default telemetry,
    flying: GUIDED, armed, in the air with a turning body-velocity target refreshed each tick."""
    sink = _sink()
    config = EmulatorConfig(uav_id=scenario.uavs[0].id, sysid=1, scenario=scenario,
                            mavlink_url=f"udpout:127.0.0.1:{sink.getsockname()[1]}")
    emu = Emulator(config, SimClock(0.0, 1.0))
    emu.open()
    emu.boot(0.0)
    gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)

    def send(msg) -> None:
        emu.receive(0, msg.pack(gcs))
        gcs.seq = (gcs.seq + 1) % 256

    send(mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0))
    send(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    send(mavlink.MAVLink_command_long_message(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 65.0))
    for _ in range(400):
        emu.tick()
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE, 0, 0, 0, 8.0, 0, 0, 0, 0, 0, 0,
        0.1)
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    n = int(round(seconds_sim / config.dt_s))
    frames0 = sum(e.frames_sent for e in emu.encoders)
    # CPU time of this (single-threaded) process: the figure does not depend on what else the
    # shared machine is running.
    began = time.process_time()
    for i in range(n):
        send(setpoint)
        if i % 10 == 0:
            send(hb)
        emu.tick()
    wall = time.process_time() - began
    frames = sum(e.frames_sent for e in emu.encoders) - frames0
    emu.close()
    sink.close()
    return n / wall, frames / wall, n * config.dt_s / wall


def _decode_rate(scenario: Scenario, n: int) -> float:
    gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
    frame = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE, 0, 0, 0, 8.0, 0, 0, 0, 0, 0, 0,
        0.1).pack(gcs)
    dec = Decoder(GeoFrame(scenario.origin), 1)
    began = time.process_time()
    for _ in range(n):
        dec.decode(frame)
    return n / (time.process_time() - began)


def _process_run(scenario_path: Path, speedup: float, wall_s: float) -> dict[str, float]:
    """A `sunpatrol vehicle` process at `speedup`, flown by a ground station in this process
    that streams 10 Hz (sim) velocity setpoints and 1 Hz heartbeats. Returns its stats."""
    gs = _sink()
    gs.settimeout(0.5)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "vehicle", "--id", "0", "--scenario",
         str(scenario_path), "--mavlink", f"udpout:127.0.0.1:{gs.getsockname()[1]}",
         "--speedup", str(speedup)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        data, peer = gs.recvfrom(4096)          # the first frame tells us where it listens
    except socket.timeout:
        for _ in range(40):
            try:
                data, peer = gs.recvfrom(4096)
                break
            except socket.timeout:
                continue
        else:
            proc.kill()
            raise RuntimeError("no telemetry from the vehicle process")
    gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)

    def send(msg) -> None:
        gs.sendto(msg.pack(gcs), peer)
        gcs.seq = (gcs.seq + 1) % 256

    received = [0]
    stop = threading.Event()

    def drain() -> None:
        gs.settimeout(0.05)
        while not stop.is_set():
            try:
                gs.recvfrom(4096)
                received[0] += 1
            except (socket.timeout, OSError):
                pass

    for command, p1, p2, p7 in ((176, 1, 4, 0), (400, 1, 0, 0), (22, 0, 0, 65.0)):
        send(mavlink.MAVLink_command_long_message(1, 1, command, 0, p1, p2, 0, 0, 0, 0, p7))
    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE, 0, 0, 0, 8.0, 0, 0, 0, 0, 0, 0,
        0.1)
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    period = 0.1 / speedup
    cpu0_s = _cpu_seconds(proc.pid)          # after start-up (imports, scenario, world)
    began = time.monotonic()
    k = 0
    while time.monotonic() - began < wall_s:
        send(setpoint)
        if k % 10 == 0:
            send(hb)
        k += 1
        time.sleep(max(0.0, began + k * period - time.monotonic()))
    stop.set()
    reader.join()
    elapsed = time.monotonic() - began
    cpu_s = _cpu_seconds(proc.pid) - cpu0_s
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    gs.close()
    m = re.search(r"sim ([\d.]+) s, (\d+) ticks, (\d+) frames out.*max lag ([\d.]+) s", err)
    if m is None:
        raise RuntimeError(f"vehicle stats line missing: {err.strip()[-300:]}")
    return {"sim_s": float(m.group(1)), "ticks": float(m.group(2)),
            "frames": float(m.group(3)), "max_lag_s": float(m.group(4)),
            "wall_s": elapsed, "received": float(received[0]), "sent": float(k),
            "cpu_s": cpu_s}


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(quick: bool) -> list[str]:
    scenario = load_scenario(REFERENCE)
    lines = [f"emulator: reference scenario, {len(scenario.buildings)} buildings, "
             f"physics dt 0.1 s, default telemetry rates; fastcrc in use: {uses_fastcrc()}"]
    sim_s = 200.0 if quick else 2000.0
    best = max((_free_running(scenario, sim_s) for _ in range(1 if quick else 3)),
               key=lambda r: r[0])
    ticks_s, frames_s, speed = best
    lines.append(f"  free-running tick pipeline (+ setpoint decode, telemetry to UDP), per CPU s: "
                 f"{ticks_s:,.0f} ticks, {frames_s:,.0f} frames out "
                 f"-> max speed-up {speed:,.0f}x per vehicle on a free core")
    lines.append(f"  inbound decode (SET_POSITION_TARGET_LOCAL_NED): "
                 f"{_decode_rate(scenario, 5000 if quick else 50000):,.0f} frames per CPU s")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "reference.yaml"
        path.write_text(yaml.safe_dump(scenario_to_dict(scenario), sort_keys=False))
        for speedup in ((100.0,) if quick else (100.0, 200.0, 500.0)):
            r = _process_run(path, speedup, 3.0 if quick else 10.0)
            achieved = r["sim_s"] / r["wall_s"]
            lines.append(
                f"  process at {speedup:.0f}x with 10 Hz setpoints: {r['ticks'] / r['wall_s']:,.0f}"
                f" ticks/s, {r['frames'] / r['wall_s']:,.0f} frames/s out, sim/wall "
                f"{achieved:,.0f}x, max lag behind the clock {r['max_lag_s']:.2f} sim s, "
                f"vehicle CPU {r['cpu_s'] / r['wall_s']:.0%} of a core "
                f"({achieved * r['wall_s'] / r['cpu_s']:,.0f} sim s per CPU s)")
    return lines
