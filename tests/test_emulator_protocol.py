"""`sunpatrol vehicle` as a separate process, driven over real UDP (and TCP) by a pymavlink
ground station, as the onboard service or MAVProxy would drive it."""

from __future__ import annotations

import math
import re
import random
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil

from autonomy.energy import PowerModel, SolarPanel
from autonomy.vehicle import move
from vehicle_helpers import (
    ACCEPTED, DENIED, EMPTY, GUIDED, IN_BUILDING, IN_SHADOW, IN_SUN, LAND, LOITER, LOW_ENERGY,
    MASK_POSITION, MASK_VEL_YAW_RATE, RTL, SMALL_BATTERY_J, SUN_ELEVATION_RAD,
    TEMPORARILY_REJECTED, UNSUPPORTED, GroundStation, Vehicle, write_city,
)

ML = mavutil.mavlink
SPEEDUP = 10.0


@pytest.fixture(scope="module")
def city_file(tmp_path_factory):
    return write_city(tmp_path_factory.mktemp("city") / "city.yaml")


@pytest.fixture(scope="module")
def flight(city_file, tmp_path_factory):
    """One vehicle (UAV IN_SUN) shared by the tests that fly it in sequence, with a second
    ground-station link and a tlog."""
    tlog = tmp_path_factory.mktemp("tlog") / "flight.tlog"
    gs, gcs2 = GroundStation(), GroundStation(sysid=254)
    vehicle = Vehicle(city_file, IN_SUN, gs, SPEEDUP, ("--tlog", str(tlog)), second=gcs2)
    gs.wait_heartbeat()
    yield gs, gcs2, vehicle, tlog
    vehicle.stop()
    gs.close()
    gcs2.close()


def samples(gs: GroundStation, wall_s: float) -> list[tuple[float, float, float, float]]:
    """(t_s, east, north, heading ccw from east) from LOCAL_POSITION_NED + ATTITUDE pairs."""
    pos, att = {}, {}
    for m in gs.collect(wall_s, ["LOCAL_POSITION_NED", "ATTITUDE"]):
        (pos if m.get_type() == "LOCAL_POSITION_NED" else att)[m.time_boot_ms] = m
    out = []
    for t_ms in sorted(set(pos) & set(att)):
        p, a = pos[t_ms], att[t_ms]
        out.append((t_ms / 1000.0, p.y, p.x, math.pi / 2 - a.yaw))
    return out


def test_discovered_by_heartbeat_as_an_arducopter(flight):
    gs, _, _, _ = flight
    hb = gs.wait_heartbeat()
    assert hb.get_srcSystem() == IN_SUN + 1 and hb.get_srcComponent() == 1
    assert hb.type == ML.MAV_TYPE_QUADROTOR and hb.autopilot == ML.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == 0 and not hb.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == ML.MAV_STATE_STANDBY
    ext = gs.recv("EXTENDED_SYS_STATE")
    assert ext.landed_state == ML.MAV_LANDED_STATE_ON_GROUND
    # HEARTBEAT at 1 Hz of sim time: count them between SYSTEM_TIMEs (also 1 Hz, same tick).
    times, beats = [], 0
    for m in gs.collect(1.5, ["HEARTBEAT", "SYSTEM_TIME"]):
        if m.get_type() == "SYSTEM_TIME":
            times.append(m.time_boot_ms)
        elif times and m.get_srcComponent() == 1:
            beats += 1
    assert len(times) >= 3
    span_s = (times[-1] - times[0]) / 1000.0
    assert abs(beats - span_s) <= 1.0


def test_guided_arm_takeoff(flight):
    gs, _, _, _ = flight
    ack = gs.command(ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20.0)
    assert ack.result == TEMPORARILY_REJECTED            # not armed, not GUIDED
    pos = gs.takeoff(20.0)
    hb = gs.wait_mode(GUIDED)
    assert hb.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == ML.MAV_STATE_ACTIVE
    assert abs(pos.relative_alt / 1000.0 - 20.0) < 0.5
    ext = gs.recv("EXTENDED_SYS_STATE", condition=lambda m: m.landed_state ==
                  ML.MAV_LANDED_STATE_IN_AIR)
    assert ext is not None


def test_velocity_setpoints_follow_the_unicycle_prediction(flight):
    gs, _, _, _ = flight
    # A starved test thread must not look like a lost companion here (the next test checks it).
    assert gs.set_param("GUID_TIMEOUT", 20.0).param_value == pytest.approx(20.0)
    omega = 0.2
    gs.streaming = lambda: gs.velocity_body(6.0, -omega)     # MAVLink yaw rate is clockwise
    gs.collect(0.3)                                          # let the target take over
    track = samples(gs, 1.5)
    assert len(track) >= 10
    t0, e0, n0, h0 = track[0]
    for t, e, n, h in track[1:]:
        pe, pn, ph = move(e0, n0, h0, 6.0, omega, t - t0)
        assert math.hypot(pe - e, pn - n) < 0.05, (t - t0, pe, pn, e, n)
        assert abs(math.remainder(ph - h, 2 * math.pi)) < 1e-3


def test_guided_timeout_stops_and_holds(flight):
    gs, _, _, _ = flight
    assert gs.set_param("GUID_TIMEOUT", 3.0).param_value == pytest.approx(3.0)
    gs.drain()
    last = gs.recv("LOCAL_POSITION_NED")      # the vehicle's time while setpoints still flow
    gs.streaming = None
    moving = math.hypot(last.vx, last.vy)
    assert moving > 5.0
    text = gs.recv("STATUSTEXT", timeout_s=5.0, condition=lambda m: "Guided timeout" in m.text)
    assert text is not None
    stopped = gs.recv("LOCAL_POSITION_NED", condition=lambda m: m.vx == 0 and m.vy == 0)
    # Stopped 3 s (GUID_TIMEOUT) of sim time after the last setpoint, which went out at most
    # a heartbeat period (0.2 sim s) after `last`; allow a tick or two of delivery.
    assert 2.9 <= (stopped.time_boot_ms - last.time_boot_ms) / 1000.0 <= 3.8
    a, b = gs.position(), gs.collect(0.5, "LOCAL_POSITION_NED")[-1]
    assert (a.x, a.y) == pytest.approx((b.x, b.y), abs=1e-3)


def test_position_setpoint_is_reached(flight):
    gs, _, _, _ = flight
    here = gs.position()
    goal_e, goal_n = here.y - 50.0, here.x + 40.0             # behind and to the left
    gs.mav.set_position_target_local_ned_send(0, gs.target_system, 1, ML.MAV_FRAME_LOCAL_NED,
                                              MASK_POSITION, goal_n, goal_e, -25.0,
                                              0, 0, 0, 0, 0, 0, 0, 0)
    reached = gs.recv("LOCAL_POSITION_NED", timeout_s=15.0,
                      condition=lambda m: math.hypot(m.y - goal_e, m.x - goal_n) < 2.0
                      and abs(m.z + 25.0) < 0.5)
    assert reached is not None
    later = gs.collect(0.5, "LOCAL_POSITION_NED")[-1]
    assert math.hypot(later.vx, later.vy) == 0.0


def test_global_int_setpoint_is_reached(flight):
    gs, _, _, _ = flight
    gpi = gs.recv("GLOBAL_POSITION_INT")
    lat, lon = gpi.lat + 2000, gpi.lon - 1000                 # ~22 m north, ~8 m west
    gs.mav.set_position_target_global_int_send(0, gs.target_system, 1,
                                               ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                               MASK_POSITION, lat, lon, 25.0,
                                               0, 0, 0, 0, 0, 0, 0, 0)
    reached = gs.recv("GLOBAL_POSITION_INT", timeout_s=15.0,
                      condition=lambda m: abs(m.lat - lat) < 200 and abs(m.lon - lon) < 250)
    assert reached is not None


def test_setpoints_outside_guided_are_ignored(flight):
    gs, _, _, _ = flight
    assert gs.set_mode(LOITER) == ACCEPTED
    gs.wait_mode(LOITER)
    a = gs.position()
    gs.streaming = lambda: gs.velocity_body(8.0, 0.0)
    b = gs.collect(1.0, "LOCAL_POSITION_NED")[-1]
    gs.streaming = None
    assert math.hypot(a.x - b.x, a.y - b.y) < 0.01
    assert gs.set_mode(GUIDED) == ACCEPTED


def test_request_message_and_message_interval(flight):
    gs, _, _, _ = flight
    ack = gs.command(ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACCEPTED
    ver = gs.recv("AUTOPILOT_VERSION")
    assert ver.capabilities & ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & ML.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert gs.command(ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == ACCEPTED
    assert gs.recv("AUTOPILOT_VERSION") is not None
    assert gs.command(ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_HOME_POSITION).result \
        == ACCEPTED
    home = gs.recv("HOME_POSITION")
    assert (home.x, home.y, home.z) == pytest.approx((100.0, 100.0, 0.0))
    # Off: no ATTITUDE for 10 s of sim time.
    assert gs.command(ML.MAV_CMD_SET_MESSAGE_INTERVAL, ML.MAVLINK_MSG_ID_ATTITUDE, -1).result \
        == ACCEPTED
    gs.collect(0.1)
    assert gs.collect(1.0, "ATTITUDE") == []
    # 10 Hz of sim time instead of the default 4 Hz.
    assert gs.command(ML.MAV_CMD_SET_MESSAGE_INTERVAL, ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                      100_000).result == ACCEPTED
    gs.collect(0.1)
    times = [m.time_boot_ms for m in gs.collect(1.0, "GLOBAL_POSITION_INT")]
    gaps = {b - a for a, b in zip(times, times[1:])}
    assert gaps == {100}
    assert gs.command(ML.MAV_CMD_GET_MESSAGE_INTERVAL,
                      ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT).result == ACCEPTED
    assert gs.recv("MESSAGE_INTERVAL").interval_us == 100_000
    # Default again.
    assert gs.command(ML.MAV_CMD_SET_MESSAGE_INTERVAL, ML.MAVLINK_MSG_ID_ATTITUDE, 0).result \
        == ACCEPTED
    assert gs.recv("ATTITUDE", timeout_s=2.0) is not None
    assert gs.command(ML.MAV_CMD_SET_MESSAGE_INTERVAL, 4242, 1000).result == DENIED


def test_parameter_protocol_round_trip(flight):
    gs, _, _, _ = flight
    gs.drain()
    gs.mav.param_request_list_send(gs.target_system, 1)
    first = gs.recv("PARAM_VALUE")
    rest = [first] + [gs.recv("PARAM_VALUE", timeout_s=1.0) for _ in range(first.param_count - 1)]
    names = {m.param_id: m for m in rest}
    assert len(names) == first.param_count
    assert {"UNI_VMAX", "UNI_WMAX", "BATT_CAP_WH", "GUID_TIMEOUT", "BATT_LOW_PCT",
            "BATT_FS_LOW_ACT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT"} <= set(names)
    assert names["UNI_VMAX"].param_value == pytest.approx(10.0)
    assert names["BATT_CAP_WH"].param_value == pytest.approx(SMALL_BATTERY_J / 3600.0)
    # ArduPilot encoding: an integer parameter travels as its value cast to float.
    assert names["FS_GCS_ENABLE"].param_type == ML.MAV_PARAM_TYPE_INT8
    assert names["FS_GCS_ENABLE"].param_value == 1.0
    assert gs.set_param("UNI_VMAX", 7.5).param_value == pytest.approx(7.5)
    gs.mav.param_request_read_send(gs.target_system, 1, b"UNI_VMAX", -1)
    assert gs.recv("PARAM_VALUE", condition=lambda m: m.param_id == "UNI_VMAX").param_value \
        == pytest.approx(7.5)
    index = names["GUID_TIMEOUT"].param_index
    gs.mav.param_request_read_send(gs.target_system, 1, b"", index)
    assert gs.recv("PARAM_VALUE", condition=lambda m: m.param_index == index).param_id \
        == "GUID_TIMEOUT"
    refused = gs.set_param("UNI_VMAX", float("nan"))
    assert refused.param_value == pytest.approx(7.5)
    assert gs.recv("STATUSTEXT", condition=lambda m: "UNI_VMAX" in m.text) is not None
    # The new limit is what the vehicle flies at.
    gs.streaming = lambda: gs.velocity_body(10.0, 0.0)
    gs.collect(0.3)
    lpn = gs.recv("LOCAL_POSITION_NED")
    gs.streaming = None
    assert math.hypot(lpn.vx, lpn.vy) == pytest.approx(7.5, abs=1e-3)


def test_second_link_sees_the_same_telemetry(flight):
    gs, gcs2, _, _ = flight
    gcs2.wait_heartbeat()
    a = gcs2.recv("GLOBAL_POSITION_INT")
    b = gs.recv("GLOBAL_POSITION_INT", condition=lambda m: m.time_boot_ms == a.time_boot_ms,
                timeout_s=1.0)
    if b is not None:
        assert (a.lat, a.lon, a.relative_alt) == (b.lat, b.lon, b.relative_alt)
    assert gcs2.recv("BATTERY_STATUS") is not None


def test_gcs_heartbeat_failsafe_then_battery_failsafe(flight):
    gs, _, _, _ = flight
    assert gs.set_param("FS_GCS_ENABLE", 5).param_value == 5      # LAND
    gs.heartbeats = False
    # FS_GCS_TIMEOUT is 5 sim s, but at least FS_GCS_WALL_S = 2.5 wall s (25 sim s here).
    silent_from = time.monotonic()
    hb = gs.wait_mode(LAND, timeout_s=8.0)
    assert time.monotonic() - silent_from > 2.0
    assert hb is not None and hb.system_status == ML.MAV_STATE_CRITICAL
    assert any("GCS failsafe" in t for t in gs.statustexts)
    assert gs.recv("HEARTBEAT", timeout_s=10.0, condition=lambda m: m.get_srcComponent() == 1
                   and not m.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED) is not None
    gs.heartbeats = True
    gs.takeoff(10.0)
    assert gs.set_param("BATT_LOW_PCT", 99.9).param_value == pytest.approx(99.9)
    assert gs.wait_mode(RTL, timeout_s=5.0) is not None
    gs.collect(0.2)
    assert any("Battery failsafe" in t for t in gs.statustexts)
    home = gs.recv("LOCAL_POSITION_NED", timeout_s=20.0,
                   condition=lambda m: math.hypot(m.x - 100.0, m.y - 100.0) < 3.0 and m.z > -0.05)
    assert home is not None


def test_tlog_is_readable_by_pymavlink(flight):
    gs, gcs2, vehicle, tlog = flight
    stats = vehicle.stop()
    assert "vehicle 1:" in stats and "rejected" in stats
    log = mavutil.mavlink_connection(str(tlog))
    kinds = {}
    while True:
        m = log.recv_match()
        if m is None:
            break
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    assert kinds.get("HEARTBEAT", 0) > 20 and kinds.get("COMMAND_ACK", 0) > 5
    assert kinds.get("COMMAND_LONG", 0) > 5             # what the ground station sent
    assert "BAD_DATA" not in kinds


# --- other vehicles ----------------------------------------------------------------------------

def test_ack_codes_over_command_int_and_set_mode(city_file):
    gs = GroundStation()
    v = Vehicle(city_file, EMPTY, gs, SPEEDUP)
    try:
        gs.wait_heartbeat()
        assert gs.command_int(ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == DENIED  # empty
        assert gs.recv("STATUSTEXT", condition=lambda m: "battery empty" in m.text)
        assert gs.command_int(31999).result == UNSUPPORTED
        assert gs.command_int(ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result \
            == TEMPORARILY_REJECTED
        gs.mav.set_mode_send(gs.target_system, ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        ack = gs.recv("COMMAND_ACK", condition=lambda m: m.command == ML.MAV_CMD_DO_SET_MODE)
        assert ack.result == ACCEPTED
        assert gs.wait_mode(GUIDED) is not None
        gs.mav.set_mode_send(gs.target_system, ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
        ack = gs.recv("COMMAND_ACK", condition=lambda m: m.command == ML.MAV_CMD_DO_SET_MODE)
        assert ack.result == ML.MAV_RESULT_FAILED           # as ArduCopter: "No such mode"
        bat = gs.recv("BATTERY_STATUS")
        assert bat.battery_remaining == 0
        assert bat.charge_state == ML.MAV_BATTERY_CHARGE_STATE_EMERGENCY
    finally:
        v.stop()
        gs.close()


def test_battery_falls_at_p_v_in_shadow_and_slower_in_sun(city_file):
    """Hovering (v = 0) at z = 65 m: P(0) from battery in the tower's shadow; P(0) minus the
    panel's eta * A * G * sin(elevation) in the sun."""
    p_hover = PowerModel().power_w(0.0)
    solar = SolarPanel().power_w(SUN_ELEVATION_RAD)
    sun_gs, shade_gs = GroundStation(), GroundStation()
    sun_v = Vehicle(city_file, IN_SUN, sun_gs, SPEEDUP)
    shade_v = Vehicle(city_file, IN_SHADOW, shade_gs, SPEEDUP)
    try:
        for gs in (sun_gs, shade_gs):
            gs.wait_heartbeat()
            gs.takeoff(65.0, timeout_s=30.0)
        # Into the shadow strip north of the tower (555 m > north > 500 m).
        shade_gs.mav.set_position_target_local_ned_send(
            0, shade_gs.target_system, 1, ML.MAV_FRAME_LOCAL_NED, MASK_POSITION,
            530.0, 450.0, -65.0, 0, 0, 0, 0, 0, 0, 0, 0)
        assert shade_gs.recv("NAMED_VALUE_FLOAT", timeout_s=15.0,
                             condition=lambda m: m.name == "SUNLIT" and m.value == 0.0)
        assert shade_gs.recv("LOCAL_POSITION_NED", timeout_s=15.0,
                             condition=lambda m: m.vx == 0 and m.vy == 0 and m.x < 545)
        for name, gs, expected_net, expected_solar in (
                ("sun", sun_gs, p_hover - solar, solar), ("shade", shade_gs, p_hover, 0.0)):
            gs.drain()
            # SYSTEM_TIME and BATTERY_STATUS go out in the same tick (both 1 Hz): pair them.
            t_s, pct, net_w, drawn_hj = None, [], [], []
            for m in gs.collect(4.0, ["SYSTEM_TIME", "BATTERY_STATUS"]):
                if m.get_type() == "SYSTEM_TIME":
                    t_s = m.time_boot_ms / 1000.0
                elif t_s is not None:
                    pct.append((t_s, m.battery_remaining))
                    net_w.append(m.current_battery / 100.0 * m.voltages[0] / 1000.0)
                    drawn_hj.append((t_s, m.energy_consumed))
            assert len(pct) >= 15, name
            solar_w = gs.recv("NAMED_VALUE_FLOAT", condition=lambda m: m.name == "SOLAR_W").value
            assert solar_w == pytest.approx(expected_solar, abs=0.01), name
            # current x voltage is the net power P(v) - P_solar, to centiamp rounding.
            assert np.median(net_w) == pytest.approx(expected_net, rel=0.01), name
            # The charge falls at the net power: slope of remaining % over sim time.
            t, q = np.array(pct, dtype=float).T
            slope_pct_s = -np.polyfit(t, q, 1)[0]
            assert slope_pct_s == pytest.approx(100.0 * expected_net / SMALL_BATTERY_J,
                                                rel=0.12), name
            # Propulsion energy drawn (hJ) grows at P(0) whether or not the sun shines.
            t, e = np.array(drawn_hj, dtype=float).T
            assert 100.0 * np.polyfit(t, e, 1)[0] == pytest.approx(p_hover, rel=0.05), name
    finally:
        sun_v.stop()
        shade_v.stop()
        sun_gs.close()
        shade_gs.close()


def test_empty_battery_lands_and_arming_is_refused(city_file):
    gs = GroundStation()
    v = Vehicle(city_file, LOW_ENERGY, gs, SPEEDUP)
    try:
        gs.wait_heartbeat()
        gs.set_param("BATT_FS_LOW_ACT", 0)
        gs.takeoff(5.0)
        assert gs.recv("STATUSTEXT", timeout_s=15.0,
                       condition=lambda m: "Battery empty: landing" in m.text) is not None
        hb = gs.wait_mode(LAND)
        assert hb.system_status == ML.MAV_STATE_EMERGENCY
        assert gs.recv("EXTENDED_SYS_STATE", timeout_s=10.0, condition=lambda m:
                       m.landed_state == ML.MAV_LANDED_STATE_ON_GROUND) is not None
        assert gs.set_mode(GUIDED) == ACCEPTED
        assert gs.arm() == DENIED
    finally:
        v.stop()
        gs.close()


def test_entering_a_building_is_reported(city_file):
    gs = GroundStation()
    v = Vehicle(city_file, IN_BUILDING, gs, SPEEDUP)
    try:
        gs.wait_heartbeat()
        gs.takeoff(10.0)
        gs.streaming = lambda: gs.velocity_body(5.0, 0.0)        # east, into 'low'
        assert gs.recv("STATUSTEXT", timeout_s=10.0,
                       condition=lambda m: "Entered building" in m.text) is not None
        assert gs.recv("NAMED_VALUE_FLOAT", condition=lambda m: m.name == "IN_BLDG"
                       and m.value == 1.0) is not None
        gs.streaming = None
        assert gs.recv("NAMED_VALUE_FLOAT", condition=lambda m: m.name == "BLDG_HITS"
                       and m.value == 1.0) is not None
        assert gs.command(ML.MAV_CMD_NAV_LAND).result == ACCEPTED
        assert gs.recv("EXTENDED_SYS_STATE", timeout_s=10.0, condition=lambda m:
                       m.landed_state == ML.MAV_LANDED_STATE_ON_GROUND) is not None
        gs.set_mode(GUIDED)
        assert gs.arm() == DENIED
        assert any("inside a building" in t for t in gs.statustexts) or gs.recv(
            "STATUSTEXT", condition=lambda m: "inside a building" in m.text) is not None
        stats = v.stop()
        assert "1 building entries" in stats
    finally:
        v.stop()
        gs.close()


def test_fuzzed_frames_over_udp_are_counted_and_harmless(city_file):
    gs = GroundStation()
    v = Vehicle(city_file, IN_SUN, gs, SPEEDUP)
    rng = random.Random(4)
    try:
        gs.wait_heartbeat()
        gs.takeoff(10.0)
        good = gs.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(gs.mav)
        nan = float("nan")
        bad_setpoint = gs.mav.set_position_target_local_ned_encode(
            0, gs.target_system, 1, ML.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE, 0, 0, 0,
            nan, 0, 0, 0, 0, 0, 0, float("inf")).pack(gs.mav)
        bad_cmd = gs.mav.command_long_encode(gs.target_system, 1, ML.MAV_CMD_NAV_TAKEOFF, 0,
                                             nan, nan, nan, nan, nan, nan, nan).pack(gs.mav)
        sent = 0
        for i in range(2000):
            if i % 50 == 0:
                time.sleep(0.02)           # paced: a burst would only overflow the socket
            kind = i % 5
            if kind == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
            elif kind == 1:
                f = bytearray(good)
                f[-1] ^= 0x5A                                  # bad CRC
                data = bytes(f)
            elif kind == 2:
                data = good[:rng.randrange(1, len(good))]      # truncated
            elif kind == 3:
                f = bytearray(good)
                f[7:10] = b"\x34\xe1\x00"                      # unknown message id
                data = bytes(f)
            else:
                data = bad_setpoint if i % 2 else bad_cmd
            gs.conn.write(data)
            sent += 1
        # Still alive and responsive, not stalled, no NaN in the state.
        assert gs.command(ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_HOME_POSITION,
                          timeout_s=10.0).result == ACCEPTED
        sys_status = gs.recv("SYS_STATUS", condition=lambda m: m.errors_comm > 0)
        assert sys_status is not None
        assert gs.recv("STATUSTEXT", timeout_s=5.0,
                       condition=lambda m: "Rejected" in m.text) is not None
        lpn = gs.position()
        assert all(math.isfinite(x) for x in (lpn.x, lpn.y, lpn.z, lpn.vx, lpn.vy))
        hb = gs.wait_mode(GUIDED)
        assert hb.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED
        stats = v.stop()
        rejected = int(stats.split(" rejected (")[0].rsplit(", ", 1)[1])
        assert rejected >= sent * 0.5          # some may be dropped by a full socket buffer
        for reason in ("bad CRC", "truncated frame", "unknown message id",
                       "setpoint: non-finite velocity"):
            assert reason in stats
    finally:
        v.stop()
        gs.close()


def test_vehicles_share_the_sim_clock(city_file):
    """Two processes given the same epoch and speed-up agree on sim time and report it."""
    epoch = time.time() + 3.0
    stations = [GroundStation(), GroundStation()]
    vehicles = [Vehicle(city_file, uav, gs, SPEEDUP, ("--epoch", f"{epoch:.6f}"))
                for uav, gs in zip((IN_SUN, EMPTY), stations)]
    try:
        for gs in stations:
            gs.wait_heartbeat()
            assert time.time() >= epoch - 0.05          # nobody starts before the epoch
        for gs in stations:
            gs.drain()
            m = gs.recv("SYSTEM_TIME")
            sim_s = (time.time() - epoch) * SPEEDUP
            # A 1 Hz stream is up to 1 sim s old when it arrives; allow scheduling noise too.
            assert m.time_unix_usec / 1e6 - epoch == pytest.approx(sim_s, abs=3.0)
            # Booted at the epoch (sim time 0), or later if the machine was slow to start it.
            assert m.time_boot_ms / 1000.0 <= sim_s + 0.5
    finally:
        for v in vehicles:
            v.stop()
        for gs in stations:
            gs.close()


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_tcp_link(city_file):
    port = free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "vehicle", "--id", str(IN_SUN),
                             "--scenario", str(city_file), "--mavlink",
                             f"tcpin:127.0.0.1:{port}", "--speedup", str(SPEEDUP)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        conn = None
        deadline = time.monotonic() + 20.0
        while conn is None and time.monotonic() < deadline:
            try:
                conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", retries=0,
                                                  source_system=255)
            except OSError:
                time.sleep(0.2)
        assert conn is not None
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10.0)
        assert hb is not None and hb.get_srcSystem() == IN_SUN + 1
        conn.mav.command_long_send(hb.get_srcSystem(), 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10.0)
        assert ack is not None and ack.result == UNSUPPORTED
        conn.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=10)


def test_tcp_client_link_survives_the_peer_closing(city_file):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(20.0)
    port = server.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "vehicle", "--id", str(IN_SUN),
                             "--scenario", str(city_file), "--mavlink", f"tcp:127.0.0.1:{port}",
                             "--speedup", str(SPEEDUP)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        conn, _ = server.accept()
        conn.settimeout(10.0)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        kinds = set()
        deadline = time.monotonic() + 10.0
        while "HEARTBEAT" not in kinds and time.monotonic() < deadline:
            for m in parser.parse_buffer(conn.recv(4096)) or []:
                kinds.add(m.get_type())
        assert "HEARTBEAT" in kinds
        conn.close()                                  # the ground station goes away
        time.sleep(1.0)
        assert proc.poll() is None                    # the vehicle flies on
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        server.close()
    assert "vehicle 1:" in err and "Traceback" not in err


@pytest.mark.parametrize("args,message", [
    (["--mavlink", "udp:nowhere"], "bad MAVLink URL"),
    (["--mavlink", "serial:/dev/ttyS0:57600"], "bad MAVLink URL"),
    (["--mavlink", "udpout:127.0.0.1:14550", "--id", "17"], "no UAV with id 17"),
    (["--mavlink", "udpout:127.0.0.1:14550", "--speedup", "-3"], "--speedup"),
    (["--mavlink", "udpout:127.0.0.1:14550", "--rate", "FOO=3"], "unknown message"),
    (["--mavlink", "udpout:127.0.0.1:14550", "--sysid", "300"], "system id"),
    (["--mavlink", "udpout:no-such-host.invalid:14550"], "cannot resolve"),
])
def test_cli_bad_arguments_are_one_line_errors(city_file, args, message):
    base = ["--id", "0", "--scenario", str(city_file)]
    if "--id" in args:
        base = ["--scenario", str(city_file)]
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "vehicle", *base, *args],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_two_vehicles_cannot_share_a_listening_port(city_file):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [sys.executable, "-m", "fleet.cli", "vehicle", "--scenario", str(city_file),
            "--mavlink", f"udpin:127.0.0.1:{port}", "--speedup", str(SPEEDUP)]
    first = subprocess.Popen([*args, "--id", str(IN_SUN)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:       # wait until it holds the port
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    break
            time.sleep(0.1)
        r = subprocess.run([*args, "--id", str(EMPTY)], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2 and "cannot listen on" in r.stderr, r.stderr
        assert first.poll() is None
    finally:
        first.terminate()
        first.communicate(timeout=10)


def test_rates_and_duration_from_the_command_line(city_file):
    gs = GroundStation()
    v = Vehicle(city_file, IN_SUN, gs, 20.0, ("--rate", "GPS_RAW_INT=2", "--rate", "VFR_HUD=0",
                                            "--duration", "40"))
    try:
        gs.wait_heartbeat()
        msgs = gs.collect(1.0, ["GPS_RAW_INT", "VFR_HUD"])
        gps = [m.time_usec for m in msgs if m.get_type() == "GPS_RAW_INT"]
        assert {b - a for a, b in zip(gps, gps[1:])} == {500_000}
        assert not any(m.get_type() == "VFR_HUD" for m in msgs)
        # --duration: it stops by itself at 40 sim s (2 wall s at 20x) with status 0.
        assert v.proc.wait(timeout=20) == 0
        stats = v.stop()
        # The vehicle boots on the shared clock when its process is up (a few ticks after the
        # epoch on a loaded machine) and stops on the first tick at or past 40 s.
        sim_s = float(re.search(r"sim ([0-9.]+) s, ", stats).group(1))
        assert 40.0 <= sim_s <= 40.0 + 0.1 + 0.05, stats
    finally:
        v.stop()
        gs.close()


def test_cli_missing_scenario_file(tmp_path):
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "vehicle", "--id", "0", "--scenario",
                        str(tmp_path / "nope.yaml"), "--mavlink", "udpout:127.0.0.1:14550"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "Traceback" not in r.stderr
