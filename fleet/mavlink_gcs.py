"""THE MAVLink codec of the ground-station side (the fleet recorder): telemetry bytes -> typed
telemetry records.

Only decoding: the recorder listens to each autopilot's GCS link and never commands. All the
MAVLink conventions the recorder meets live here: NED positions and velocities, yaw clockwise
from north, milli-/centi-units, the battery voltage curve, and the emulator's NAMED_VALUE_FLOAT
names. Everything leaves this module in sunpatrol's frame (east/north/up metres, heading
counter-clockwise from east).

pymavlink is the parser. Each sender address gets its own parser (UDP datagrams of different
vehicles must not share a half-parsed frame); anything pymavlink refuses or cannot make sense
of is counted by reason, never raised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.telemetry import EMPTY_VOLTAGE_FRACTION

HALF_PI = 0.5 * math.pi
TWO_PI = 2.0 * math.pi
AUTOPILOT_COMPID = 1
# MAV_BATTERY_CHARGE_STATE_EMERGENCY: the battery is empty (the emulator sends it at Q = 0).
CHARGE_STATE_EMERGENCY = 4
UINT16_MAX = 0xFFFF
MAX_SOURCES = 1024      # sender addresses tracked at once: a port scan cannot grow memory


def yaw_to_heading(yaw_rad: float) -> float:
    """MAVLink yaw (clockwise from north) -> heading counter-clockwise from east, [-pi, pi)."""
    return (HALF_PI - yaw_rad + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True)
class Position:
    sysid: int
    boot_s: float
    east_m: float
    north_m: float
    up_m: float
    vel_east_m_s: float
    vel_north_m_s: float


@dataclass(frozen=True)
class Attitude:
    sysid: int
    boot_s: float
    heading_rad: float
    yaw_rate_rad_s: float       # counter-clockwise positive, as the unicycle's omega


@dataclass(frozen=True)
class Battery:
    sysid: int
    voltage_v: float | None     # None: not reported
    remaining_pct: float | None
    consumed_j: float | None    # propulsion energy drawn since boot (100 J resolution)
    empty: bool


@dataclass(frozen=True)
class NamedValue:
    sysid: int
    boot_s: float
    name: str
    value: float


@dataclass(frozen=True)
class SystemTime:
    sysid: int
    unix_s: float               # on a SITL run: the run's epoch + sim seconds
    boot_s: float


@dataclass(frozen=True)
class Heartbeat:
    sysid: int
    custom_mode: int
    armed: bool


@dataclass(frozen=True)
class StatusText:
    sysid: int
    severity: int
    text: str


Telemetry = Position | Attitude | Battery | NamedValue | SystemTime | Heartbeat | StatusText


def energy_from_voltage_j(voltage_v: float, nominal_v: float, capacity_j: float) -> float:
    """Invert the emulator's linear discharge curve (sim_bridge.telemetry.battery_report):
    V = V_nom (f + (1 - f) soc). Resolution: 1 mV of V_nom (1 - f), ~0.02 % of capacity."""
    soc = (voltage_v / nominal_v - EMPTY_VOLTAGE_FRACTION) / (1.0 - EMPTY_VOLTAGE_FRACTION)
    return capacity_j * min(1.0, max(0.0, soc))


class GcsDecoder:
    """Datagrams from any number of autopilots -> typed telemetry. Thread-compatible (one
    caller at a time)."""

    def __init__(self) -> None:
        self._parsers: dict[object, mavlink.MAVLink] = {}
        self.accepted = 0
        self.rejections: dict[str, int] = {}

    def _reject(self, reason: str) -> None:
        self.rejections[reason] = self.rejections.get(reason, 0) + 1

    @property
    def rejected(self) -> int:
        return sum(self.rejections.values())

    def _parser(self, source: object) -> mavlink.MAVLink:
        parser = self._parsers.get(source)
        if parser is None:
            if len(self._parsers) >= MAX_SOURCES:
                self._parsers.clear()
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            self._parsers[source] = parser
        return parser

    def decode(self, data: bytes, source: object = None) -> list[Telemetry]:
        parser = self._parser(source)
        try:
            messages = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises assorted types on garbage
            self._reject("unparseable")
            self._parsers.pop(source, None)
            return []
        out: list[Telemetry] = []
        for m in messages:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self._reject("bad_data")
                continue
            if m.get_srcComponent() != AUTOPILOT_COMPID:
                continue        # another component (a companion's own heartbeat): not telemetry
            try:
                item = self._convert(kind, m)
            except (ValueError, TypeError, OverflowError):
                self._reject(f"bad_{kind.lower()}")
                continue
            if item is not None:
                self.accepted += 1
                out.append(item)
        return out

    def _convert(self, kind: str, m) -> Telemetry | None:
        sysid = m.get_srcSystem()
        if kind == "LOCAL_POSITION_NED":
            values = (m.x, m.y, m.z, m.vx, m.vy)
            if not all(math.isfinite(v) for v in values):
                raise ValueError("non-finite position")
            return Position(sysid, m.time_boot_ms * 1e-3, float(m.y), float(m.x), float(-m.z),
                            float(m.vy), float(m.vx))
        if kind == "ATTITUDE":
            if not (math.isfinite(m.yaw) and math.isfinite(m.yawspeed)):
                raise ValueError("non-finite attitude")
            return Attitude(sysid, m.time_boot_ms * 1e-3, yaw_to_heading(m.yaw), -float(m.yawspeed))
        if kind == "BATTERY_STATUS":
            v_mv = m.voltages[0]
            voltage = None if v_mv in (UINT16_MAX, 0) else v_mv * 1e-3
            pct = None if m.battery_remaining < 0 else float(m.battery_remaining)
            consumed = None if m.energy_consumed < 0 else m.energy_consumed * 100.0   # hJ
            return Battery(sysid, voltage, pct, consumed,
                           m.charge_state == CHARGE_STATE_EMERGENCY)
        if kind == "NAMED_VALUE_FLOAT":
            name = m.name if isinstance(m.name, str) else m.name.decode("ascii", "replace")
            if not math.isfinite(m.value):
                raise ValueError("non-finite value")
            return NamedValue(sysid, m.time_boot_ms * 1e-3, name.rstrip("\0"), float(m.value))
        if kind == "SYSTEM_TIME":
            if m.time_unix_usec == 0:
                return None     # the autopilot has no time yet
            return SystemTime(sysid, m.time_unix_usec * 1e-6, m.time_boot_ms * 1e-3)
        if kind == "HEARTBEAT":
            return Heartbeat(sysid, int(m.custom_mode),
                             bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
        if kind == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
            return StatusText(sysid, int(m.severity), text.rstrip("\0"))
        return None


SETPOINT_MESSAGES = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
_MAVLINK2_MAGIC, _MAVLINK1_MAGIC = 0xFD, 0xFE
_SIGNED = 0x01


def tlog_frames(path) -> list[tuple[float, bytes]]:
    """MAVProxy .tlog: (time in Unix seconds, frame) pairs; a truncated tail is dropped."""
    data = open(path, "rb").read()
    out = []
    i = 0
    while i + 9 <= len(data):
        stamp = int.from_bytes(data[i:i + 8], "big") * 1e-6
        magic = data[i + 8]
        if magic == _MAVLINK2_MAGIC and i + 11 <= len(data):
            size = 12 + data[i + 9] + (13 if data[i + 10] & _SIGNED else 0)
        elif magic == _MAVLINK1_MAGIC:
            size = 8 + data[i + 9]
        else:
            break       # not a frame boundary: the rest cannot be trusted
        frame = data[i + 8:i + 8 + size]
        if len(frame) < size:
            break
        out.append((stamp, frame))
        i += 8 + size
    return out


def setpoint_times_from_tlog(path) -> list[float]:
    """Times (the tlog's, Unix seconds of the run's sim clock) of the setpoints the vehicle
    accepted from its companion computer."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    times = []
    for stamp, frame in tlog_frames(path):
        try:
            messages = parser.parse_buffer(frame) or []
        except Exception:  # noqa: BLE001 - a damaged frame in a log is skipped, not fatal
            continue
        if any(m.get_type() in SETPOINT_MESSAGES for m in messages):
            times.append(stamp)
    return times
