"""ArduCopter modes and the MAVLink mission protocol of `sunpatrol vehicle`, at the protocol
level: a pymavlink ground station over real UDP against the vehicle in its own process.
Results are ArduPilot's (MissionItemProtocol.cpp, GCS_Common.cpp, ArduCopter/mode*.cpp; see
docs/emulator.md)."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from sim_bridge.mavlink_codec import GeoFrame
from vehicle_helpers import (
    ACCEPTED, DENIED, GUIDED, IN_SUN, LOITER, GroundStation, Vehicle, make_city, write_city,
)

ML = mavutil.mavlink
SPEEDUP = 10.0
AUTO, ALT_HOLD, POSHOLD, BRAKE, SMART_RTL, ACRO = 3, 2, 16, 17, 21, 1
FAILED = ML.MAV_RESULT_FAILED
GEO = GeoFrame(make_city().origin)
REL = ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
START_E, START_N = 100.0, 100.0          # UAV IN_SUN's start (= home)


@pytest.fixture(scope="module")
def city_file(tmp_path_factory):
    return write_city(tmp_path_factory.mktemp("city") / "city.yaml")


@pytest.fixture
def vehicle(city_file):
    gs = GroundStation()
    v = Vehicle(city_file, IN_SUN, gs, SPEEDUP)
    gs.wait_heartbeat()
    yield gs, v
    stats = v.stop()
    gs.close()
    assert "Traceback" not in stats, stats


def item(seq, command, east=0.0, north=0.0, up=0.0, frame=REL, p1=0.0, p2=0.0):
    """A MISSION_ITEM_INT tuple; east = north = 0 means lat = lon = 0 ("here")."""
    if east or north:
        lat, lon = GEO.to_latlon(east, north)
        x, y = int(round(lat * 1e7)), int(round(lon * 1e7))
    else:
        x = y = 0
    return (seq, frame, command, 0, 1, p1, p2, 0.0, 0.0, x, y, up)


def send_item(gs, it, mission_type=0):
    gs.mav.mission_item_int_send(gs.target_system, 1, *it, mission_type)


def ack(gs, timeout_s=5.0):
    return gs.recv("MISSION_ACK", timeout_s=timeout_s)


def upload(gs, items) -> int:
    """The whole upload handshake; returns the final MISSION_ACK type."""
    gs.drain()
    gs.mav.mission_count_send(gs.target_system, 1, len(items), 0)
    while True:
        m = gs.recv(["MISSION_REQUEST_INT", "MISSION_ACK"])
        assert m is not None, "no MISSION_REQUEST_INT / MISSION_ACK"
        if m.get_type() == "MISSION_ACK":
            return m.type
        send_item(gs, items[m.seq])


def download(gs) -> list:
    gs.drain()
    gs.mav.mission_request_list_send(gs.target_system, 1, 0)
    count = gs.recv("MISSION_COUNT")
    assert count is not None
    out = []
    for seq in range(count.count):
        gs.mav.mission_request_int_send(gs.target_system, 1, seq, 0)
        m = gs.recv("MISSION_ITEM_INT", condition=lambda m, s=seq: m.seq == s)
        assert m is not None, f"no item {seq}"
        out.append(m)
    gs.mav.mission_ack_send(gs.target_system, 1, 0, 0)
    return out


def test_hold_modes_hold_and_refusals_are_arducopters(vehicle):
    gs, _ = vehicle
    # On the ground, disarmed: no mission for AUTO, no return path for SMART_RTL, no ACRO.
    assert gs.set_mode(AUTO) == FAILED
    assert gs.recv("STATUSTEXT", condition=lambda m: "Mode change to AUTO failed" in m.text)
    assert gs.set_mode(SMART_RTL) == FAILED
    assert gs.recv("STATUSTEXT",
                   condition=lambda m: m.text == "Mode change to SMART_RTL failed: init failed")
    assert gs.set_mode(ACRO) == FAILED
    assert gs.recv("STATUSTEXT", condition=lambda m: m.text == "No such mode 1")
    assert gs.set_mode(BRAKE) == ACCEPTED
    assert gs.arm() == DENIED                          # BRAKE is not armable
    gs.takeoff(10.0)
    gs.velocity_body(5.0)                              # moving when the hold mode comes
    for mode in (BRAKE, POSHOLD, ALT_HOLD, LOITER):
        assert gs.set_mode(mode) == ACCEPTED
        assert gs.wait_mode(mode) is not None
        gs.velocity_body(5.0)                          # ignored outside GUIDED
        a = gs.position()
        gs.collect(0.5)
        b = gs.position()
        assert math.hypot(b.x - a.x, b.y - a.y) < 0.05 and abs(b.z + 10.0) < 0.3, mode
    assert gs.set_mode(GUIDED) == ACCEPTED             # and back to GUIDED


def test_mission_upload_download_fly_in_auto_and_land(vehicle):
    gs, v = vehicle
    items = [item(0, ML.MAV_CMD_NAV_WAYPOINT, frame=ML.MAV_FRAME_GLOBAL_INT),   # home slot
             item(1, ML.MAV_CMD_NAV_TAKEOFF, up=12.0),
             item(2, ML.MAV_CMD_DO_CHANGE_SPEED, frame=ML.MAV_FRAME_MISSION, p2=8.0),
             item(3, ML.MAV_CMD_NAV_WAYPOINT, START_E + 30.0, START_N, 12.0),
             item(4, ML.MAV_CMD_NAV_WAYPOINT, START_E + 30.0, START_N + 30.0, 15.0, p1=1.0),
             item(5, ML.MAV_CMD_NAV_LAND)]
    assert upload(gs, items) == ML.MAV_MISSION_ACCEPTED
    got = download(gs)
    assert len(got) == len(items)
    home_lat, home_lon = GEO.to_latlon(START_E, START_N)
    assert got[0].command == ML.MAV_CMD_NAV_WAYPOINT                    # item 0 is home
    assert abs(got[0].x - home_lat * 1e7) <= 1 and abs(got[0].y - home_lon * 1e7) <= 1
    for sent, back in zip(items[1:], got[1:]):
        assert (back.command, back.frame, back.x, back.y) == (sent[2], sent[1], sent[9], sent[10])
        assert back.z == pytest.approx(sent[11]) and back.param2 == pytest.approx(sent[6])
    cur = gs.recv("MISSION_CURRENT")
    assert cur.total == len(items) - 1
    # MISSION_SET_CURRENT is answered by a MISSION_CURRENT with that seq; a bad one is silent.
    gs.mav.mission_set_current_send(gs.target_system, 1, 3)
    assert gs.recv("MISSION_CURRENT", condition=lambda m: m.seq == 3) is not None
    gs.mav.mission_set_current_send(gs.target_system, 1, 1)
    assert gs.recv("MISSION_CURRENT", condition=lambda m: m.seq == 1) is not None
    gs.mav.mission_set_current_send(gs.target_system, 1, 99)
    assert gs.recv("MISSION_CURRENT", timeout_s=1.0,
                   condition=lambda m: m.seq == 99) is None
    # Armed on the ground, AUTO starts with the takeoff item (ModeAuto::init).
    assert gs.set_mode(GUIDED) == ACCEPTED and gs.arm() == ACCEPTED
    gs.drain()
    assert gs.set_mode(AUTO) == ACCEPTED
    reached, top = [], 0.0
    for m in gs.collect(12.0, ["MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT", "HEARTBEAT"]):
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif m.get_type() == "GLOBAL_POSITION_INT":
            top = max(top, m.relative_alt / 1000.0)
        elif m.get_srcComponent() == 1 and reached[-1:] == [5]:
            assert m.custom_mode == AUTO and not m.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED
            break
    assert reached == [1, 3, 4, 5], reached            # nav items only, in order
    assert 14.5 < top < 15.5
    pos = gs.position()
    assert math.hypot(pos.y - (START_E + 30.0), pos.x - (START_N + 30.0)) < 2.5
    assert abs(pos.z) < 0.1                            # landed at the last waypoint
    cur = gs.recv("MISSION_CURRENT")
    assert cur.mission_state == ML.MISSION_STATE_COMPLETE and cur.mission_mode == 1
    # Cleared (not running: disarmed), only home is left.
    gs.mav.mission_clear_all_send(gs.target_system, 1, 0)
    assert ack(gs).type == ML.MAV_MISSION_ACCEPTED
    assert len(download(gs)) == 1


@pytest.mark.slow
def test_bad_mission_input_is_answered_and_counted(vehicle):
    gs, v = vehicle
    wp = item(1, ML.MAV_CMD_NAV_WAYPOINT, START_E + 10.0, START_N, 10.0)
    home = item(0, ML.MAV_CMD_NAV_WAYPOINT)
    # An item with no upload going on.
    send_item(gs, wp)
    assert ack(gs).type == ML.MAV_MISSION_ERROR
    # A count over the storage: NO_SPACE, with ArduPilot's text.
    gs.mav.mission_count_send(gs.target_system, 1, 5000, 0)
    assert ack(gs).type == ML.MAV_MISSION_NO_SPACE
    assert gs.recv("STATUSTEXT", condition=lambda m: "items are supported" in m.text)
    # Out of sequence: INVALID_SEQUENCE and the upload goes on; a second uploader is DENIED.
    gs.drain()
    gs.mav.mission_count_send(gs.target_system, 1, 2, 0)
    assert gs.recv("MISSION_REQUEST_INT", condition=lambda m: m.seq == 0) is not None
    send_item(gs, wp)
    assert ack(gs).type == ML.MAV_MISSION_INVALID_SEQUENCE
    intruder = ML.MAVLink(gs.conn, srcSystem=250, srcComponent=190)   # same socket, other id
    intruder.mission_count_send(gs.target_system, 1, 1, 0)
    assert ack(gs).type == ML.MAV_MISSION_DENIED
    send_item(gs, home)
    assert gs.recv("MISSION_REQUEST_INT", condition=lambda m: m.seq == 1) is not None
    # An item that cannot be stored ends the upload with its reason.
    send_item(gs, item(1, ML.MAV_CMD_NAV_LOITER_TIME, START_E, START_N, 10.0))
    assert ack(gs).type == ML.MAV_MISSION_UNSUPPORTED
    assert upload(gs, [home, item(1, ML.MAV_CMD_NAV_WAYPOINT, 10.0, 10.0, 10.0,
                                  frame=ML.MAV_FRAME_LOCAL_NED)]) \
        == ML.MAV_MISSION_UNSUPPORTED_FRAME
    assert upload(gs, [home, item(1, ML.MAV_CMD_NAV_WAYPOINT, START_E, START_N, 5000.0)]) \
        == ML.MAV_MISSION_INVALID_PARAM7
    # Silence mid-upload: the request is repeated every second, then the upload is cancelled
    # after 8 s (wall time, as ArduPilot's timeout).
    gs.drain()
    gs.mav.mission_count_send(gs.target_system, 1, 3, 0)
    requests = gs.collect(9.5, ["MISSION_REQUEST_INT", "MISSION_ACK"])
    kinds = [m.get_type() for m in requests]
    assert kinds.count("MISSION_REQUEST_INT") >= 5 and kinds[-1] == "MISSION_ACK", kinds
    assert requests[-1].type == ML.MAV_MISSION_OPERATION_CANCELLED
    assert "Mission upload timeout" in gs.statustexts
    # Fence and rally: none stored, no room; unknown mission types are UNSUPPORTED.
    for kind in (ML.MAV_MISSION_TYPE_FENCE, ML.MAV_MISSION_TYPE_RALLY):
        gs.mav.mission_request_list_send(gs.target_system, 1, kind)
        count = gs.recv("MISSION_COUNT")
        assert (count.count, count.mission_type) == (0, kind)
        gs.mav.mission_count_send(gs.target_system, 1, 3, kind)
        assert ack(gs).type == ML.MAV_MISSION_NO_SPACE
        gs.mav.mission_clear_all_send(gs.target_system, 1, kind)
        assert ack(gs).type == ML.MAV_MISSION_ACCEPTED
    gs.mav.mission_request_list_send(gs.target_system, 1, 7)
    assert ack(gs).type == ML.MAV_MISSION_UNSUPPORTED
    # Still alive and flying a good upload.
    assert upload(gs, [home, wp]) == ML.MAV_MISSION_ACCEPTED
    assert gs.wait_heartbeat() is not None
