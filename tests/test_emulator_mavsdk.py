"""MAVSDK's standard flows against `sunpatrol vehicle` (ArduPilot personality), start to finish,
as MAVSDK's own examples run them: telemetry, action (arm, takeoff, hold, RTL, land), offboard
(start, velocity, stop), mission (upload, start, progress, download).

MAVSDK >= 4 is the native binding (libcmavsdk in the wheel, in-process: no mavsdk_server and
no network). Its Mission plugin cannot download from ArduPilot (it refuses item 0, home, in
frame GLOBAL: MAVSDK issues #2029 and #2735 against ArduPilot SITL, where the maintainers
point at MissionRaw), so the mission flow is MissionRaw's, as MAVSDK advises for ArduPilot."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

import pytest

mavsdk = pytest.importorskip("mavsdk", minversion="4")

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem as RawItem, MissionRaw  # noqa: E402
from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

from vehicle_helpers import IN_SUN, write_city  # noqa: E402

SPEEDUP = 5.0
NAN = float("nan")


def wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@pytest.fixture
def drone(tmp_path):
    city = write_city(tmp_path / "city.yaml")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "vehicle", "--id", str(IN_SUN), "--scenario",
         str(city), "--mavlink", f"udpout:127.0.0.1:{port}", "--speedup", str(SPEEDUP)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield system
    finally:
        sdk.destroy()
        vehicle.terminate()
        _, stderr = vehicle.communicate(timeout=10)
        assert "Traceback" not in stderr, stderr


@pytest.mark.slow
def test_mavsdk_action_offboard_mission_and_telemetry(drone):
    t0 = time.monotonic()
    action, telemetry, offboard = Action(drone), Telemetry(drone), Offboard(drone)
    mission_raw = MissionRaw(drone)
    # Telemetry.
    wait(lambda: math.isfinite(telemetry.position().latitude_deg)
         and telemetry.position().latitude_deg != 0.0, 10.0, "a position")
    home = telemetry.position()
    wait(lambda: not math.isnan(telemetry.battery().remaining_percent), 10.0, "a battery")
    assert telemetry.battery().remaining_percent == pytest.approx(100.0, abs=1.0)

    # Action: arm, takeoff, hold.
    action.set_takeoff_altitude(10.0)
    action.arm()
    action.takeoff()
    wait(lambda: telemetry.position().relative_altitude_m > 9.5, 15.0, "takeoff")
    action.hold()                                   # an ArduCopter hold mode, not DENIED
    # Offboard: start, a forward velocity, stop (back to a hold).
    offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
    offboard.start()
    offboard.set_velocity_body(VelocityBodyYawspeed(4.0, 0.0, 0.0, 0.0))
    p0 = telemetry.position()
    time.sleep(1.0)
    p1 = telemetry.position()
    moved_deg = math.hypot(p1.latitude_deg - p0.latitude_deg,
                           p1.longitude_deg - p0.longitude_deg)
    assert moved_deg > 5e-5                         # ~ >5 m in 5 sim s at 4 m/s
    offboard.stop()
    # Mission, as MAVSDK does it for ArduPilot (MissionRaw, item 0 = home): upload, start,
    # progress to the end, download. (The Mission plugin numbers its first waypoint 0, which
    # ArduPilot keeps as home: that waypoint would be skipped, on a real ArduCopter too.)
    lat, lon = p1.latitude_deg, p1.longitude_deg
    wp1 = (round((lat + 0.0002) * 1e7), round(lon * 1e7))
    wp2 = (round((lat + 0.0002) * 1e7), round((lon + 0.0002) * 1e7))
    rel = 6                                          # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [RawItem(0, 0, 16, 0, 1, 0, 0, 0, NAN, round(home.latitude_deg * 1e7),
                     round(home.longitude_deg * 1e7), 0.0, 0),
             RawItem(1, rel, 16, 1, 1, 0, 0, 0, NAN, *wp1, 12.0, 0),          # current
             RawItem(2, 2, 178, 0, 1, 1, 5.0, -1, 0, 0, 0, 0.0, 0),       # DO_CHANGE_SPEED
             RawItem(3, rel, 16, 0, 1, 1.0, 0, 0, NAN, *wp2, 12.0, 0)]
    mission_raw.upload_mission(items)
    progress = []
    mission_raw.subscribe_mission_progress(
        lambda p, _ud: progress.append((p.current, p.total)))
    mission_raw.start_mission()
    wait(mission_raw.is_mission_finished, 25.0, "the end of the mission")
    # MissionRaw's progress counts every item, home included.
    assert progress and progress[0] == (1, 4), progress
    back = mission_raw.download_mission()
    assert [(i.command, i.x, i.y) for i in back[1:]] == [(i.command, i.x, i.y)
                                                         for i in items[1:]]
    assert back[3].z == pytest.approx(12.0)
    here = telemetry.position()
    assert math.hypot(here.latitude_deg - (lat + 0.0002),
                      here.longitude_deg - (lon + 0.0002)) < 3e-5
    # Action: RTL, then land (before it is home), disarmed on the ground.
    action.return_to_launch()
    time.sleep(0.5)
    action.land()
    wait(lambda: not telemetry.armed(), 20.0, "landing and disarming")
    assert telemetry.position().relative_altitude_m < 0.1
    assert math.hypot(here.latitude_deg - home.latitude_deg,
                      here.longitude_deg - home.longitude_deg) > 1e-4   # landed away from home
    assert time.monotonic() - t0 < 60.0
