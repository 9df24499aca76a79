"""THE MAVLink codec of the autopilot side: bytes <-> typed messages (sim_bridge.messages).

All MAVLink conventions live here and nowhere else: NED frames and clockwise-from-north yaw
(ours: east/north/up, heading counter-clockwise from east), centi-/milli-units, type masks,
lat/lon <-> local metres around the scenario origin, and ArduPilot's parameter encoding.

pymavlink 2.4.50 is the parser. It raises on some malformed input and returns BAD_DATA /
UNKNOWN objects for others; `Decoder` turns both into counted `RejectedIn`s so a hostile or
broken peer can never crash or stall the emulator.

With signing on (autonomy.mavlink_signing), every frame sent is signed, and every inbound
frame must carry a good signature from a stream whose timestamp grows, checked here by our own
verifier before anything else looks at the frame (pymavlink's check is never used).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autonomy.mavlink_signing import LinkSigning, Verifier
from autonomy.scenario import GeoOrigin
from sim_bridge import mission_codec
from sim_bridge.messages import (
    CommandAckOut, CommandIn, FlightMode, HeartbeatIn, IgnoredIn, Inbound, MessageIntervalOut,
    MissionCurrentOut, Outbound, ParamRequestListIn, ParamRequestReadIn,
    ParamSetIn, ParamValueOut, RejectedIn, Sender, SendMessageOut, SetModeIn, SetpointIn,
    StatusTextOut,
    TargetFrame, TimesyncIn, TimesyncOut,
)
from sim_bridge.telemetry import MsgId, Snapshot

# --- geodesy: WGS-84 local tangent plane, good to centimetres over a city (a few km) ---------
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
HALF_PI = 0.5 * math.pi
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class GeoFrame:
    origin: GeoOrigin
    m_per_deg_lat: float = field(init=False)
    m_per_deg_lon: float = field(init=False)

    def __post_init__(self) -> None:
        lat = math.radians(self.origin.lat_deg)
        w = 1.0 - WGS84_E2 * math.sin(lat) ** 2
        meridian = WGS84_A_M * (1.0 - WGS84_E2) / w ** 1.5
        normal = WGS84_A_M / math.sqrt(w)
        object.__setattr__(self, "m_per_deg_lat", math.radians(1.0) * meridian)
        object.__setattr__(self, "m_per_deg_lon", math.radians(1.0) * normal * math.cos(lat))

    def to_latlon(self, east_m: float, north_m: float) -> tuple[float, float]:
        return (self.origin.lat_deg + north_m / self.m_per_deg_lat,
                self.origin.lon_deg + east_m / self.m_per_deg_lon)

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return ((lon_deg - self.origin.lon_deg) * self.m_per_deg_lon,
                (lat_deg - self.origin.lat_deg) * self.m_per_deg_lat)


def heading_to_yaw(heading_rad: float) -> float:
    """Counter-clockwise from east -> MAVLink yaw (clockwise from north) in [-pi, pi)."""
    return (HALF_PI - heading_rad + math.pi) % TWO_PI - math.pi


def yaw_to_heading(yaw_rad: float) -> float:
    return (HALF_PI - yaw_rad + math.pi) % TWO_PI - math.pi


# --- type mask (POSITION_TARGET_TYPEMASK) ------------------------------------------------------
POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11

LOCAL_FRAMES = {
    mavlink.MAV_FRAME_LOCAL_NED: TargetFrame.LOCAL,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED: TargetFrame.LOCAL_OFFSET,
    mavlink.MAV_FRAME_BODY_NED: TargetFrame.BODY,
    mavlink.MAV_FRAME_BODY_OFFSET_NED: TargetFrame.BODY_OFFSET,
}
# GLOBAL_INT frames -> does `alt` count from MSL (True) or from home/ground (False).
GLOBAL_FRAMES_AMSL = {
    mavlink.MAV_FRAME_GLOBAL: True,
    mavlink.MAV_FRAME_GLOBAL_INT: True,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: False,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: False,
    # Ground level is flat at the origin's altitude, so terrain altitude == relative altitude.
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT: False,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: False,
}

UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF
INT32_MAX = 0x7FFFFFFF
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
# ArduPilot sets the geofence health bit whenever no fence is breached (here: no fence at all);
# ground stations read a cleared bit as a breach.
HEALTHY = SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255    # "4.5.0 official", ArduCopter-like
NAMED_SOLAR = b"SOLAR_W"
NAMED_SUNLIT = b"SUNLIT"
NAMED_BLDG = b"BLDG_HITS"
NAMED_IN_BLDG = b"IN_BLDG"
STATUSTEXT_LEN = 50


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return lo if value < 0 else hi
    return max(lo, min(hi, int(round(value))))


class _Sink:
    """pymavlink's MAVLink object wants a file; we only use it to pack and parse."""

    def write(self, buf: bytes) -> None:  # noqa: D401 - never called: we pack, not send
        raise RuntimeError("codec does not write")


def _new_mav(sysid: int, compid: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(_Sink(), srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


class Decoder:
    """Bytes from one link -> typed inbound messages. Counts every rejection by reason."""

    def __init__(self, geo: GeoFrame, own_sysid: int, datagram: bool = True,
                 verifier: Verifier | None = None):
        self.geo = geo
        self.verifier = verifier     # None: signing off, unsigned frames accepted
        self.own_sysid = own_sysid
        self.datagram = datagram     # UDP: each datagram holds whole frames
        self.mav = _new_mav(own_sysid, 1)
        self.rejected = 0
        self.accepted = 0
        self.rejections: dict[str, int] = {}
        self._accepted_frames: list[bytes] = []

    def take_accepted_frames(self) -> list[bytes]:
        """Raw frames decoded since the last call (for the .tlog)."""
        frames, self._accepted_frames = self._accepted_frames, []
        return frames

    def _reject(self, reason: str) -> RejectedIn:
        self.rejected += 1
        self.rejections[reason] = self.rejections.get(reason, 0) + 1
        return RejectedIn(reason)

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def decode(self, data: bytes) -> list[Inbound]:
        out: list[Inbound] = []
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - pymavlink raises assorted errors on bad bytes
            out.append(self._reject(f"parser: {type(exc).__name__}"))
            self._reset_parser()
            return out
        for m in msgs:
            out.append(self._convert(m))
        if self.datagram and self.mav.buf_len() > 0:
            # A datagram ended inside a frame: the rest will never come, and waiting for it
            # would swallow the next good frame.
            out.append(self._reject("truncated frame"))
            self._reset_parser()
        return out

    def _convert(self, m) -> Inbound:
        kind = m.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(m, "reason", "bad data"))
            if "CRC" in reason:
                reason = "bad CRC"
            elif "prefix" in reason:
                reason = "bad prefix"
            elif "length" in reason:
                reason = "bad length"
            return self._reject(reason)
        if self.verifier is not None:
            why = self.verifier.check(m.get_msgbuf())
            if why is not None:
                return self._reject(why)
        if kind.startswith("UNKNOWN"):
            return self._reject("unknown message id")
        sender = Sender(m.get_srcSystem(), m.get_srcComponent())
        try:
            result = self._typed(kind, m, sender)
        except (ValueError, TypeError, OverflowError, UnicodeError) as exc:
            return self._reject(f"{kind}: {exc}")
        if isinstance(result, RejectedIn):
            self.rejected += 1
            self.rejections[result.reason] = self.rejections.get(result.reason, 0) + 1
        else:
            self.accepted += 1
            self._accepted_frames.append(bytes(m.get_msgbuf()))
        return result

    def _typed(self, kind: str, m, sender: Sender) -> Inbound:
        if kind == "HEARTBEAT":
            return HeartbeatIn(sender, m.type)
        if kind == "COMMAND_LONG":
            return CommandIn(sender, m.target_system, m.target_component, m.command,
                             (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6,
                              m.param7))
        if kind == "COMMAND_INT":
            return CommandIn(sender, m.target_system, m.target_component, m.command,
                             (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y),
                              m.z), is_int=True)
        if kind == "SET_MODE":
            return SetModeIn(sender, m.target_system, m.base_mode, m.custom_mode)
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            return self._setpoint(sender, m, LOCAL_FRAMES.get(m.coordinate_frame,
                                                              TargetFrame.UNSUPPORTED),
                                  (m.x, m.y, m.z))
        if kind == "SET_POSITION_TARGET_GLOBAL_INT":
            amsl = GLOBAL_FRAMES_AMSL.get(m.coordinate_frame)
            if amsl is None:
                return self._setpoint(sender, m, TargetFrame.UNSUPPORTED, (0.0, 0.0, 0.0))
            east, north = self.geo.to_local(m.lat_int * 1e-7, m.lon_int * 1e-7)
            up = m.alt - self.geo.origin.alt_m if amsl else m.alt
            # Expressed as LOCAL_NED so the common path below converts it.
            return self._setpoint(sender, m, TargetFrame.LOCAL, (north, east, -up))
        if kind == "PARAM_REQUEST_LIST":
            return ParamRequestListIn(sender, m.target_system)
        if kind == "PARAM_REQUEST_READ":
            return ParamRequestReadIn(sender, m.target_system, _param_name(m.param_id),
                                      m.param_index)
        if kind == "PARAM_SET":
            return ParamSetIn(sender, m.target_system, _param_name(m.param_id), m.param_value)
        if kind in mission_codec.MISSION_MESSAGES:
            return mission_codec.decode(kind, m, sender, self.geo)
        if kind == "TIMESYNC":
            return TimesyncIn(sender, m.tc1, m.ts1)
        return IgnoredIn(sender, kind)

    def _setpoint(self, sender: Sender, m, frame: TargetFrame,
                  pos_ned: tuple[float, float, float]) -> SetpointIn | RejectedIn:
        mask = m.type_mask
        position = velocity = None
        heading = yaw_rate = None
        body = frame in (TargetFrame.BODY, TargetFrame.BODY_OFFSET)
        if not mask & POS_IGNORE:
            x, y, z = pos_ned
            if not all(map(math.isfinite, pos_ned)):
                return RejectedIn("setpoint: non-finite position")
            # NED -> ENU; body frames: forward/right/down -> forward/left/up.
            position = (x, -y, -z) if body else (y, x, -z)
        if not mask & VEL_IGNORE:
            vel = (m.vx, m.vy, m.vz)
            if not all(map(math.isfinite, vel)):
                return RejectedIn("setpoint: non-finite velocity")
            velocity = (m.vx, -m.vy, -m.vz) if body else (m.vy, m.vx, -m.vz)
        has_accel = not mask & ACC_IGNORE
        if not mask & YAW_IGNORE:
            if not math.isfinite(m.yaw):
                return RejectedIn("setpoint: non-finite yaw")
            heading = -m.yaw if body else yaw_to_heading(m.yaw)
        if not mask & YAW_RATE_IGNORE:
            if not math.isfinite(m.yaw_rate):
                return RejectedIn("setpoint: non-finite yaw rate")
            yaw_rate = -m.yaw_rate
        return SetpointIn(sender, m.target_system, m.target_component, frame, position, velocity,
                          has_accel, heading, yaw_rate)


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()


class Encoder:
    """Typed telemetry and replies -> MAVLink 2 frames, for one outgoing stream (own seq).

    The streamed messages are built once and their fields overwritten each time: pymavlink's
    constructors are a large share of the cost at high speed-up.
    """

    def __init__(self, geo: GeoFrame, sysid: int, compid: int = 1,
                 signing: LinkSigning | None = None):
        self.geo = geo
        self.sysid = sysid
        self.mav = _new_mav(sysid, compid)
        self.signing = signing
        if signing is not None:
            signing.apply_outgoing(self.mav)
        self.frames_sent = 0
        self._hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3)
        self._sys = mavlink.MAVLink_sys_status_message(SENSORS, SENSORS, HEALTHY, 0, 0, 0, 0,
                                                       0, 0, 0, 0, 0, 0, 0, 0, 0)
        self._time = mavlink.MAVLink_system_time_message(0, 0)
        self._gps = mavlink.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 100, 100, 0, 0, 12,
                                                        0, 0, 0, 0, 0, 0)
        self._att = mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._lpn = mavlink.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._gpi = mavlink.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0)
        self._hud = mavlink.MAVLink_vfr_hud_message(0.0, 0.0, 0, 0, 0.0, 0.0)
        self._bat = mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX,
            [UINT16_MAX] * 10, 0, 0, 0, 0, 0, 0, [0] * 4, 0, 0)
        self._ext = mavlink.MAVLink_extended_sys_state_message(0, 0)
        # One object per name: pymavlink packs char fields from a private raw copy.
        self._nvf = tuple(mavlink.MAVLink_named_value_float_message(0, name, 0.0)
                          for name in (NAMED_SOLAR, NAMED_SUNLIT, NAMED_BLDG, NAMED_IN_BLDG))
        self._builders = {
            MsgId.HEARTBEAT: self._heartbeat, MsgId.SYS_STATUS: self._sys_status,
            MsgId.SYSTEM_TIME: self._system_time, MsgId.GPS_RAW_INT: self._gps_raw,
            MsgId.ATTITUDE: self._attitude, MsgId.LOCAL_POSITION_NED: self._local_position,
            MsgId.GLOBAL_POSITION_INT: self._global_position, MsgId.VFR_HUD: self._vfr_hud,
            MsgId.BATTERY_STATUS: self._battery, MsgId.AUTOPILOT_VERSION: self._version,
            MsgId.HOME_POSITION: self._home, MsgId.EXTENDED_SYS_STATE: self._ext_state,
            MsgId.NAMED_VALUE_FLOAT: self._named_values,
            MsgId.MISSION_CURRENT: self._mission_current,
        }

    def _pack(self, msg) -> bytes:
        if self.signing is not None:
            self.mav.signing.timestamp = self.signing.clock.next()
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.frames_sent += 1
        return buf

    # --- streams --------------------------------------------------------------------------
    def stream(self, msg_id: MsgId, snap: Snapshot) -> list[bytes]:
        """The frames of one stream message (NAMED_VALUE_FLOAT is four named values)."""
        frame = self._builders[msg_id](snap)
        return frame if isinstance(frame, list) else [frame]

    def _heartbeat(self, s: Snapshot) -> bytes:
        hb = self._hb
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if s.mode == FlightMode.GUIDED:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        else:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if s.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        hb.base_mode = base
        hb.custom_mode = int(s.mode)
        hb.system_status = int(s.system_status)
        return self._pack(hb)

    def _sys_status(self, s: Snapshot) -> bytes:
        m = self._sys
        b = s.battery
        healthy = HEALTHY if b.remaining_pct > 0.0 else HEALTHY & ~mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        m.onboard_control_sensors_health = healthy
        m.voltage_battery = _clamp_int(b.voltage_v * 1000.0, 0, UINT16_MAX - 1)
        m.current_battery = _clamp_int(b.current_a * 100.0, -INT16_MAX, INT16_MAX)
        m.battery_remaining = _clamp_int(b.remaining_pct, 0, 100)
        m.errors_comm = _clamp_int(s.rejected_frames, 0, UINT16_MAX)
        return self._pack(m)

    def _system_time(self, s: Snapshot) -> bytes:
        m = self._time
        m.time_unix_usec = max(0, int(s.unix_time_s * 1e6))
        m.time_boot_ms = _boot_ms(s)
        return self._pack(m)

    def _gps_raw(self, s: Snapshot) -> bytes:
        m = self._gps
        st = s.state
        lat, lon = self.geo.to_latlon(st.east_m, st.north_m)
        m.time_usec = int(round(s.boot_s * 1e6))
        m.lat = int(round(lat * 1e7))
        m.lon = int(round(lon * 1e7))
        m.alt = int(round((self.geo.origin.alt_m + st.up_m) * 1000.0))
        m.vel = _clamp_int(abs(st.speed_m_s) * 100.0, 0, UINT16_MAX - 1)
        course = st.heading_rad if st.speed_m_s >= 0.0 else st.heading_rad + math.pi
        m.cog = _cdeg(course)
        return self._pack(m)

    def _attitude(self, s: Snapshot) -> bytes:
        m = self._att
        st = s.state
        m.time_boot_ms = _boot_ms(s)
        m.yaw = heading_to_yaw(st.heading_rad)
        m.yawspeed = -st.yaw_rate_rad_s
        return self._pack(m)

    def _local_position(self, s: Snapshot) -> bytes:
        m = self._lpn
        st = s.state
        m.time_boot_ms = _boot_ms(s)
        m.x, m.y, m.z = st.north_m, st.east_m, -st.up_m
        m.vx = st.speed_m_s * math.sin(st.heading_rad)
        m.vy = st.speed_m_s * math.cos(st.heading_rad)
        m.vz = -st.climb_rate_m_s
        return self._pack(m)

    def _global_position(self, s: Snapshot) -> bytes:
        m = self._gpi
        st = s.state
        lat, lon = self.geo.to_latlon(st.east_m, st.north_m)
        m.time_boot_ms = _boot_ms(s)
        m.lat = int(round(lat * 1e7))
        m.lon = int(round(lon * 1e7))
        m.alt = int(round((self.geo.origin.alt_m + st.up_m) * 1000.0))
        m.relative_alt = int(round(st.up_m * 1000.0))
        m.vx = _clamp_int(st.speed_m_s * math.sin(st.heading_rad) * 100.0, -INT16_MAX, INT16_MAX)
        m.vy = _clamp_int(st.speed_m_s * math.cos(st.heading_rad) * 100.0, -INT16_MAX, INT16_MAX)
        m.vz = _clamp_int(-st.climb_rate_m_s * 100.0, -INT16_MAX, INT16_MAX)
        m.hdg = _cdeg(st.heading_rad)
        return self._pack(m)

    def _vfr_hud(self, s: Snapshot) -> bytes:
        m = self._hud
        st = s.state
        m.airspeed = m.groundspeed = abs(st.speed_m_s)
        m.heading = _cdeg(st.heading_rad) // 100
        m.throttle = 50 if s.state.up_m > 0.0 else 0
        m.alt = self.geo.origin.alt_m + st.up_m
        m.climb = st.climb_rate_m_s
        return self._pack(m)

    def _battery(self, s: Snapshot) -> bytes:
        m = self._bat
        b = s.battery
        m.voltages[0] = _clamp_int(b.voltage_v * 1000.0, 0, UINT16_MAX - 1)
        m.current_battery = _clamp_int(b.current_a * 100.0, -INT16_MAX, INT16_MAX)
        m.current_consumed = _clamp_int(b.consumed_mah, 0, INT32_MAX)
        m.energy_consumed = _clamp_int(b.consumed_j / 100.0, 0, INT32_MAX)   # hJ
        m.battery_remaining = _clamp_int(b.remaining_pct, 0, 100)
        m.time_remaining = _clamp_int(b.time_remaining_s, 0, INT32_MAX)
        m.charge_state = int(b.charge_state)
        return self._pack(m)

    def _ext_state(self, s: Snapshot) -> bytes:
        m = self._ext
        m.vtol_state = mavlink.MAV_VTOL_STATE_MC
        m.landed_state = int(s.landed)
        return self._pack(m)

    def _named_values(self, s: Snapshot) -> list[bytes]:
        boot_ms = _boot_ms(s)
        values = (s.state.solar_w, 1.0 if s.state.sunlit else 0.0, float(s.building_entries),
                  1.0 if s.in_building else 0.0)
        out = []
        for m, value in zip(self._nvf, values):
            m.time_boot_ms = boot_ms
            m.value = value
            out.append(self._pack(m))
        return out

    def _mission_current(self, s: Snapshot) -> bytes:
        seq, total, state, mode = s.mission
        return self._pack(mission_codec.mission_current(seq, total, int(state), mode))

    def _home(self, s: Snapshot) -> bytes:
        h = s.home
        lat, lon = self.geo.to_latlon(h.east_m, h.north_m)
        msg = mavlink.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((self.geo.origin.alt_m + h.up_m) * 1000.0)),
            h.north_m, h.east_m, -h.up_m, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(round(s.boot_s * 1e6)))
        return self._pack(msg)

    def _version(self, s: Snapshot) -> bytes:
        msg = mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
            self.sysid, [0] * 18)
        return self._pack(msg)

    # --- replies and events ---------------------------------------------------------------
    def reply(self, out: Outbound, snap: Snapshot) -> list[bytes]:
        if isinstance(out, SendMessageOut):
            return self.stream(MsgId(out.message_id), snap)
        if isinstance(out, MissionCurrentOut):
            return [self._pack(mission_codec.current_out(out, snap.mission))]
        msg = mission_codec.encode(out)
        if msg is not None:
            return [self._pack(msg)]
        return [self._reply(out)]

    def _reply(self, out: Outbound) -> bytes:
        if isinstance(out, CommandAckOut):
            return self._pack(mavlink.MAVLink_command_ack_message(
                out.command, int(out.result), 0, 0, out.target.sysid, out.target.compid))
        if isinstance(out, StatusTextOut):
            text = out.text.encode("ascii", errors="replace")[:STATUSTEXT_LEN]
            return self._pack(mavlink.MAVLink_statustext_message(int(out.severity), text, 0, 0))
        if isinstance(out, ParamValueOut):
            # ArduPilot's encoding: the value as a float (a C cast), the real type alongside.
            return self._pack(mavlink.MAVLink_param_value_message(
                out.name.encode("ascii"), float(out.value), out.param_type, out.count,
                out.index))
        if isinstance(out, MessageIntervalOut):
            return self._pack(mavlink.MAVLink_message_interval_message(out.message_id,
                                                                       out.interval_us))
        if isinstance(out, TimesyncOut):
            return self._pack(mavlink.MAVLink_timesync_message(out.tc1, out.ts1))
        raise TypeError(f"not an outbound message: {out!r}")


def _boot_ms(s: Snapshot) -> int:
    return int(round(s.boot_s * 1000.0)) & 0xFFFFFFFF


def _cdeg(heading_rad: float) -> int:
    """Heading (ccw from east) -> compass centidegrees in [0, 35999]."""
    return int(round(math.degrees(HALF_PI - heading_rad) * 100.0)) % 36000


def uses_fastcrc() -> bool:
    """True when pymavlink computes the CRC natively with fastcrc (it picks it at import)."""
    return getattr(mavlink, "mcrf4xx", None) is not None
