"""The mission-protocol half of the codec (sim_bridge.mavlink_codec calls it): MISSION_*
messages <-> the typed messages of sim_bridge.messages, lat/lon (1e7 degrees) and altitude
frames <-> local east/north/up. Kept apart only so no module grows past its budget; nothing
else on this side touches MAVLink mission messages.

Item checks as ArduPilot's AP_Mission::mavlink_int_to_mission_cmd: a position item in a
frame other than GLOBAL / GLOBAL_RELATIVE_ALT / GLOBAL_TERRAIN_ALT (and their _INT forms) is
UNSUPPORTED_FRAME, a latitude or longitude out of range INVALID_PARAM5_X / INVALID_PARAM6_Y;
beyond ArduPilot, the altitude must be finite and within [-10, 1000] m of home, the limits
GUIDED setpoints have here (INVALID_PARAM7).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_bridge.messages import (
    Cmd, IgnoredIn, Inbound, MissionAckOut, MissionClearAllIn, MissionCountIn, MissionCountOut,
    MissionCurrentOut, MissionItem, MissionItemIn, MissionItemOut, MissionItemReachedOut,
    MissionRequestIn, MissionRequestListIn, MissionRequestOut, MissionResult, MissionSetCurrentIn,
    Outbound, Sender,
)

# frame -> does z count from MSL (True) or from home (False). The ground is flat at the
# origin's altitude, so terrain altitude is relative altitude.
POSITION_FRAMES_AMSL = {
    mavlink.MAV_FRAME_GLOBAL: True, mavlink.MAV_FRAME_GLOBAL_INT: True,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: False,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: False,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT: False, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: False,
}
# Items whose x/y/z are a position (RTL's and DO_CHANGE_SPEED's are not read).
POSITION_COMMANDS = {int(Cmd.NAV_WAYPOINT), int(Cmd.NAV_TAKEOFF), int(Cmd.NAV_LAND)}
MAX_LAT_E7 = 900_000_000
MAX_LON_E7 = 1_800_000_000
MIN_UP_M, MAX_UP_M = -10.0, 1000.0
MAX_DISTANCE_M = 1e7
MISSION_MESSAGES = {"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_INT",
                    "MISSION_REQUEST", "MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL",
                    "MISSION_SET_CURRENT", "MISSION_ACK"}


def decode(kind: str, m, sender: Sender, geo) -> Inbound:
    """One decoded pymavlink MISSION_* message -> a typed inbound message."""
    comp = getattr(m, "target_component", 0)
    mission_type = getattr(m, "mission_type", 0)
    if kind == "MISSION_REQUEST_LIST":
        return MissionRequestListIn(sender, m.target_system, mission_type)
    if kind == "MISSION_COUNT":
        return MissionCountIn(sender, m.target_system, comp, m.count, mission_type)
    if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
        return MissionRequestIn(sender, m.target_system, comp, m.seq, mission_type,
                                is_int=kind == "MISSION_REQUEST_INT")
    if kind == "MISSION_CLEAR_ALL":
        return MissionClearAllIn(sender, m.target_system, comp, mission_type)
    if kind == "MISSION_SET_CURRENT":
        return MissionSetCurrentIn(sender, m.target_system, comp, m.seq)
    if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
        return _item(kind, m, sender, geo)
    return IgnoredIn(sender, kind)          # MISSION_ACK: ArduPilot does not use it either


def _item(kind: str, m, sender: Sender, geo) -> MissionItemIn:
    def refused(result: MissionResult) -> MissionItemIn:
        return MissionItemIn(sender, m.target_system, m.target_component, m.seq,
                             m.mission_type, m.current, None, int(result))

    if kind == "MISSION_ITEM_INT":
        x, y = int(m.x), int(m.y)
    else:
        # The float form (deprecated): degrees, converted as ArduPilot converts it.
        if not (math.isfinite(m.x) and math.isfinite(m.y)):
            return refused(MissionResult.INVALID_PARAM5_X)
        x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
    z = float(m.z)
    params = (float(m.param1), float(m.param2), float(m.param3), float(m.param4))
    east = north = None
    up = 0.0
    if m.command in POSITION_COMMANDS:
        amsl = POSITION_FRAMES_AMSL.get(m.frame)
        if amsl is None:
            return refused(MissionResult.UNSUPPORTED_FRAME)
        if abs(x) > MAX_LAT_E7:
            return refused(MissionResult.INVALID_PARAM5_X)
        if abs(y) > MAX_LON_E7:
            return refused(MissionResult.INVALID_PARAM6_Y)
        up = z - geo.origin.alt_m if amsl else z
        if not (math.isfinite(up) and MIN_UP_M <= up <= MAX_UP_M):
            return refused(MissionResult.INVALID_PARAM7)
        up = max(0.0, up)
        if x != 0 or y != 0:                      # 0, 0: "where the vehicle is"
            east, north = geo.to_local(x * 1e-7, y * 1e-7)
            if abs(east) > MAX_DISTANCE_M or abs(north) > MAX_DISTANCE_M:
                return refused(MissionResult.INVALID_PARAM5_X)
    item = MissionItem(int(m.command), int(m.frame), params, x, y, z, int(m.autocontinue),
                       east, north, up)
    return MissionItemIn(sender, m.target_system, m.target_component, m.seq, m.mission_type,
                         m.current, item)


def encode(out: Outbound):
    """The pymavlink message for a mission reply, or None if `out` is not one."""
    if isinstance(out, MissionCountOut):
        return mavlink.MAVLink_mission_count_message(out.target.sysid, out.target.compid,
                                                     out.count, out.mission_type)
    if isinstance(out, MissionAckOut):
        return mavlink.MAVLink_mission_ack_message(out.target.sysid, out.target.compid,
                                                   int(out.result), out.mission_type)
    if isinstance(out, MissionRequestOut):
        return mavlink.MAVLink_mission_request_int_message(out.target.sysid, out.target.compid,
                                                           out.seq, out.mission_type)
    if isinstance(out, MissionItemOut):
        it = out.item
        x, y = (it.x, it.y) if out.as_int else (it.x * 1e-7, it.y * 1e-7)
        cls = (mavlink.MAVLink_mission_item_int_message if out.as_int
               else mavlink.MAVLink_mission_item_message)
        return cls(out.target.sysid, out.target.compid, out.seq, it.frame, it.command,
                   1 if out.current else 0, 1, *it.params, x, y, it.z, out.mission_type)
    if isinstance(out, MissionItemReachedOut):
        return mavlink.MAVLink_mission_item_reached_message(out.seq)
    return None


def mission_current(seq: int, total: int, state: int, mission_mode: bool):
    return mavlink.MAVLink_mission_current_message(seq, total, state, 1 if mission_mode else 0)


def current_out(out: MissionCurrentOut, status: tuple) -> object:
    _, total, state, mode = status
    return mission_current(out.seq, total, int(state), mode)
