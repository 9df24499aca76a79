"""Helpers for the SITL vehicle emulator tests: a small test city written to a real YAML file,
`sunpatrol vehicle` started as a separate process on free UDP ports, and a pymavlink ground
station that talks to it the way MAVProxy or the onboard service would."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml
from pymavlink import mavutil

from autonomy.scenario import (Area, Building, GeoOrigin, Pose, Scenario, SunSpec, SunState,
                               TargetSpec, UavSpec, Waypoint)
from autonomy.scenario_load import scenario_to_dict

SUN_ELEVATION_RAD = math.radians(45.0)
# UAV ids in the test city (MAVLink system id = UAV id + 1).
IN_SUN, IN_SHADOW, IN_BUILDING, EMPTY, LOW_ENERGY = 0, 1, 2, 3, 4
SMALL_BATTERY_J = 10.0 * 3600.0


def make_city() -> Scenario:
    """Sun from the south at 45 deg. 'tower' (120 m) shades the strip north of it at z = 65 m
    for (120 - 65) / tan 45 = 55 m (north to 555 m); 'low' (30 m) is a building a vehicle can
    fly into. Scenario files require sunlit starts (at z) outside buildings, so the tests fly
    there. EMPTY and LOW_ENERGY start sunlit at z but in the tower's longer shadow on the
    ground (north to 620 m), so their panels cannot recharge them while landed."""
    buildings = (
        Building("tower", ((400.0, 400.0), (500.0, 400.0), (500.0, 500.0), (400.0, 500.0)), 120.0),
        Building("low", ((780.0, 780.0), (820.0, 780.0), (820.0, 820.0), (780.0, 820.0)), 30.0),
    )
    uavs = (
        UavSpec(IN_SUN, Pose(100.0, 100.0, 0.0), battery_capacity_j=SMALL_BATTERY_J),
        UavSpec(IN_SHADOW, Pose(450.0, 580.0, -math.pi / 2), battery_capacity_j=SMALL_BATTERY_J),
        UavSpec(IN_BUILDING, Pose(760.0, 800.0, 0.0)),
        UavSpec(EMPTY, Pose(430.0, 600.0, 0.0), initial_energy_j=0.0),
        UavSpec(LOW_ENERGY, Pose(470.0, 600.0, 0.0), initial_energy_j=1500.0),
    )
    targets = (TargetSpec(0, (Waypoint(0.0, 600.0, 200.0),)),)
    sun = SunSpec(fixed=SunState(math.radians(180.0), SUN_ELEVATION_RAD))
    return Scenario("vehicle-test", GeoOrigin(40.7395, -73.9895, 10.0),
                    Area(0.0, 1000.0, 0.0, 1000.0), 65.0, 500.0, 1, sun, buildings, uavs, targets)


def write_city(path: Path) -> Path:
    path.write_text(yaml.safe_dump(scenario_to_dict(make_city()), sort_keys=False))
    return path


class GroundStation:
    """A pymavlink udpin endpoint on an ephemeral port; the emulator sends to it (udpout) and
    it answers to the address the telemetry came from. It sends its own HEARTBEAT (and the
    `streaming` setpoint, if any) every `heartbeat_every_s` of wall time, so the
    controller-heartbeat failsafe stays quiet unless a test stops it."""

    def __init__(self, sysid: int = 255, compid: int = 190, heartbeat_every_s: float = 0.02):
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=sysid,
                                               source_component=compid, dialect="ardupilotmega")
        self.port = self.conn.port.getsockname()[1]
        self.heartbeat_every_s = heartbeat_every_s
        self.heartbeats = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()
        self.target_system = 0
        self.statustexts: list[str] = []
        self.streaming = None          # a callable re-sent with each heartbeat (a setpoint)

    @property
    def mav(self):
        return self.conn.mav

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.conn.close()

    def _beat(self) -> None:
        # Its own thread, so a station that is not being read (another vehicle's turn in a
        # test) still looks alive to its vehicle. pymavlink's send is one sendto per frame.
        while not self._stop.wait(self.heartbeat_every_s):
            if self.heartbeats and self.target_system:
                self.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                        mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            streaming = self.streaming
            if streaming is not None:
                streaming()

    def drain(self) -> None:
        """Drop what is queued, so the next recv() sees fresh telemetry."""
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            if m.get_type() == "STATUSTEXT":
                self.statustexts.append(m.text)

    def recv(self, types=None, timeout_s: float = 5.0, condition=None):
        """The next message of `types` (name or list) passing `condition`, or None."""
        if isinstance(types, str):
            types = [types]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.01)
            if m is None:
                continue
            kind = m.get_type()
            if kind == "STATUSTEXT":
                self.statustexts.append(m.text)
            if types is not None and kind not in types:
                continue
            if condition is not None and not condition(m):
                continue
            return m
        return None

    def collect(self, duration_s: float, types=None) -> list:
        """Every message of `types` that arrives within `duration_s` of wall time."""
        out = []
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            m = self.recv(types, timeout_s=max(0.0, deadline - time.monotonic()))
            if m is not None:
                out.append(m)
        return out

    def wait_heartbeat(self, timeout_s: float = 20.0):
        hb = self.recv("HEARTBEAT", timeout_s=timeout_s,
                       condition=lambda m: m.get_srcComponent() == 1)
        assert hb is not None, "no HEARTBEAT from the emulator"
        self.target_system = hb.get_srcSystem()
        return hb

    def command(self, command: int, *params: float, timeout_s: float = 5.0):
        # A socket left unread overflows and would drop the reply: read it empty first.
        self.drain()
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.target_system, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout_s=timeout_s,
                         condition=lambda m: m.command == command)

    def command_int(self, command: int, *params: float, frame: int = 0, timeout_s: float = 5.0):
        self.drain()
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_int_send(self.target_system, 1, frame, command, 0, 0, p[0], p[1], p[2],
                                  p[3], int(p[4]), int(p[5]), p[6])
        return self.recv("COMMAND_ACK", timeout_s=timeout_s,
                         condition=lambda m: m.command == command)

    def set_mode(self, mode: int) -> int:
        ack = self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE,
                           mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        assert ack is not None
        return ack.result

    def wait_mode(self, mode: int, timeout_s: float = 10.0):
        return self.recv("HEARTBEAT", timeout_s=timeout_s,
                         condition=lambda m: m.get_srcComponent() == 1 and m.custom_mode == mode)

    def arm(self) -> int:
        ack = self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None
        return ack.result

    def set_param(self, name: str, value: float):
        self.drain()
        self.mav.param_set_send(self.target_system, 1, name.encode(), value,
                                mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        return self.recv("PARAM_VALUE", condition=lambda m: m.param_id == name)

    def takeoff(self, alt_m: float, timeout_s: float = 20.0):
        assert self.set_mode(GUIDED) == ACCEPTED
        assert self.arm() == ACCEPTED
        ack = self.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        assert ack is not None and ack.result == ACCEPTED
        pos = self.recv("GLOBAL_POSITION_INT", timeout_s=timeout_s,
                        condition=lambda m: m.relative_alt > (alt_m - 0.3) * 1000)
        assert pos is not None, "takeoff did not reach the altitude"
        return pos

    def position(self, timeout_s: float = 5.0):
        """The next LOCAL_POSITION_NED after everything already queued."""
        self.drain()
        m = self.recv("LOCAL_POSITION_NED", timeout_s=timeout_s)
        assert m is not None
        return m

    def velocity_body(self, forward_m_s: float, yaw_rate_rad_s_cw: float = 0.0) -> None:
        self.mav.set_position_target_local_ned_send(
            0, self.target_system, 1, mavutil.mavlink.MAV_FRAME_BODY_NED,
            MASK_VEL_YAW_RATE, 0, 0, 0, forward_m_s, 0, 0, 0, 0, 0, 0, yaw_rate_rad_s_cw)


GUIDED, LOITER, RTL, LAND, STABILIZE = 4, 5, 6, 9, 0
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
# type_mask: use velocity + yaw rate only (ignore position, accel, yaw).
MASK_VEL_YAW_RATE = 0b0000_0101_1100_0111
MASK_POSITION = 0b0000_1101_1111_1000      # position only (ignore vel, accel, yaw, yaw rate)


class Vehicle:
    """`sunpatrol vehicle` in its own process."""

    def __init__(self, scenario_path: Path, uav_id: int, gcs: GroundStation, speedup: float,
                 extra: tuple[str, ...] = (), second: GroundStation | None = None):
        cmd = [sys.executable, "-m", "fleet.cli", "vehicle", "--id", str(uav_id),
               "--scenario", str(scenario_path), "--mavlink", f"udpout:127.0.0.1:{gcs.port}",
               "--speedup", str(speedup), *extra]
        if second is not None:
            cmd += ["--gcs", f"udpout:127.0.0.1:{second.port}"]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env)
        self.stderr = ""

    def stop(self, timeout_s: float = 10.0) -> str:
        """SIGTERM, wait, return stderr (the stats line)."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            _, self.stderr = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, self.stderr = self.proc.communicate()
        return self.stderr
