"""The mission store and the MAVLink mission protocol (upload, download, clear, set current),
as ArduPilot's GCS_MAVLink/MissionItemProtocol.cpp and MissionItemProtocol_Waypoints.cpp run
them. No sockets, no MAVLink: typed messages in, typed replies out, sim time given.

ArduPilot's rules kept here (docs/emulator.md cites the files):

* item 0 is home: it is always stored, a download of item 0 returns home, and MISSION_COUNT
  counts it (AP_Mission: home is written to index 0 when it is set);
* MISSION_COUNT truncates the stored mission to the new count before any item arrives, and
  each item replaces (seq < count) or appends; a cancelled upload leaves what arrived;
* an item out of sequence is answered INVALID_SEQUENCE and the upload goes on; an item from
  another sender, or a second uploader, is DENIED; an item that cannot be stored ends the
  upload with its result; a count over the storage is NO_SPACE;
* the request of the next item is repeated after 1 s of silence and the upload cancelled
  (OPERATION_CANCELLED, "Mission upload timeout") after 8 s; ArduPilot's times are wall
  milliseconds, so here they are wall seconds x the speed-up in sim time;
* fence and rally (ArduCopter has both protocols) are answered as a vehicle with none stored
  and no room for any; any other mission type is UNSUPPORTED.
"""

from __future__ import annotations

from dataclasses import dataclass

from sim_bridge.messages import (
    Cmd, MissionAckOut, MissionClearAllIn, MissionCountIn, MissionCountOut, MissionCurrentOut,
    MissionItem, MissionItemIn, MissionItemOut, MissionRequestIn, MissionRequestListIn,
    MissionRequestOut, MissionResult, MissionSetCurrentIn, MissionState, MissionType, Outbound,
    Sender, Severity, StatusTextOut,
)

# ArduPilot's limit depends on the board's storage (AP_Mission::num_commands_max: 724 items
# on a 16 kB mission area); this emulator keeps a round figure of that size.
MAX_ITEMS = 700
UPLOAD_TIMEOUT_WALL_S = 8.0         # MissionItemProtocol.h: upload_timeout_ms = 8000
REREQUEST_WALL_S = 1.0              # MissionItemProtocol::update: 1000 ms + stream slowdown
# The mission items AUTO flies (anything else is answered MAV_MISSION_UNSUPPORTED).
NAV_COMMANDS = {int(Cmd.NAV_WAYPOINT), int(Cmd.NAV_TAKEOFF), int(Cmd.NAV_LAND),
                int(Cmd.NAV_RETURN_TO_LAUNCH)}
SUPPORTED_COMMANDS = NAV_COMMANDS | {int(Cmd.DO_CHANGE_SPEED)}
MAV_FRAME_GLOBAL = 0


MissionMessage = (MissionRequestListIn | MissionCountIn | MissionItemIn | MissionRequestIn
                  | MissionClearAllIn | MissionSetCurrentIn)


@dataclass
class Upload:
    sender: Sender
    next_seq: int
    last_seq: int
    last_receive_s: float
    last_request_s: float


@dataclass
class MissionCounters:
    uploads: int = 0
    uploads_cancelled: int = 0
    refused: int = 0                 # any MISSION_ACK other than ACCEPTED that we sent


class MissionStore:
    """Item 0 = home, then the uploaded items. `current` is the item AUTO flies next."""

    def __init__(self, home_item: MissionItem):
        self.home_item = home_item
        self.items: list[MissionItem] = [home_item]
        self.current = 1
        self.state = MissionState.NOT_STARTED

    @property
    def count(self) -> int:
        return len(self.items)

    def has_mission(self) -> bool:
        # ModeAuto::init: "mission.num_commands() > 1" (something besides home).
        return len(self.items) > 1

    def truncate(self, count: int) -> None:
        del self.items[max(1, count):]
        if self.current >= max(2, len(self.items)):
            self.current = 1

    def clear(self) -> None:
        self.truncate(0)
        self.current = 1
        self.state = MissionState.NOT_STARTED

    def item(self, seq: int) -> MissionItem:
        return self.home_item if seq == 0 else self.items[seq]

    def status(self) -> tuple[int, int, MissionState]:
        """(current seq, total without home, state) for MISSION_CURRENT."""
        if not self.has_mission():
            return 0, 0, MissionState.NO_MISSION
        return self.current, len(self.items) - 1, self.state


class MissionProtocol:
    """One upload at a time (ArduPilot's MissionItemProtocol holds a mutex over the mission
    while it is receiving). `running` tells it AUTO is flying (clear is then an ERROR)."""

    def __init__(self, store: MissionStore, speedup: float):
        self.store = store
        self.speedup = speedup
        self.upload: Upload | None = None
        self.counters = MissionCounters()

    def _ack(self, to: Sender, result: MissionResult, mission_type: int) -> MissionAckOut:
        if result != MissionResult.ACCEPTED:
            self.counters.refused += 1
        return MissionAckOut(to, result, mission_type)

    # --- dispatch ---------------------------------------------------------------------------
    def handle(self, msg: MissionMessage, t_s: float, running: bool) -> list[Outbound]:
        if isinstance(msg, MissionSetCurrentIn):
            return self._set_current(msg.seq)
        kind = msg.mission_type
        if kind in (MissionType.FENCE, MissionType.RALLY):
            return self._empty_store(msg, kind)
        if kind != MissionType.MISSION:
            # GCS_Common.cpp: no MissionItemProtocol for the type. A request for an item of
            # one gets no answer there either.
            if isinstance(msg, MissionRequestIn):
                return []
            return [self._ack(msg.sender, MissionResult.UNSUPPORTED, kind)]
        if isinstance(msg, MissionRequestListIn):
            if self.upload is not None:
                return [self._ack(msg.sender, MissionResult.DENIED, kind)]
            return [MissionCountOut(msg.sender, kind, self.store.count)]
        if isinstance(msg, MissionRequestIn):
            return self._request(msg)
        if isinstance(msg, MissionCountIn):
            return self._count(msg, t_s)
        if isinstance(msg, MissionItemIn):
            return self._item(msg, t_s)
        # MISSION_CLEAR_ALL: refused mid-upload or while the mission is being flown.
        ok = self.upload is None and not running
        if ok:
            self.store.clear()
        return [self._ack(msg.sender, MissionResult.ACCEPTED if ok else MissionResult.ERROR,
                          kind)]

    def _empty_store(self, msg: MissionMessage, kind: int) -> list[Outbound]:
        if isinstance(msg, MissionRequestListIn):
            return [MissionCountOut(msg.sender, kind, 0)]
        if isinstance(msg, MissionCountIn):
            if msg.count == 0:
                return [self._ack(msg.sender, MissionResult.ACCEPTED, kind)]
            return [self._ack(msg.sender, MissionResult.NO_SPACE, kind),
                    StatusTextOut(Severity.WARNING, "Only 0 items are supported")]
        if isinstance(msg, MissionClearAllIn):
            return [self._ack(msg.sender, MissionResult.ACCEPTED, kind)]
        # An item when nothing is being received, or a request for an item that is not there.
        return [self._ack(msg.sender, MissionResult.ERROR, kind)]

    # --- download ---------------------------------------------------------------------------
    def _request(self, msg: MissionRequestIn) -> list[Outbound]:
        kind = int(MissionType.MISSION)
        if self.upload is not None:
            return [self._ack(msg.sender, MissionResult.DENIED, kind)]
        store = self.store
        if msg.seq != 0 and not 0 <= msg.seq < store.count:
            # MissionItemProtocol_Waypoints::get_item: "educate the GCS on the actual size".
            return [MissionCountOut(msg.sender, kind, store.count),
                    self._ack(msg.sender, MissionResult.ERROR, kind)]
        return [MissionItemOut(msg.sender, msg.seq, store.item(msg.seq),
                               msg.seq == store.current and store.has_mission(), kind,
                               as_int=msg.is_int)]

    # --- upload -----------------------------------------------------------------------------
    def _count(self, msg: MissionCountIn, t_s: float) -> list[Outbound]:
        kind = int(MissionType.MISSION)
        up = self.upload
        if up is not None and up.sender != msg.sender:
            return [self._ack(msg.sender, MissionResult.DENIED, kind)]
        self.upload = None          # the same sender may restart its upload
        if msg.count > MAX_ITEMS:
            return [self._ack(msg.sender, MissionResult.NO_SPACE, kind),
                    StatusTextOut(Severity.WARNING, f"Only {MAX_ITEMS} items are supported")]
        self.store.truncate(msg.count)
        self.store.state = MissionState.NOT_STARTED
        self.counters.uploads += 1
        if msg.count == 0:
            return [self._ack(msg.sender, MissionResult.ACCEPTED, kind)]
        self.upload = Upload(msg.sender, 0, msg.count - 1, t_s, t_s)
        return [MissionRequestOut(msg.sender, 0, kind)]

    def _item(self, msg: MissionItemIn, t_s: float) -> list[Outbound]:
        kind = int(MissionType.MISSION)
        up = self.upload
        if up is None:
            return [self._ack(msg.sender, MissionResult.ERROR, kind)]
        if msg.seq != up.next_seq:
            return [self._ack(msg.sender, MissionResult.INVALID_SEQUENCE, kind)]
        if msg.sender != up.sender:
            return [self._ack(msg.sender, MissionResult.DENIED, kind)]
        problem = msg.problem
        item = msg.item
        if problem is None and item is not None and item.command not in SUPPORTED_COMMANDS:
            problem = int(MissionResult.UNSUPPORTED)
        if problem is None and item is not None and msg.seq > len(self.store.items):
            problem = int(MissionResult.ERROR)
        if problem is not None or item is None:
            self.upload = None
            self.counters.uploads_cancelled += 1
            return [self._ack(msg.sender, MissionResult(problem or MissionResult.ERROR), kind)]
        items = self.store.items
        if msg.seq == 0:
            pass                    # home: ArduPilot keeps its own home in item 0
        elif msg.seq < len(items):
            items[msg.seq] = item
        else:
            items.append(item)
        up.last_receive_s = up.last_request_s = t_s
        up.next_seq += 1
        if up.next_seq > up.last_seq:
            self.upload = None
            return [self._ack(msg.sender, MissionResult.ACCEPTED, kind),
                    StatusTextOut(Severity.INFO, "Flight plan received")]
        return [MissionRequestOut(msg.sender, up.next_seq, kind)]

    def update(self, t_s: float) -> list[Outbound]:
        """Re-request a missing item; cancel an upload gone silent."""
        up = self.upload
        if up is None:
            return []
        kind = int(MissionType.MISSION)
        if t_s - up.last_receive_s > UPLOAD_TIMEOUT_WALL_S * self.speedup:
            self.upload = None
            self.counters.uploads_cancelled += 1
            return [StatusTextOut(Severity.WARNING, "Mission upload timeout"),
                    self._ack(up.sender, MissionResult.OPERATION_CANCELLED, kind)]
        if t_s - up.last_request_s > REREQUEST_WALL_S * self.speedup:
            up.last_request_s = t_s
            return [MissionRequestOut(up.sender, up.next_seq, kind)]
        return []

    # --- current item -----------------------------------------------------------------------
    def set_current(self, seq: int) -> bool:
        """AP_Mission::set_current_cmd: any stored item (0 means the first one)."""
        store = self.store
        if not 0 <= seq < store.count or not store.has_mission():
            return False
        store.current = max(1, seq)
        return True

    def _set_current(self, seq: int) -> list[Outbound]:
        # No ACK exists for MISSION_SET_CURRENT: ArduPilot answers with a MISSION_CURRENT
        # carrying exactly the requested seq, and stays silent when it cannot set it.
        if not self.set_current(seq):
            self.counters.refused += 1
            return []
        return [MissionCurrentOut(seq)]


def home_item(home_up_amsl_m: float, lat_e7: int, lon_e7: int) -> MissionItem:
    """Item 0 as ArduPilot returns it: a NAV_WAYPOINT at home, frame GLOBAL (altitude AMSL)."""
    return MissionItem(int(Cmd.NAV_WAYPOINT), MAV_FRAME_GLOBAL, (0.0, 0.0, 0.0, 0.0), lat_e7,
                       lon_e7, home_up_amsl_m, 1, None, None, 0.0)
