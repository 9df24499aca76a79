"""Typed messages between the MAVLink codec and the autopilot (no MAVLink in here).

Everything is in our frames: local east/north/up metres around the scenario origin, headings
counter-clockwise from east, yaw rates counter-clockwise positive. `mavlink_codec` is the only
module that converts these to and from MAVLink's NED / clockwise conventions.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum


class FlightMode(IntEnum):
    """The ArduCopter custom_mode numbers this emulator flies (ArduCopter/mode.h)."""

    STABILIZE = 0
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17


# Every ArduCopter mode number (ArduCopter/mode.h, Mode::Number), for the refusal texts: a mode
# ArduCopter has but this emulator cannot fly is refused as by a build without it.
ARDUCOPTER_MODE_NAMES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
    22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE",
    27: "AUTO_RTL", 28: "TURTLE",
}
SMART_RTL_MODE = 21


class MissionType(IntEnum):
    """MAV_MISSION_TYPE."""

    MISSION = 0
    FENCE = 1
    RALLY = 2
    ALL = 255


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT (the `type` of MISSION_ACK)."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


class MissionState(IntEnum):
    """MISSION_STATE (MISSION_CURRENT.mission_state)."""

    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    COMPLETE = 5


class LandedState(IntEnum):
    """MAV_LANDED_STATE."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class SystemStatus(IntEnum):
    """MAV_STATE."""

    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6


class Result(IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """MAV_SEVERITY."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


class Cmd(IntEnum):
    """MAV_CMD values the autopilot implements."""

    NAV_WAYPOINT = 16
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    DO_CHANGE_SPEED = 178
    DO_SET_MISSION_CURRENT = 224
    MISSION_START = 300
    COMPONENT_ARM_DISARM = 400
    GET_MESSAGE_INTERVAL = 510
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520


class TargetFrame(Enum):
    """How a setpoint's position / velocity are to be read (after NED -> ENU conversion).

    LOCAL: east/north/up around the scenario origin. LOCAL_OFFSET: east/north/up offset from the
    current position. BODY: forward/left/up, velocities in the body-yaw frame. BODY_OFFSET:
    forward/left/up offset from the current position. GLOBAL: already converted to LOCAL by the
    codec (lat/lon via the scenario origin). UNSUPPORTED: any other MAV_FRAME (stops the vehicle).
    """

    LOCAL = "local"
    LOCAL_OFFSET = "local_offset"
    BODY = "body"
    BODY_OFFSET = "body_offset"
    UNSUPPORTED = "unsupported"


@dataclass(frozen=True)
class Sender:
    sysid: int
    compid: int


# --- decoded inbound messages -----------------------------------------------------------------

@dataclass(frozen=True)
class HeartbeatIn:
    sender: Sender
    mav_type: int


@dataclass(frozen=True)
class CommandIn:
    sender: Sender
    target_system: int
    target_component: int
    command: int
    params: tuple[float, float, float, float, float, float, float]
    is_int: bool = False      # COMMAND_INT (params 5/6 are then integer x/y)


@dataclass(frozen=True)
class SetModeIn:
    sender: Sender
    target_system: int
    base_mode: int
    custom_mode: int


@dataclass(frozen=True)
class SetpointIn:
    """SET_POSITION_TARGET_* after the type-mask decoding: a part is None when ignored.

    ArduCopter's rule: a part counts as ignored if ANY of its x/y/z ignore bits is set.
    """

    sender: Sender
    target_system: int
    target_component: int
    frame: TargetFrame
    position_m: tuple[float, float, float] | None      # (east|forward, north|left, up)
    velocity_m_s: tuple[float, float, float] | None
    has_accel: bool
    heading_rad: float | None          # absolute (LOCAL) or relative to current (BODY frames)
    yaw_rate_rad_s: float | None       # counter-clockwise positive


@dataclass(frozen=True)
class ParamRequestListIn:
    sender: Sender
    target_system: int


@dataclass(frozen=True)
class ParamRequestReadIn:
    sender: Sender
    target_system: int
    name: str
    index: int


@dataclass(frozen=True)
class ParamSetIn:
    sender: Sender
    target_system: int
    name: str
    value: float


@dataclass(frozen=True)
class MissionRequestListIn:
    sender: Sender
    target_system: int
    mission_type: int


@dataclass(frozen=True)
class MissionItem:
    """One stored mission item. The wire values (frame, x, y, z) are kept as received so a
    download returns exactly what was uploaded; the codec adds the local position: east/north
    None when lat/lon are both 0 (ArduPilot: "here"), up_m above home."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    autocontinue: int
    east_m: float | None
    north_m: float | None
    up_m: float


@dataclass(frozen=True)
class MissionCountIn:
    sender: Sender
    target_system: int
    target_component: int
    count: int
    mission_type: int


@dataclass(frozen=True)
class MissionItemIn:
    """MISSION_ITEM_INT (or the float MISSION_ITEM, converted). `problem` is the
    MAV_MISSION_RESULT the codec found converting it (bad frame, bad value), else None."""

    sender: Sender
    target_system: int
    target_component: int
    seq: int
    mission_type: int
    current: int
    item: MissionItem | None
    problem: int | None = None


@dataclass(frozen=True)
class MissionRequestIn:
    sender: Sender
    target_system: int
    target_component: int
    seq: int
    mission_type: int
    is_int: bool           # MISSION_REQUEST_INT (else the deprecated MISSION_REQUEST)


@dataclass(frozen=True)
class MissionClearAllIn:
    sender: Sender
    target_system: int
    target_component: int
    mission_type: int


@dataclass(frozen=True)
class MissionSetCurrentIn:
    sender: Sender
    target_system: int
    target_component: int
    seq: int


@dataclass(frozen=True)
class TimesyncIn:
    sender: Sender
    tc1: int
    ts1: int


@dataclass(frozen=True)
class IgnoredIn:
    """A valid message this autopilot does not act on (counted, not an error)."""

    sender: Sender
    name: str


@dataclass(frozen=True)
class RejectedIn:
    """A frame or message that was refused: bad CRC, truncated, garbage, unknown id, bad field."""

    reason: str


Inbound = (HeartbeatIn | CommandIn | SetModeIn | SetpointIn | ParamRequestListIn
           | ParamRequestReadIn | ParamSetIn | MissionRequestListIn | MissionCountIn
           | MissionItemIn | MissionRequestIn | MissionClearAllIn | MissionSetCurrentIn
           | TimesyncIn | IgnoredIn | RejectedIn)


# --- outbound replies / events (telemetry streams are built from a Snapshot) --------------------

@dataclass(frozen=True)
class CommandAckOut:
    command: int
    result: Result
    target: Sender


@dataclass(frozen=True)
class StatusTextOut:
    severity: Severity
    text: str


@dataclass(frozen=True)
class ParamValueOut:
    name: str
    value: float
    param_type: int
    count: int
    index: int


@dataclass(frozen=True)
class MessageIntervalOut:
    message_id: int
    interval_us: int


@dataclass(frozen=True)
class SendMessageOut:
    """Send one instance of a telemetry / info message now (REQUEST_MESSAGE)."""

    message_id: int


@dataclass(frozen=True)
class MissionCountOut:
    target: Sender
    mission_type: int
    count: int = 0


@dataclass(frozen=True)
class MissionAckOut:
    target: Sender
    result: MissionResult
    mission_type: int


@dataclass(frozen=True)
class MissionRequestOut:
    """MISSION_REQUEST_INT: send item `seq` of an upload."""

    target: Sender
    seq: int
    mission_type: int


@dataclass(frozen=True)
class MissionItemOut:
    """A stored item for a download; `as_int` picks MISSION_ITEM_INT or MISSION_ITEM."""

    target: Sender
    seq: int
    item: MissionItem
    current: bool
    mission_type: int
    as_int: bool = True


@dataclass(frozen=True)
class MissionCurrentOut:
    """MISSION_CURRENT now (the answer to MISSION_SET_CURRENT, or a change of item)."""

    seq: int


@dataclass(frozen=True)
class MissionItemReachedOut:
    seq: int


@dataclass(frozen=True)
class TimesyncOut:
    tc1: int
    ts1: int


Outbound = (CommandAckOut | StatusTextOut | ParamValueOut | MessageIntervalOut | SendMessageOut
            | MissionCountOut | MissionAckOut | MissionRequestOut | MissionItemOut
            | MissionCurrentOut | MissionItemReachedOut | TimesyncOut)
