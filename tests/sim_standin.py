"""A stand-in onboard service for the launcher tests (not the product): the `sunpatrol onboard`
command line, a pymavlink link to its vehicle (GUIDED, arm, take off, then fly a fixed circle
with body-velocity setpoints) and a UAV role on the fleet bus (state every sim second).

Modes (the launcher's failure paths): SUNPATROL_STANDIN=crash exits 3 at sim t = 20 s;
SUNPATROL_STANDIN=stubborn ignores SIGTERM (the launcher must SIGKILL it) and starts a child
of its own that ignores SIGTERM too (the launcher must not leave it behind).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml
from pymavlink import mavutil

from fleet.bus import BusConfig, FleetBus, UavRole
from fleet.schema import UavMode, UavState

GUIDED = 4
MASK_VEL_YAW_RATE = 0b0000_0101_1100_0111


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--config", required=True)
    p.add_argument("--uav-id", type=int, required=True)
    p.add_argument("--mavlink", required=True)
    p.add_argument("--epoch", type=float, required=True)
    p.add_argument("--speedup", type=float, required=True)
    a = p.parse_args()
    mode = os.environ.get("SUNPATROL_STANDIN", "")
    cfg_path = Path(a.config)
    cfg = yaml.safe_load(cfg_path.read_text())
    scenario = yaml.safe_load((cfg_path.parent / cfg["scenario"]).read_text())
    altitude = float(scenario["altitude_m"])
    now = lambda: (time.time() - a.epoch) * a.speedup  # noqa: E731
    stop = threading.Event()
    if mode == "stubborn":
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        subprocess.Popen([sys.executable, "-c",
                          "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                          "time.sleep(3600)"])
    else:
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conn = mavutil.mavlink_connection(a.mavlink, source_system=a.uav_id + 1,
                                      source_component=191, dialect="ardupilotmega")
    bus = BusConfig(cfg_path.parent / cfg["zenoh"]["config"], fleet=cfg["zenoh"]["fleet"])
    with FleetBus(bus, UavRole(a.uav_id), now_s=now) as fleet:
        sysid = None
        while sysid is None and not stop.is_set():
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                    mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and m.get_srcComponent() == 1:
                sysid = m.get_srcSystem()
        while now() < 0.0 and not stop.is_set():
            time.sleep(0.01)
        step = 0
        phase = "mode"
        pos = (0.0, 0.0, 0.0)
        next_beat = 0.0
        while not stop.is_set():
            t = now()
            if mode == "crash" and t > 20.0:
                return 3
            while True:
                m = conn.recv_match(blocking=False)
                if m is None:
                    break
                if m.get_type() == "LOCAL_POSITION_NED":
                    pos = (m.y, m.x, -m.z)
            if t >= next_beat:
                next_beat = t + 1.0
                conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                        mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                fleet.publish_state(UavState(a.uav_id, t, pos[0], pos[1], pos[2], 0.0, 5.0,
                                             1000.0, 90.0, UavMode.MISSION, True))
                if phase == "mode":
                    conn.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               GUIDED, 0, 0, 0, 0, 0)
                    conn.mav.command_long_send(sysid, 1,
                                               mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1, 0, 0, 0, 0, 0, 0)
                    conn.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0,
                                               0, 0, 0, 0, 0, 0, altitude)
                    if pos[2] > 1.0:
                        phase = "climb"
                if phase == "climb" and pos[2] > altitude - 0.5:
                    phase = "circle"
            if phase == "circle":
                conn.mav.set_position_target_local_ned_send(
                    0, sysid, 1, mavutil.mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                    0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, -0.1)
            step += 1
            time.sleep(max(0.001, 0.1 / a.speedup))
    return 0


if __name__ == "__main__":
    sys.exit(main())
