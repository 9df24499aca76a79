"""What the autopilot reports: a typed snapshot per tick, the battery's electrical view of the
energy model, and the per-message stream schedule (rates in sim time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from autonomy.vehicle import VehicleState
from sim_bridge.messages import FlightMode, LandedState, SystemStatus


class MsgId(IntEnum):
    """MAVLink message ids of the streams (SET_MESSAGE_INTERVAL and REQUEST_MESSAGE use them)."""

    HEARTBEAT = 0
    SYS_STATUS = 1
    SYSTEM_TIME = 2
    GPS_RAW_INT = 24
    MISSION_CURRENT = 42
    ATTITUDE = 30
    LOCAL_POSITION_NED = 32
    GLOBAL_POSITION_INT = 33
    VFR_HUD = 74
    BATTERY_STATUS = 147
    AUTOPILOT_VERSION = 148
    HOME_POSITION = 242
    EXTENDED_SYS_STATE = 245
    NAMED_VALUE_FLOAT = 251


# Default stream rates in Hz of *sim* time; 0 means "only on request".
DEFAULT_RATES_HZ: dict[MsgId, float] = {
    MsgId.HEARTBEAT: 1.0,
    MsgId.SYS_STATUS: 1.0,
    MsgId.SYSTEM_TIME: 1.0,
    MsgId.GPS_RAW_INT: 1.0,
    MsgId.MISSION_CURRENT: 1.0,
    MsgId.ATTITUDE: 4.0,
    MsgId.LOCAL_POSITION_NED: 4.0,
    MsgId.GLOBAL_POSITION_INT: 4.0,
    MsgId.VFR_HUD: 1.0,
    MsgId.BATTERY_STATUS: 1.0,
    MsgId.AUTOPILOT_VERSION: 0.0,
    MsgId.HOME_POSITION: 0.0,
    MsgId.EXTENDED_SYS_STATE: 1.0,
    MsgId.NAMED_VALUE_FLOAT: 1.0,
}

# Fraction of the nominal voltage left at 0 % charge (a linear, LiPo-like discharge curve).
EMPTY_VOLTAGE_FRACTION = 0.8


class ChargeState(IntEnum):
    """MAV_BATTERY_CHARGE_STATE."""

    OK = 1
    LOW = 2
    CRITICAL = 3
    EMERGENCY = 4
    CHARGING = 7


@dataclass(frozen=True)
class BatteryReport:
    voltage_v: float
    current_a: float            # + discharging, - charging (solar harvest above the load)
    consumed_j: float           # propulsion energy drawn since boot
    consumed_mah: float         # the same, as charge at the reported voltage
    remaining_pct: float
    charge_state: ChargeState
    time_remaining_s: float     # at the present net power; 0 when not discharging


def battery_voltage_v(energy_j: float, capacity_j: float, nominal_voltage_v: float) -> float:
    """Pack voltage: linear in the state of charge, nominal at 100 %."""
    soc = 0.0 if capacity_j <= 0.0 else min(1.0, max(0.0, energy_j / capacity_j))
    return nominal_voltage_v * (EMPTY_VOLTAGE_FRACTION + (1.0 - EMPTY_VOLTAGE_FRACTION) * soc)


def battery_report(energy_j: float, capacity_j: float, power_out_w: float, solar_w: float,
                   consumed_j: float, consumed_mah: float, nominal_voltage_v: float,
                   low_pct: float) -> BatteryReport:
    soc = 0.0 if capacity_j <= 0.0 else min(1.0, max(0.0, energy_j / capacity_j))
    voltage = battery_voltage_v(energy_j, capacity_j, nominal_voltage_v)
    net_w = power_out_w - solar_w
    pct = 100.0 * soc
    if energy_j <= 0.0:
        state = ChargeState.EMERGENCY
    elif pct < 0.5 * low_pct:
        state = ChargeState.CRITICAL
    elif pct < low_pct:
        state = ChargeState.LOW
    elif net_w < 0.0:
        state = ChargeState.CHARGING
    else:
        state = ChargeState.OK
    remaining_s = energy_j / net_w if net_w > 0.0 else 0.0
    return BatteryReport(voltage, net_w / voltage, consumed_j, consumed_mah, pct, state,
                         remaining_s)


@dataclass(frozen=True)
class Home:
    east_m: float
    north_m: float
    up_m: float


@dataclass(frozen=True)
class Snapshot:
    """Everything the telemetry encoder needs at one instant."""

    t_s: float                  # mission (sim) time
    boot_s: float               # sim seconds since this autopilot booted
    unix_time_s: float          # what SYSTEM_TIME reports
    state: VehicleState
    mode: FlightMode
    armed: bool
    landed: LandedState
    system_status: SystemStatus
    home: Home
    battery: BatteryReport
    in_building: bool
    building_entries: int
    rejected_frames: int
    # MISSION_CURRENT: (seq, total without home, MissionState, whether the mode flies it)
    mission: tuple = (0, 0, 1, False)


class TelemetrySchedule:
    """Which streams are due when. Intervals are in sim seconds; each stream keeps its own
    phase so SET_MESSAGE_INTERVAL takes effect from the next tick."""

    def __init__(self, rates_hz: dict[MsgId, float] | None = None):
        self.defaults_s: dict[MsgId, float] = {}
        for msg, hz in {**DEFAULT_RATES_HZ, **(rates_hz or {})}.items():
            self.defaults_s[msg] = 1.0 / hz if hz > 0.0 else 0.0
        self.interval_s: dict[MsgId, float] = dict(self.defaults_s)
        self._next_s: dict[MsgId, float] = {m: -math.inf for m in self.interval_s}
        self._due_cache: list[MsgId] = []

    @staticmethod
    def known(message_id: int) -> bool:
        return message_id in MsgId._value2member_map_

    def set_interval_us(self, message_id: int, interval_us: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 microseconds.
        False if the id is not a stream of this autopilot or the value makes no sense."""
        if not self.known(message_id) or not math.isfinite(interval_us):
            return False
        msg = MsgId(message_id)
        if interval_us == -1:
            self.interval_s[msg] = 0.0
        elif interval_us == 0:
            self.interval_s[msg] = self.defaults_s[msg]
        elif interval_us > 0:
            self.interval_s[msg] = interval_us * 1e-6
        else:
            return False
        self._next_s[msg] = -math.inf
        return True

    def interval_us(self, message_id: int) -> int:
        """MESSAGE_INTERVAL's value: -1 if off, else microseconds."""
        if not self.known(message_id):
            return 0
        s = self.interval_s[MsgId(message_id)]
        return -1 if s <= 0.0 else int(round(s * 1e6))

    def due(self, t_s: float) -> list[MsgId]:
        """Streams to send at `t_s`; schedules the next send (at most one per call)."""
        due = self._due_cache
        due.clear()
        for msg, nxt in self._next_s.items():
            # The tolerance absorbs float drift of accumulated periods on a tick grid.
            if t_s >= nxt - 1e-9:
                period = self.interval_s[msg]
                if period <= 0.0:
                    self._next_s[msg] = math.inf
                    continue
                due.append(msg)
                # Keep the phase unless we fell more than a period behind.
                self._next_s[msg] = nxt + period if nxt + period > t_s else t_s + period
        return due
