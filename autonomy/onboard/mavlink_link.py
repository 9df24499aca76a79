"""THE one module on the companion side that encodes and decodes MAVLink (MAVLink 2, the
ardupilotmega dialect). Everything else sees the typed objects below, in the local
east/north/up frame of the scenario with headings counter-clockwise from east; the NED / yaw /
lat-lon conversions happen only here.

Position comes from GLOBAL_POSITION_INT (lat/lon converted around the scenario's geographic
origin; relative_alt is height above home = ground), heading from ATTITUDE.yaw. Using the
global position, not LOCAL_POSITION_NED, keeps the frame right on a real ArduCopter, whose
local origin is wherever its EKF started.

Commands follow MAVSDK's rules: COMMAND_LONG, wait `timeout` for the matching COMMAND_ACK,
resend up to `retries` times with the `confirmation` field counting up; IN_PROGRESS restarts
the wait; any other result is final. Each resend waits longer (x BACKOFF_FACTOR, at most
BACKOFF_MAX_FACTOR x `timeout`): on a lossy or congested link the ACK of the first try may
still be on its way, and resending at a fixed rate only adds to the load. Resends are
counted (`retries_sent`) so a lossy link shows in the figures.

Signing (`signing=`, autonomy.mavlink_signing): every frame sent is signed; every frame
received must carry a good signature with a growing timestamp per stream, checked by our own
verifier on a parser object of its own, never by pymavlink's check (it records a forged
frame's timestamp before it compares the signature).
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autonomy.errors import UserError
from autonomy.mavlink_signing import LinkSigning
from autonomy.mavlink_url import URL_SCHEMES, check_url, serial_device  # noqa: F401 (re-exported)
from autonomy.scenario import GeoOrigin

WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
HALF_PI = 0.5 * math.pi
MAX_HEIGHT_MM = 100_000_000   # 100 km above home: anything higher is a broken report
MAX_DEPTH_MM = 10_000_000      # 10 km below home
MAX_DISTANCE_M = 1e7           # from the scenario origin (as the emulator's setpoint limit)
MAX_MESSAGES_PER_POLL = 512   # a flood of input cannot starve the control loop
BACKOFF_FACTOR = 1.5          # each resend of a command waits this much longer for its ACK ...
BACKOFF_MAX_FACTOR = 4.0      # ... but never more than this many times the configured wait
# Autopilot heartbeats are told apart from GCS / companion / gimbal ones by type.
_NOT_AUTOPILOT_TYPES = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                        mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB,
                        mavlink.MAV_TYPE_CAMERA}


class FlightMode(IntEnum):
    """ArduCopter custom_mode numbers used by the service."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9


class Result(IntEnum):
    """MAV_RESULT, plus TIMEOUT for no ACK after every retry."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    TIMEOUT = -1


class Command(IntEnum):
    NAV_RETURN_TO_LAUNCH = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
    NAV_LAND = mavlink.MAV_CMD_NAV_LAND
    NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
    DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
    COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


class Stream(IntEnum):
    """Message ids the service asks for with SET_MESSAGE_INTERVAL."""

    SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
    ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
    GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    BATTERY_STATUS = mavlink.MAVLINK_MSG_ID_BATTERY_STATUS
    EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE


@dataclass(frozen=True)
class AutopilotHeartbeat:
    sysid: int
    compid: int
    mode: int               # custom_mode (FlightMode value on ArduCopter)
    armed: bool
    system_status: int


@dataclass(frozen=True)
class PositionReport:
    east_m: float
    north_m: float
    up_m: float             # above home (ground)
    vel_east_m_s: float
    vel_north_m_s: float
    climb_m_s: float


@dataclass(frozen=True)
class AttitudeReport:
    heading_rad: float      # counter-clockwise from east
    yaw_rate_rad_s: float   # counter-clockwise positive


@dataclass(frozen=True)
class BatteryReport:
    remaining_pct: float | None


@dataclass(frozen=True)
class LandedReport:
    on_ground: bool


@dataclass(frozen=True)
class SunlitReport:
    """The emulator's NAMED_VALUE_FLOAT "SUNLIT" (a real vehicle does not send it)."""

    sunlit: bool


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


Inbound = (AutopilotHeartbeat | PositionReport | AttitudeReport | BatteryReport | LandedReport
           | SunlitReport | CommandAck | StatusText)


class LocalFrame:
    """WGS-84 lat/lon <-> local east/north metres around the scenario origin (a tangent-plane
    approximation, centimetre-true over a few km)."""

    def __init__(self, origin: GeoOrigin) -> None:
        self.origin = origin
        lat = math.radians(origin.lat_deg)
        w = 1.0 - WGS84_E2 * math.sin(lat) ** 2
        self.m_per_deg_lat = math.radians(1.0) * WGS84_A_M * (1.0 - WGS84_E2) / w ** 1.5
        self.m_per_deg_lon = math.radians(1.0) * WGS84_A_M / math.sqrt(w) * math.cos(lat)

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return ((lon_deg - self.origin.lon_deg) * self.m_per_deg_lon,
                (lat_deg - self.origin.lat_deg) * self.m_per_deg_lat)


def yaw_to_heading(yaw_rad: float) -> float:
    return (HALF_PI - yaw_rad + math.pi) % (2.0 * math.pi) - math.pi


class MavlinkLink:
    """One MAVLink connection to the autopilot (sockets by pymavlink's mavutil, so URLs mean
    what they mean to MAVProxy). Not thread-safe: the service's control loop owns it."""

    def __init__(self, url: str, origin: GeoOrigin, *, companion_compid: int,
                 companion_sysid: int | None = None, autopilot_sysid: int | None = None,
                 signing: LinkSigning | None = None,
                 wall_s: Callable[[], float] = time.monotonic,
                 sleep_s: Callable[[float], None] = time.sleep) -> None:
        check_url(url)
        self.url = url
        self.frame = LocalFrame(origin)
        self.companion_compid = companion_compid
        self.companion_sysid = companion_sysid
        self.autopilot_sysid = autopilot_sysid
        self.autopilot_compid = 1
        self.wall_s = wall_s
        self.sleep_s = sleep_s
        self._pending: list[Inbound] = []
        self.signing = signing
        # Outlives reopen(): a replay must not pass because the socket was reopened.
        self.verifier = signing.verifier() if signing is not None else None
        self.signing_rejections: dict[str, int] = {}
        self.bad_frames = 0
        self.received = 0
        self.sent = 0
        self.retries_sent = 0        # command resends after a missing ACK, over the link's life
        self.last_retries = 0        # resends of the last command
        self._boot_wall_s = wall_s()
        self.conn = None
        self.open()

    # --- connection -------------------------------------------------------------------------
    def open(self) -> None:
        sysid = self.companion_sysid or self.autopilot_sysid or 1
        serial = serial_device(self.url)
        # A serial URL is DEVICE,BAUD (autonomy.mavlink_url); mavutil takes the two apart.
        device, baud = serial if serial is not None else (self.url, 115200)
        try:
            self.conn = mavutil.mavlink_connection(
                device, baud=baud, source_system=sysid, source_component=self.companion_compid,
                dialect="ardupilotmega", autoreconnect=True)
        except (OSError, ValueError) as exc:
            raise UserError(f"cannot open MAVLink link {self.url!r}: {exc}") from None
        # mavutil packs MAVLink 1 unless MAVLINK20 is in the environment (and swaps its packer
        # only when it parses, which this link never asks it to): pack MAVLink 2 always, the
        # only version that can be signed.
        self.conn.mav = mavlink.MAVLink(self.conn, srcSystem=sysid,
                                        srcComponent=self.companion_compid)
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False
        self.conn.mav.robust_parsing = True
        # Inbound bytes go through a parser of their own: conn.mav holds the signing key for
        # sending, and pymavlink would run its own (flawed) signature check on what it parses.
        self._rx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=self.companion_compid)
        self._rx.robust_parsing = True
        if self.signing is not None:
            self.signing.apply_outgoing(self.conn.mav)

    def reopen(self) -> bool:
        """Close and open the socket again (a TCP peer that went away, a udpout whose route
        changed). False if it cannot be opened now; try again later."""
        self.close()
        try:
            self.open()
        except UserError:
            return False
        return True

    def close(self) -> None:
        if self.signing is not None:
            self.signing.clock.persist()
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None

    def _adopt(self, hb: AutopilotHeartbeat) -> None:
        """Talk to this autopilot from now on (its sysid is ours too unless configured)."""
        self.autopilot_sysid = hb.sysid
        self.autopilot_compid = hb.compid
        if self.companion_sysid is None and self.conn is not None:
            self.conn.mav.srcSystem = hb.sysid

    # --- inbound ----------------------------------------------------------------------------
    def poll(self) -> list[Inbound]:
        out, self._pending = self._pending, []
        if self.conn is None:
            return out
        datagram = self.url.startswith("udp")
        for _ in range(MAX_MESSAGES_PER_POLL):
            try:
                data = self.conn.recv(4096)
            except OSError:
                break
            if not data:
                break
            if isinstance(data, str):
                data = data.encode("latin-1")
            out.extend(self.decode(data, datagram))
        return out

    def decode(self, data: bytes, datagram: bool) -> list[Inbound]:
        """The typed messages in `data` (one datagram, or a chunk of a TCP stream); what is
        not a good frame from the autopilot is counted in `bad_frames` and dropped."""
        mav = self._rx
        out: list[Inbound] = []
        try:
            msgs = mav.parse_buffer(bytearray(data)) or []
        except (mavlink.MAVError, ValueError, TypeError, IndexError, struct.error):
            self.bad_frames += 1
            _reset_parser(mav)
            return out
        if datagram and mav.buf_len() > 0:
            # A datagram holds whole frames: a frame cut at its end will never be
            # completed, and waiting for it would swallow the next good frames.
            self.bad_frames += 1
            _reset_parser(mav)
        for m in msgs:
            typed = self._convert(m)
            if typed is not None:
                out.append(typed)
        return out

    def _convert(self, m) -> Inbound | None:
        kind = m.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            self.bad_frames += 1
            return None
        if self.verifier is not None:
            why = self.verifier.check(m.get_msgbuf())
            if why is not None:
                self.bad_frames += 1
                self.signing_rejections[why] = self.signing_rejections.get(why, 0) + 1
                return None
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if kind == "HEARTBEAT":
            if m.type in _NOT_AUTOPILOT_TYPES or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return None
            if self.autopilot_sysid is not None and src != self.autopilot_sysid:
                return None
            hb = AutopilotHeartbeat(src, comp, int(m.custom_mode),
                                    bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                                    int(m.system_status))
            if self.autopilot_sysid is None or comp != self.autopilot_compid:
                self._adopt(hb)
            self.received += 1
            return hb
        if self.autopilot_sysid is None or src != self.autopilot_sysid:
            return None
        self.received += 1
        try:
            return self._typed(kind, m)
        except (ValueError, TypeError, OverflowError):
            self.bad_frames += 1
            return None

    def _typed(self, kind: str, m) -> Inbound | None:
        if kind == "GLOBAL_POSITION_INT":
            # Out of the world: found by fuzzing (INT32 limits); never a state to fly from.
            if abs(m.lat) > 900_000_000 or abs(m.lon) > 1_800_000_000:
                raise ValueError("GLOBAL_POSITION_INT: lat/lon out of range")
            if not -MAX_DEPTH_MM <= m.relative_alt <= MAX_HEIGHT_MM:
                raise ValueError("GLOBAL_POSITION_INT: relative_alt out of range")
            east, north = self.frame.to_local(m.lat * 1e-7, m.lon * 1e-7)
            values = (east, north, m.relative_alt * 1e-3)
            if not all(map(math.isfinite, values)):
                return None
            if max(abs(east), abs(north)) > MAX_DISTANCE_M:
                raise ValueError("GLOBAL_POSITION_INT: position too far from the origin")
            return PositionReport(east, north, m.relative_alt * 1e-3, m.vy * 1e-2,
                                  m.vx * 1e-2, -m.vz * 1e-2)
        if kind == "ATTITUDE":
            if not (math.isfinite(m.yaw) and math.isfinite(m.yawspeed)):
                return None
            return AttitudeReport(yaw_to_heading(m.yaw), -m.yawspeed)
        if kind in ("SYS_STATUS", "BATTERY_STATUS"):
            pct = m.battery_remaining
            if pct > 100:       # int8: -1 is "unknown", 101-127 is nothing (found by fuzzing)
                raise ValueError(f"{kind}: battery_remaining {pct} %")
            return BatteryReport(None if pct < 0 else float(pct))
        if kind == "EXTENDED_SYS_STATE":
            return LandedReport(m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND)
        if kind == "NAMED_VALUE_FLOAT":
            name = m.name if isinstance(m.name, str) else m.name.decode("ascii", "replace")
            if name.rstrip("\x00") == "SUNLIT" and math.isfinite(m.value):
                return SunlitReport(m.value > 0.5)
            return None
        if kind == "COMMAND_ACK":
            return CommandAck(int(m.command), int(m.result))
        if kind == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
            return StatusText(int(m.severity), text.rstrip("\x00"))
        return None

    # --- outbound ---------------------------------------------------------------------------
    def _target(self) -> tuple[int, int]:
        return (self.autopilot_sysid or 0, self.autopilot_compid)

    def _send(self, send: Callable, *args) -> None:
        if self.conn is None:
            return
        if self.signing is not None:
            self.conn.mav.signing.timestamp = self.signing.clock.next()
        try:
            send(*args)
            self.sent += 1
        except OSError:
            pass    # no route now: link-loss handling notices the silence, not this

    def send_heartbeat(self, active: bool) -> None:
        state = mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY
        self._send(self.conn.mav.heartbeat_send if self.conn else None,
                   mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                   state)

    def send_velocity(self, vel_east_m_s: float, vel_north_m_s: float, climb_m_s: float,
                      yaw_rate_rad_s: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, velocity + yaw rate (position, acceleration and yaw
        ignored), in LOCAL_NED: world-frame velocity, the same on ArduCopter and the
        emulator."""
        if self.conn is None:
            return
        mask = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        sysid, compid = self._target()
        boot_ms = int((self.wall_s() - self._boot_wall_s) * 1000.0) & 0xFFFFFFFF
        self._send(self.conn.mav.set_position_target_local_ned_send, boot_ms, sysid, compid,
                   mavlink.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0, 0.0,
                   float(vel_north_m_s), float(vel_east_m_s), float(-climb_m_s),
                   0.0, 0.0, 0.0, 0.0, float(-yaw_rate_rad_s))

    def command(self, command: Command, params: tuple[float, ...] = (), *, timeout_s: float,
                retries: int, on_message: Callable[[Inbound], None] | None = None,
                on_wait: Callable[[], None] | None = None) -> Result:
        """COMMAND_LONG until its COMMAND_ACK (MAVSDK's retry rules). Messages that arrive
        meanwhile go to `on_message` (or stay queued for the next poll); `on_wait` is called
        while waiting (the caller's own heartbeat: with resends a command may take seconds,
        longer than the autopilot's GCS failsafe allows silence at a SITL speed-up)."""
        p = (tuple(float(x) for x in params) + (0.0,) * 7)[:7]
        sysid, compid = self._target()
        self.last_retries = 0
        for attempt in range(retries + 1):
            if self.conn is None:
                return Result.TIMEOUT
            if attempt:
                self.retries_sent += 1
                self.last_retries = attempt
            self._send(self.conn.mav.command_long_send, sysid, compid, int(command),
                       min(attempt, 255), *p)
            wait_s = timeout_s * min(BACKOFF_FACTOR ** attempt, BACKOFF_MAX_FACTOR)
            deadline = self.wall_s() + wait_s
            while self.wall_s() < deadline:
                for msg in self.poll():
                    if isinstance(msg, CommandAck) and msg.command == int(command):
                        if msg.result == Result.IN_PROGRESS:
                            deadline = self.wall_s() + wait_s
                            continue
                        try:
                            return Result(msg.result)
                        except ValueError:
                            return Result.FAILED
                    if on_message is not None:
                        on_message(msg)
                    else:
                        self._pending.append(msg)
                if on_wait is not None:
                    on_wait()
                self.sleep_s(0.002)
        return Result.TIMEOUT

    # The commands the service needs, with their parameters spelled out once.
    def set_mode(self, mode: FlightMode, **kw) -> Result:
        return self.command(Command.DO_SET_MODE,
                            (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode)), **kw)

    def arm(self, **kw) -> Result:
        return self.command(Command.COMPONENT_ARM_DISARM, (1.0,), **kw)

    def takeoff(self, altitude_m: float, **kw) -> Result:
        return self.command(Command.NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan,
                                                  float(altitude_m)), **kw)

    def set_message_interval(self, stream: Stream, rate_hz: float, **kw) -> Result:
        return self.command(Command.SET_MESSAGE_INTERVAL, (int(stream), 1e6 / rate_hz), **kw)


def _reset_parser(mav) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False
