"""The emulated autopilot without sockets: codec conversions, type-mask rules, the
(v, omega) guidance mapping, ACK results, failsafes, parameters, schedule, and a fuzzed decoder."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autonomy.vehicle import VehicleState, step, wrap_angle
from autonomy.world import World
from sim_bridge.autopilot import Autopilot, HoldTarget, PositionTarget, VelocityTarget
from sim_bridge.clock import SimClock
from sim_bridge.emulator import vehicle_model
from sim_bridge.mavlink_codec import Decoder, Encoder, GeoFrame, heading_to_yaw, yaw_to_heading
from sim_bridge.messages import (CommandAckOut, CommandIn, FlightMode, HeartbeatIn, Result,
                                 Sender, StatusTextOut, TargetFrame)
from sim_bridge.params import ParamStore, param_defs
from sim_bridge.telemetry import Home, MsgId, TelemetrySchedule, battery_report
from vehicle_helpers import IN_SUN, MASK_POSITION, MASK_VEL_YAW_RATE, make_city

SYSID = 7
GCS = Sender(255, 190)
CITY = make_city()
WORLD = World.from_scenario(CITY)
GEO = GeoFrame(CITY.origin)


def client() -> mavlink.MAVLink:
    """A ground station's MAVLink packer (its frames go through our Decoder)."""
    mav = mavlink.MAVLink(None, srcSystem=GCS.sysid, srcComponent=GCS.compid)
    return mav


def frame(msg) -> bytes:
    return msg.pack(client())


def decode_one(msg):
    out = Decoder(GEO, SYSID).decode(frame(msg))
    assert len(out) == 1
    return out[0]


def make_autopilot(uav_index: int = IN_SUN) -> tuple[Autopilot, VehicleState]:
    uav = CITY.uavs[uav_index]
    ap = Autopilot(SYSID, ParamStore(param_defs(uav, SYSID)), TelemetrySchedule(),
                   Home(uav.start.east_m, uav.start.north_m, 0.0), uav.start, vehicle_model(uav))
    state = VehicleState(0.0, uav.start.east_m, uav.start.north_m, 0.0, uav.start.heading_rad,
                         energy_j=uav.start_energy_j)
    return ap, state


def command(ap, state, cmd, *params, inside=False):
    p = tuple(params) + (0.0,) * (7 - len(params))
    outs = ap.handle(CommandIn(GCS, SYSID, 1, int(cmd), p), state, inside)
    acks = [o for o in outs if isinstance(o, CommandAckOut)]
    assert len(acks) == 1 and acks[0].command == int(cmd)
    return acks[0].result


def fly(ap, state, seconds, dt=0.1):
    for _ in range(int(round(seconds / dt))):
        cmd, _ = ap.control(state)
        prev, state = state, step(state, cmd, dt, ap.model(), WORLD)
        ap.after_step(prev, state, False)
    return state


def airborne(alt_m=20.0):
    ap, state = make_autopilot()
    assert command(ap, state, 176, 1, 4) == Result.ACCEPTED
    assert command(ap, state, 400, 1) == Result.ACCEPTED
    assert command(ap, state, 22, *([0.0] * 6), alt_m) == Result.ACCEPTED
    state = fly(ap, state, alt_m / 2.5 + 3.0)
    assert abs(state.up_m - alt_m) < 0.3
    return ap, state


def setpoint_local(frame_id, mask, pos=(0, 0, 0), vel=(0, 0, 0), yaw=0.0, yaw_rate=0.0):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, SYSID, 1, frame_id, mask, *pos, *vel, 0, 0, 0, yaw, yaw_rate)


# --- conventions --------------------------------------------------------------------------------

@given(st.floats(-10.0, 10.0))
def test_heading_yaw_conversion_is_an_involution_and_matches_compass(heading):
    assert math.isclose(wrap_angle(yaw_to_heading(heading_to_yaw(heading)) - heading), 0.0,
                        abs_tol=1e-9)


def test_heading_conventions_named_cases():
    # East (heading 0) is yaw 90 deg clockwise from north; north (heading 90) is yaw 0.
    assert math.isclose(heading_to_yaw(0.0), math.pi / 2)
    assert math.isclose(heading_to_yaw(math.pi / 2), 0.0, abs_tol=1e-12)


@given(st.floats(-2000, 2000), st.floats(-2000, 2000))
def test_geo_round_trip_within_a_centimetre(east, north):
    lat, lon = GEO.to_latlon(east, north)
    e2, n2 = GEO.to_local(lat, lon)
    assert abs(e2 - east) < 0.01 and abs(n2 - north) < 0.01


def test_geo_scale_matches_wgs84_at_origin():
    lat, _ = GEO.to_latlon(0.0, 1000.0)
    _, lon = GEO.to_latlon(1000.0, 0.0)
    # 1 km north at 40.7 deg: ~0.009 deg latitude; east: ~0.0118 deg longitude.
    assert abs((lat - CITY.origin.lat_deg) * 111_030 - 1000) < 5
    assert abs((lon - CITY.origin.lon_deg) * 111_320 * math.cos(math.radians(40.7395)) - 1000) < 5


def test_local_ned_setpoint_becomes_east_north_up():
    sp = decode_one(setpoint_local(mavlink.MAV_FRAME_LOCAL_NED, 0b1111_1100_0000,
                                   pos=(10.0, 20.0, -30.0), vel=(1.0, 2.0, -0.5)))
    assert sp.frame == TargetFrame.LOCAL
    assert sp.position_m == (20.0, 10.0, 30.0)
    assert sp.velocity_m_s == (2.0, 1.0, 0.5)
    assert sp.heading_rad is None and sp.yaw_rate_rad_s is None


def test_body_frame_velocity_and_clockwise_yaw_rate():
    sp = decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                   vel=(4.0, 1.0, 0.0), yaw_rate=0.2))
    assert sp.frame == TargetFrame.BODY
    assert sp.position_m is None
    assert sp.velocity_m_s == (4.0, -1.0, -0.0)
    assert sp.yaw_rate_rad_s == pytest.approx(-0.2)


def test_any_ignore_bit_ignores_the_whole_part():
    # X_IGNORE alone: ArduCopter treats the position as ignored.
    sp = decode_one(setpoint_local(mavlink.MAV_FRAME_LOCAL_NED, 0b1111_1100_0001,
                                   pos=(1, 2, 3), vel=(1, 1, 1)))
    assert sp.position_m is None and sp.velocity_m_s is not None


def test_global_int_setpoint_goes_through_the_origin():
    lat, lon = GEO.to_latlon(250.0, -120.0)
    msg = mavlink.MAVLink_set_position_target_global_int_message(
        0, SYSID, 1, mavlink.MAV_FRAME_GLOBAL_INT, MASK_POSITION, int(round(lat * 1e7)),
        int(round(lon * 1e7)), CITY.origin.alt_m + 40.0, 0, 0, 0, 0, 0, 0, 0, 0)
    sp = decode_one(msg)
    assert sp.frame == TargetFrame.LOCAL
    assert sp.position_m[0] == pytest.approx(250.0, abs=0.02)
    assert sp.position_m[1] == pytest.approx(-120.0, abs=0.02)
    assert sp.position_m[2] == pytest.approx(40.0, abs=1e-3)
    rel = mavlink.MAVLink_set_position_target_global_int_message(
        0, SYSID, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MASK_POSITION, 0, 0, 40.0,
        0, 0, 0, 0, 0, 0, 0, 0)
    assert decode_one(rel).position_m[2] == pytest.approx(40.0)


def test_non_finite_setpoint_fields_are_rejected_not_stored():
    sp = decode_one(setpoint_local(mavlink.MAV_FRAME_LOCAL_NED, MASK_VEL_YAW_RATE,
                                   vel=(float("nan"), 0.0, 0.0)))
    assert type(sp).__name__ == "RejectedIn"
    sp = decode_one(setpoint_local(mavlink.MAV_FRAME_LOCAL_NED, MASK_VEL_YAW_RATE,
                                   vel=(1.0, 0.0, 0.0), yaw_rate=float("inf")))
    assert type(sp).__name__ == "RejectedIn"


# --- guidance -----------------------------------------------------------------------------------

def test_body_velocity_with_yaw_rate_sets_v_and_omega_directly():
    ap, state = airborne()
    ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                        vel=(6.0, 0.0, 0.0), yaw_rate=-0.3)), state, False)
    cmd, _ = ap.control(state)
    assert cmd.speed_m_s == pytest.approx(6.0)
    assert cmd.yaw_rate_rad_s == pytest.approx(0.3)     # counter-clockwise
    # Backing up is allowed: a negative forward speed flies backwards.
    ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                        vel=(-4.0, 0.0, 0.0), yaw_rate=0.0)), state, False)
    assert ap.control(state)[0].speed_m_s == pytest.approx(-4.0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-20, 20), st.floats(-20, 20))
def test_world_velocity_maps_to_its_projection_and_limits_hold(heading, vn, ve):
    ap, state = airborne()
    state = VehicleState(**{**state.__dict__, "heading_rad": heading})
    ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_LOCAL_NED, 0b1101_1100_0111,
                                        vel=(vn, ve, 0.0))), state, False)
    assert isinstance(ap.target, VelocityTarget)
    cmd, _ = ap.control(state)
    # float32 on the wire
    assert cmd.speed_m_s == pytest.approx(ve * math.cos(heading) + vn * math.sin(heading),
                                          rel=1e-6, abs=1e-5)
    nxt = step(state, cmd, 0.1, ap.model(), WORLD)
    assert abs(nxt.speed_m_s) <= ap.model().max_speed_m_s + 1e-12
    assert abs(nxt.yaw_rate_rad_s) <= ap.model().max_yaw_rate_rad_s + 1e-12


@pytest.mark.parametrize("east,north", [(60.0, 0.0), (-60.0, 5.0), (0.0, 80.0), (-40.0, -70.0)])
def test_position_target_is_reached_ahead_behind_and_aside(east, north):
    ap, state = airborne()
    goal = (state.east_m + east, state.north_m + north)
    msg = setpoint_local(mavlink.MAV_FRAME_LOCAL_NED, MASK_POSITION,
                         pos=(goal[1], goal[0], -20.0))
    ap.handle(decode_one(msg), state, False)
    assert isinstance(ap.target, PositionTarget)
    backing = east < 0 and abs(north) < 10
    first, _ = ap.control(state)
    if backing:
        assert first.speed_m_s < 0.0    # a target right behind: back up, do not turn round
    state = fly(ap, state, 60.0)
    assert math.hypot(state.east_m - goal[0], state.north_m - goal[1]) < ap.params["WP_RADIUS_M"]
    assert state.speed_m_s == 0.0


def test_unusable_setpoints_stop_the_vehicle():
    for frame_id, mask in ((mavlink.MAV_FRAME_LOCAL_NED, 0b1111_1111_1111),   # nothing
                           (mavlink.MAV_FRAME_LOCAL_NED, 0b1100_0011_1111),   # accel only
                           (mavlink.MAV_FRAME_LOCAL_ENU, MASK_VEL_YAW_RATE)):  # unsupported
        ap, state = airborne()
        ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                            vel=(5.0, 0, 0))), state, False)
        assert ap.control(state)[0].speed_m_s == pytest.approx(5.0)
        ap.handle(decode_one(setpoint_local(frame_id, mask, vel=(5.0, 0, 0))), state, False)
        assert isinstance(ap.target, HoldTarget)
        assert ap.control(state)[0].speed_m_s == 0.0
        assert ap.counters.setpoints_rejected == 1


def test_setpoints_outside_guided_are_ignored():
    ap, state = airborne()
    command(ap, state, 176, 1, int(FlightMode.LOITER))
    ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                        vel=(5.0, 0, 0))), state, False)
    assert ap.counters.setpoints_ignored == 1
    assert ap.control(state)[0].speed_m_s == 0.0


def test_guided_timeout_stops_after_the_parameter():
    ap, state = airborne()
    ap.params.set("GUID_TIMEOUT", 2.0)
    t0 = state.t_s
    ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                        vel=(5.0, 0, 0))), state, False)
    state = fly(ap, state, 1.9)
    assert state.speed_m_s == pytest.approx(5.0)
    assert state.t_s - t0 < 2.0
    state = fly(ap, state, 0.3)
    assert state.speed_m_s == 0.0 and ap.counters.guided_timeouts == 1


# --- commands, ACK results, failsafes -----------------------------------------------------------

def test_ack_results():
    ap, state = make_autopilot()
    assert command(ap, state, 22, 0, 0, 0, 0, 0, 0, 10.0) == Result.TEMPORARILY_REJECTED
    # A mode ArduCopter has but this emulator does not fly: FAILED, as a build without it.
    assert command(ap, state, 176, 1, 1) == Result.FAILED           # ACRO
    assert command(ap, state, 176, 1, 99) == Result.FAILED          # no such mode at all
    assert command(ap, state, 176, 0, 4) == Result.DENIED           # custom mode flag missing
    assert command(ap, state, 31337) == Result.UNSUPPORTED
    assert command(ap, state, 400, 1, inside=True) == Result.DENIED
    assert command(ap, state, 400, float("nan")) == Result.DENIED
    assert command(ap, state, 176, 1, 4) == Result.ACCEPTED
    assert command(ap, state, 400, 1) == Result.ACCEPTED
    assert command(ap, state, 22, 0, 0, 0, 0, 0, 0, float("nan")) == Result.DENIED
    assert command(ap, state, 22, 0, 0, 0, 0, 0, 0, -5.0) == Result.DENIED
    assert command(ap, state, 512, 148) == Result.ACCEPTED
    assert command(ap, state, 512, 99999) == Result.DENIED
    assert command(ap, state, 511, 30, float("inf")) == Result.DENIED


def test_arming_refused_with_an_empty_battery():
    ap, state = make_autopilot()
    empty = VehicleState(**{**state.__dict__, "energy_j": 0.0})
    assert command(ap, empty, 400, 1) == Result.DENIED


def test_disarm_in_flight_needs_force():
    ap, state = airborne()
    assert command(ap, state, 400, 0) == Result.DENIED
    assert ap.armed
    assert command(ap, state, 400, 0, 21196) == Result.ACCEPTED
    assert not ap.armed


def test_battery_failsafe_switches_to_rtl_and_lands_home():
    ap, state = airborne()
    state = fly(ap, VehicleState(**{**state.__dict__, "east_m": state.east_m + 30}), 0.1)
    ap.params.set("BATT_LOW_PCT", 99.9)
    outs = ap.after_step(state, state, False)
    assert ap.mode == FlightMode.RTL
    assert any(isinstance(o, StatusTextOut) and "Battery failsafe" in o.text for o in outs)
    state = fly(ap, state, 60.0)
    assert state.up_m == 0.0 and not ap.armed
    assert math.hypot(state.east_m - ap.home.east_m, state.north_m - ap.home.north_m) < 3.0


@pytest.mark.parametrize("rtl_alt_cm, expect_up_m", [(4000, 40.0), (1000, 20.0), (0, 20.0)])
def test_rtl_climbs_to_rtl_alt_in_place_then_flies_home_level_and_lands(rtl_alt_cm, expect_up_m):
    # ArduCopter's RTL: climb to RTL_ALT where it is (never descend to it), fly home at that
    # height, land. Flying home at patrol height is how failsafe RTLs hit buildings.
    ap, state = airborne(20.0)
    state = VehicleState(**{**state.__dict__, "east_m": state.east_m + 30})
    ap.params.set("RTL_ALT", rtl_alt_cm)
    assert command(ap, state, 20) == Result.ACCEPTED          # NAV_RETURN_TO_LAUNCH
    x0, y0, top_m, moved_low = state.east_m, state.north_m, state.up_m, False
    for _ in range(int(120.0 / 0.1)):
        away_m = math.hypot(state.east_m - x0, state.north_m - y0)
        moved_low |= away_m > 0.5 and state.up_m < expect_up_m - 0.5 and ap.armed \
            and not ap.rtl.landing
        state = fly(ap, state, 0.1)
        top_m = max(top_m, state.up_m)
    assert not moved_low, "it left before reaching its RTL height"
    assert top_m == pytest.approx(expect_up_m, abs=0.3)
    assert state.up_m == 0.0 and not ap.armed
    assert math.hypot(state.east_m - ap.home.east_m, state.north_m - ap.home.north_m) < 3.0


def test_the_emulator_default_rtl_alt_clears_the_tallest_roof():
    from sim_bridge.emulator import RTL_CLEARANCE_M, Emulator, EmulatorConfig
    tallest = max(b.height_m for b in CITY.buildings)
    assert tallest > 15.0                   # ArduCopter's 15 m default would not clear it
    config = EmulatorConfig(uav_id=IN_SUN, sysid=SYSID, scenario=CITY,
                            mavlink_url="udpout:127.0.0.1:9")      # never opened
    emu = Emulator(config, SimClock(0.0, 1.0), WORLD)
    assert emu.params["RTL_ALT"] / 100.0 == pytest.approx(tallest + RTL_CLEARANCE_M, abs=0.01)


@pytest.mark.parametrize("action,mode", [(1, FlightMode.RTL), (2, FlightMode.LOITER),
                                         (5, FlightMode.LAND)])
def test_gcs_heartbeat_failsafe_actions(action, mode):
    ap, state = airborne()
    ap.params.set("FS_GCS_ENABLE", action)
    ap.handle(HeartbeatIn(GCS, 6), state, False)
    state = fly(ap, state, ap.params["FS_GCS_TIMEOUT"] - 0.5)
    assert ap.mode == FlightMode.GUIDED
    state = fly(ap, state, 1.0)
    assert ap.mode == mode and ap.gcs_failsafe


def test_gcs_failsafe_waits_for_wall_time_at_high_speedup():
    ap, state = airborne()
    ap.speedup = 20.0                     # 2.5 wall s = 50 sim s
    ap.handle(HeartbeatIn(GCS, 6), state, False)
    state = fly(ap, state, 40.0)
    assert ap.mode == FlightMode.GUIDED
    state = fly(ap, state, 11.0)
    assert ap.mode == FlightMode.RTL
    ap2, state2 = airborne()
    ap2.speedup = 20.0
    ap2.params.set("FS_GCS_WALL_S", 0.0)
    ap2.handle(HeartbeatIn(GCS, 6), state2, False)
    fly(ap2, state2, 6.0)
    assert ap2.mode == FlightMode.RTL


def test_gcs_failsafe_disabled_does_nothing():
    ap, state = airborne()
    ap.params.set("FS_GCS_ENABLE", 0)
    ap.handle(HeartbeatIn(GCS, 6), state, False)
    fly(ap, state, 20.0)
    assert ap.mode == FlightMode.GUIDED


def test_empty_battery_lands_and_says_so():
    ap, state = airborne()
    ap.params.set("BATT_FS_LOW_ACT", 0)
    state = VehicleState(**{**state.__dict__, "energy_j": 50.0})
    events = []
    for _ in range(20):
        cmd, _ = ap.control(state)
        prev, state = state, step(state, cmd, 0.1, ap.model(), WORLD)
        events += ap.after_step(prev, state, False)
    assert ap.mode == FlightMode.LAND
    assert any("Battery empty" in e.text for e in events if isinstance(e, StatusTextOut))
    state = fly(ap, state, 20.0)
    assert state.up_m == 0.0


def test_building_entry_is_reported_once_per_entry():
    ap, state = airborne()
    events = ap.after_step(state, state, True) + ap.after_step(state, state, True)
    assert ap.counters.building_entries == 1
    assert sum("Entered building" in e.text for e in events) == 1
    ap.after_step(state, state, False)
    ap.after_step(state, state, True)
    assert ap.counters.building_entries == 2


# --- parameters, schedule, battery --------------------------------------------------------------

def test_param_store_validates_and_keeps_value_on_refusal():
    store = ParamStore(param_defs(CITY.uavs[0], SYSID))
    assert store.set("UNI_VMAX", 12.5) is None and store["UNI_VMAX"] == 12.5
    assert store.set("UNI_VMAX", float("nan")) is not None and store["UNI_VMAX"] == 12.5
    assert store.set("UNI_VMAX", 1e9) is not None
    assert store.set("FS_GCS_ENABLE", 3) is not None
    assert store.set("FS_GCS_ENABLE", 1.5) is not None
    assert store.set("SYSID_THISMAV", 9) is not None
    assert store.set("NOPE", 1) is not None
    assert store["UNI_WMAX"] == CITY.uavs[0].max_yaw_rate_rad_s


def test_param_changes_reach_the_vehicle_model():
    ap, state = airborne()
    ap.params.set("UNI_VMAX", 3.0)
    ap.handle(decode_one(setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                        vel=(9.0, 0, 0))), state, False)
    state = fly(ap, state, 0.5)
    assert state.speed_m_s == pytest.approx(3.0)


def test_schedule_intervals():
    sched = TelemetrySchedule()
    assert sched.set_interval_us(int(MsgId.ATTITUDE), -1)
    assert MsgId.ATTITUDE not in sched.due(0.0)
    assert sched.set_interval_us(int(MsgId.GLOBAL_POSITION_INT), 100_000)
    sends = sum(MsgId.GLOBAL_POSITION_INT in sched.due(t * 0.1) for t in range(100))
    assert sends == 100
    assert sched.set_interval_us(int(MsgId.GLOBAL_POSITION_INT), 0)
    sends = sum(MsgId.GLOBAL_POSITION_INT in sched.due(20 + t * 0.1) for t in range(100))
    assert 39 <= sends <= 41                     # back to the 4 Hz default
    assert not sched.set_interval_us(12345, 1000)


@given(st.floats(1.0, 36000.0), st.floats(0.0, 400.0), st.floats(0.0, 100.0))
def test_battery_current_times_voltage_is_net_power(energy, out_w, in_w):
    rep = battery_report(energy, 36000.0, out_w, in_w, 0.0, 0.0, 22.2, 15.0)
    assert rep.current_a * rep.voltage_v == pytest.approx(out_w - in_w, abs=1e-9)
    assert 0.0 <= rep.remaining_pct <= 100.0


def test_clock_runs_at_the_speedup_from_the_epoch():
    wall = [1000.0]
    clock = SimClock(990.0, 20.0, wall_s=lambda: wall[0], sleep_s=lambda s: None)
    assert clock.now_s() == pytest.approx(200.0)
    wall[0] += 0.5
    assert clock.now_s() == pytest.approx(210.0)
    assert clock.wall_at(210.0) == pytest.approx(wall[0])


# --- fuzzing the decoder ------------------------------------------------------------------------

def valid_frames() -> list[bytes]:
    mav = client()
    msgs = [mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
            mavlink.MAVLink_command_long_message(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
            setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE, vel=(3, 0, 0)),
            mavlink.MAVLink_param_request_list_message(SYSID, 1)]
    out = []
    for m in msgs:
        out.append(m.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def corrupt(rng: random.Random, good: list[bytes]) -> bytes:
    kind = rng.randrange(6)
    f = bytearray(rng.choice(good))
    if kind == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    if kind == 1:                               # bit flip -> bad CRC (or bad length)
        i = rng.randrange(1, len(f))
        f[i] ^= 1 << rng.randrange(8)
        return bytes(f)
    if kind == 2:                               # truncated
        return bytes(f[:rng.randrange(1, len(f))])
    if kind == 3:                               # unknown message id (valid framing)
        f[7], f[8], f[9] = 0x34, 0xE1, 0x00
        return bytes(f)
    if kind == 4:                               # NaN / Inf / huge fields in a well-formed frame
        bad = rng.choice([float("nan"), float("inf"), -float("inf"), 3e38])
        return mavlink.MAVLink_set_position_target_local_ned_message(
            0, SYSID, 1, rng.choice([1, 7, 8, 9, 4]), rng.randrange(4096), bad, bad, bad, bad,
            bad, bad, 0, 0, 0, bad, bad).pack(client())
    bad = rng.choice([float("nan"), float("inf"), 1e30])
    return mavlink.MAVLink_command_long_message(
        SYSID, 1, rng.choice([22, 176, 400, 511, 512, 520, 20, 21]), 0, bad, bad, bad, bad,
        bad, bad, bad).pack(client())


@pytest.mark.parametrize("seed", range(6))
def test_fuzzed_input_never_crashes_stalls_or_makes_nan(seed):
    rng = random.Random(seed)
    good = valid_frames()
    dec = Decoder(GEO, SYSID)
    ap, state = airborne()
    enc = Encoder(GEO, SYSID)
    for _ in range(300):
        for msg in dec.decode(corrupt(rng, good)):
            ap.handle(msg, state, False)
        # No stall: a good frame right after garbage is decoded.
        after = dec.decode(good[0])
        assert [type(m).__name__ for m in after] == ["HeartbeatIn"]
        cmd, _ = ap.control(state)
        prev, state = state, step(state, cmd, 0.1, ap.model(), WORLD)
        ap.after_step(prev, state, False)
        values = [state.east_m, state.north_m, state.up_m, state.heading_rad, state.energy_j]
        assert all(map(math.isfinite, values))
    assert dec.rejected > 50
    assert {"bad CRC", "truncated frame", "unknown message id"} <= set(dec.rejections)
    assert set(dec.rejections) & {"setpoint: non-finite position", "setpoint: non-finite velocity",
                                  "setpoint: non-finite yaw", "setpoint: non-finite yaw rate"}
    assert ap.model().max_speed_m_s == pytest.approx(CITY.uavs[0].max_speed_m_s)
    del enc


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_arbitrary_bytes_are_decoded_or_rejected(data):
    dec = Decoder(GEO, SYSID)
    out = dec.decode(data)
    assert all(type(m).__name__ != "" for m in out)
    assert dec.decode(valid_frames()[0])[-1].__class__.__name__ == "HeartbeatIn"


def test_encoder_frames_parse_back_with_our_conventions():
    from sim_bridge.telemetry import Snapshot
    from sim_bridge.messages import LandedState, SystemStatus
    uav = CITY.uavs[0]
    st_ = VehicleState(12.5, 300.0, 200.0, 65.0, math.radians(30.0), speed_m_s=8.0,
                       yaw_rate_rad_s=0.1, climb_rate_m_s=0.5, energy_j=1000.0, power_w=130.0,
                       solar_w=70.0, sunlit=True)
    snap = Snapshot(12.5, 12.5, 1e9, st_, FlightMode.GUIDED, True, LandedState.IN_AIR,
                    SystemStatus.ACTIVE, Home(uav.start.east_m, uav.start.north_m, 0.0),
                    battery_report(1000.0, 36000.0, 130.0, 70.0, 500.0, 6.0, 22.2, 15.0),
                    False, 0, 0)
    enc = Encoder(GEO, SYSID)
    rx = mavlink.MAVLink(None)
    got = {}
    for mid in MsgId:
        for f in enc.stream(mid, snap):
            m = rx.parse_char(f)
            got.setdefault(m.get_type(), []).append(m)
    hb = got["HEARTBEAT"][0]
    assert hb.custom_mode == 4 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    lpn = got["LOCAL_POSITION_NED"][0]
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((200.0, 300.0, -65.0))
    assert lpn.vx == pytest.approx(8.0 * math.sin(math.radians(30.0)), abs=1e-5)
    att = got["ATTITUDE"][0]
    assert att.yaw == pytest.approx(math.radians(60.0), abs=1e-6)
    assert att.yawspeed == pytest.approx(-0.1, abs=1e-6)
    gpi = got["GLOBAL_POSITION_INT"][0]
    assert gpi.hdg == 6000 and gpi.relative_alt == 65000
    e, n = GEO.to_local(gpi.lat * 1e-7, gpi.lon * 1e-7)
    assert (e, n) == pytest.approx((300.0, 200.0), abs=0.02)
    names = {m.name: m.value for m in got["NAMED_VALUE_FLOAT"]}
    assert names == {"SOLAR_W": pytest.approx(70.0), "SUNLIT": 1.0, "BLDG_HITS": 0.0,
                     "IN_BLDG": 0.0}
    bat = got["BATTERY_STATUS"][0]
    assert bat.current_battery * bat.voltages[0] * 1e-5 == pytest.approx(60.0, rel=0.01)
    assert bat.energy_consumed == 5
    assert got["SYSTEM_TIME"][0].time_unix_usec == 10 ** 15
    seqs = [m.get_seq() for ms in got.values() for m in ms]
    assert len(set(seqs)) == len(seqs)
    assert np.all(np.isfinite([lpn.x, lpn.y, lpn.z]))


# --- the emulator's tick pipeline is the shared vehicle step ------------------------------------

def test_emulator_ticks_are_the_shared_step(tmp_path):
    """Driving the in-process Emulator (real UDP link to a local socket) gives exactly the states
    that `autonomy.vehicle.step` gives for the same commands: one physics for both harnesses."""
    import socket

    from autonomy.vehicle import UnicycleCommand
    from sim_bridge.emulator import Emulator, EmulatorConfig

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    config = EmulatorConfig(uav_id=IN_SUN, sysid=SYSID, scenario=CITY,
                            mavlink_url=f"udpout:127.0.0.1:{sink.getsockname()[1]}")
    emu = Emulator(config, SimClock(0.0, 1.0), WORLD)
    emu.open()
    try:
        emu.boot(0.0)
        mav = client()
        for msg in (mavlink.MAVLink_command_long_message(SYSID, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0),
                    mavlink.MAVLink_command_long_message(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)):
            emu.receive(0, msg.pack(mav))
            mav.seq += 1
        assert emu.autopilot.armed
        # Climb by a velocity target, then fly a constant (v, omega) arc.
        reference = emu.state
        model = emu.autopilot.model()
        for k in range(150):
            vz = -2.0 if k < 30 else 0.0
            sp = setpoint_local(mavlink.MAV_FRAME_BODY_NED, MASK_VEL_YAW_RATE,
                                vel=(0.0 if k < 30 else 7.0, 0.0, vz), yaw_rate=-0.25)
            emu.receive(0, sp.pack(mav))
            mav.seq = (mav.seq + 1) % 256
            emu.tick()
            cmd = UnicycleCommand(0.0 if k < 30 else 7.0, 0.25, -vz)
            reference = step(reference, cmd, config.dt_s, model, WORLD)
            assert emu.state == reference
        assert emu.state.up_m == pytest.approx(60.0 * 0.1, abs=1e-9)
        assert emu.state.energy_j < CITY.uavs[IN_SUN].start_energy_j
    finally:
        emu.close()
        sink.close()


def test_mission_enums_match_pymavlink():
    from sim_bridge.messages import MissionResult, MissionState
    for r in MissionResult:
        assert getattr(mavlink, f"MAV_MISSION_{r.name}") == r.value
    for s in MissionState:
        assert getattr(mavlink, f"MISSION_STATE_{s.name}") == s.value
