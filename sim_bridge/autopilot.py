"""The emulated ArduCopter-like autopilot: modes, arming, commands -> ACKs, GUIDED setpoints ->
(v, omega), the mission protocol and AUTO, failsafes, parameters. No sockets, no clock: sim
time comes in with every call. The guidance laws are in sim_bridge.guidance, the mission store
and protocol in sim_bridge.mission, AUTO in sim_bridge.auto_mode.

Modes as ArduCopter (ArduCopter/mode.h, mode.cpp): a mode change that cannot be made is
MAV_RESULT_FAILED with "Mode change to X failed: why" (GCS_Common.cpp _set_mode_common,
Copter::mode_change_failed); a mode number this emulator does not fly is refused as by a
build without it ("No such mode N"). There is no pilot, so the hold modes (LOITER, POSHOLD,
ALT_HOLD, BRAKE, STABILIZE) all hold position and height; SMART_RTL is refused as ArduCopter
refuses it when no return path was recorded (mode_smart_rtl.cpp init).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from autonomy.scenario import Pose
from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState, wrap_angle
from sim_bridge.auto_mode import AutoRunner
from sim_bridge.guidance import (
    TAKEOFF_DONE_M, GuidedTarget, HoldTarget, PositionTarget, ReturnHome, TakeoffTarget,
    VelocityTarget, climb_to, goto, rtl_height_m, velocity,
)
from sim_bridge.messages import (
    ARDUCOPTER_MODE_NAMES, SMART_RTL_MODE, Cmd, CommandAckOut, CommandIn, FlightMode,
    HeartbeatIn, IgnoredIn, Inbound, LandedState, MessageIntervalOut, MissionClearAllIn,
    MissionCountIn, MissionCurrentOut, MissionItemIn, MissionRequestIn, MissionRequestListIn,
    MissionSetCurrentIn, MissionState, Outbound, ParamRequestListIn, ParamRequestReadIn,
    ParamSetIn, ParamValueOut, RejectedIn, Result, Sender, SendMessageOut, SetModeIn,
    SetpointIn, Severity, StatusTextOut, SystemStatus, TargetFrame, TimesyncIn, TimesyncOut,
)
from sim_bridge.mission import MissionProtocol, MissionStore, home_item
from sim_bridge.setpoints import setpoint_target
from sim_bridge.params import (
    J_PER_WH, BatteryFailsafeAction, GcsFailsafeAction, ParamStore,
)
from sim_bridge.telemetry import Home, MsgId, TelemetrySchedule

__all__ = ["Autopilot", "HoldTarget", "PositionTarget", "TakeoffTarget", "VelocityTarget"]

FORCE_DISARM_MAGIC = 21196          # ArduPilot's param2 value that forces a disarm in flight
CUSTOM_MODE_ENABLED = 1             # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
AIRBORNE_M = 0.05                   # above this the vehicle counts as flying
MAX_ALTITUDE_M = 1000.0
MAX_INTERVAL_US = 60e6              # SET_MESSAGE_INTERVAL: slowest stream accepted
MIN_INTERVAL_US = 1e3
INFO_MESSAGES = {MsgId.AUTOPILOT_VERSION}        # on request only, never streamed


@dataclass
class Counters:
    commands: int = 0
    setpoints: int = 0
    setpoints_ignored: int = 0          # outside GUIDED
    setpoints_rejected: int = 0         # bad values / unusable combinations
    not_for_us: int = 0
    ignored_messages: int = 0
    rejected_frames: int = 0
    building_entries: int = 0
    guided_timeouts: int = 0
    gcs_failsafes: int = 0
    battery_failsafes: int = 0
    mode_changes_failed: int = 0


# Modes that hold where they are: no pilot sticks here, so LOITER, POSHOLD and ALT_HOLD (whose
# pilot would fly it) and BRAKE (which stops first) all come to the same hover.
HOLD_MODES = {FlightMode.STABILIZE, FlightMode.ALT_HOLD, FlightMode.LOITER, FlightMode.POSHOLD,
              FlightMode.BRAKE}
# allows_arming() in ArduCopter/mode.h: AUTO only with AUTO_OPTIONS bit 0 (default off).
NOT_ARMABLE = {FlightMode.RTL, FlightMode.LAND, FlightMode.BRAKE, FlightMode.AUTO}


class Autopilot:
    """Mutable but deterministic: the same inputs at the same sim times give the same outputs."""

    def __init__(self, sysid: int, params: ParamStore, schedule: TelemetrySchedule,
                 home: Home, start: Pose, base_model: VehicleModel, dt_s: float = 0.1,
                 speedup: float = 1.0, home_mission_item=None):
        self.sysid = sysid
        self.dt_s = dt_s                # the physics tick the commands are held for
        self.speedup = speedup          # sim seconds per wall second (a config value)
        self.params = params
        self.schedule = schedule
        self.home = home
        self.start = start
        self.base_model = base_model
        self.mode = FlightMode.STABILIZE
        self.armed = False
        self.target: GuidedTarget = HoldTarget()
        self.rtl = ReturnHome(0.0)      # replaced on entering RTL
        self.mission = MissionStore(home_mission_item or home_item(0.0, 0, 0))
        self.mission_protocol = MissionProtocol(self.mission, speedup)
        self.auto = AutoRunner(self.mission, home)
        self.battery_empty = False
        self.battery_failsafe = False
        self.gcs_failsafe = False
        self.in_building = False
        self.controller: Sender | None = None
        self.last_heartbeat_s: float | None = None
        self.counters = Counters()
        self._model_key: tuple | None = None
        self._model = base_model

    # --- parameters -> model ------------------------------------------------------------------
    def model(self) -> VehicleModel:
        p = self.params
        key = (p["UNI_VMAX"], p["UNI_WMAX"], p["UNI_CLIMB"], p["BATT_CAP_WH"])
        if key != self._model_key:
            self._model_key = key
            self._model = replace(self.base_model, max_speed_m_s=key[0],
                                  max_yaw_rate_rad_s=key[1], max_climb_rate_m_s=key[2],
                                  battery_capacity_j=key[3] * J_PER_WH)
        return self._model

    # --- status ------------------------------------------------------------------------------
    def landed_state(self, state: VehicleState) -> LandedState:
        if state.up_m <= AIRBORNE_M:
            return LandedState.ON_GROUND
        if self.landing():
            return LandedState.LANDING
        if self.mode == FlightMode.GUIDED and isinstance(self.target, TakeoffTarget):
            return LandedState.TAKEOFF
        return LandedState.IN_AIR

    def landing(self) -> bool:
        """Coming down to land: LAND, RTL's descent, a mission's LAND or RTL descent."""
        return (self.mode == FlightMode.LAND
                or (self.mode == FlightMode.RTL and self.rtl.landing)
                or (self.mode == FlightMode.AUTO and self.auto.landing))

    def mission_status(self) -> tuple[int, int, MissionState, bool]:
        """MISSION_CURRENT: seq, total (without home), state, whether the mode flies it."""
        seq, total, state = self.mission.status()
        return seq, total, state, self.mode == FlightMode.AUTO

    def system_status(self) -> SystemStatus:
        if self.battery_empty:
            return SystemStatus.EMERGENCY
        if self.battery_failsafe or self.gcs_failsafe or self.in_building:
            return SystemStatus.CRITICAL
        return SystemStatus.ACTIVE if self.armed else SystemStatus.STANDBY

    def gcs_timeout_s(self) -> float:
        """Heartbeat silence (sim s) that trips the GCS failsafe: FS_GCS_TIMEOUT, but never less
        than FS_GCS_WALL_S of wall time, because ground stations send HEARTBEAT at 1 Hz of
        *wall* time, which at speed-up K arrives only every K sim seconds."""
        p = self.params
        return max(p["FS_GCS_TIMEOUT"], p["FS_GCS_WALL_S"] * self.speedup)

    # --- inbound ------------------------------------------------------------------------------
    def handle(self, msg: Inbound, state: VehicleState, in_building: bool) -> list[Outbound]:
        """React to one decoded message at sim time `state.t_s`."""
        t_s = state.t_s
        if isinstance(msg, RejectedIn):
            self.counters.rejected_frames += 1
            return []
        if isinstance(msg, HeartbeatIn):
            self._heartbeat(msg, t_s)
            return []
        if isinstance(msg, IgnoredIn):
            self.counters.ignored_messages += 1
            return []
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            self.counters.not_for_us += 1
            return []
        if isinstance(msg, CommandIn):
            if msg.target_component not in (0, 1):
                self.counters.not_for_us += 1
                return []
            self.counters.commands += 1
            self.controller = msg.sender
            result, extra = self._command(msg, state, in_building)
            return [CommandAckOut(msg.command, result, msg.sender), *extra]
        if isinstance(msg, SetModeIn):
            self.controller = msg.sender
            result, extra = self._set_mode_request(msg.base_mode, float(msg.custom_mode), state)
            return [CommandAckOut(int(Cmd.DO_SET_MODE), result, msg.sender), *extra]
        if isinstance(msg, SetpointIn):
            return self._setpoint(msg, state)
        if isinstance(msg, ParamRequestListIn):
            return [self._param_value(i) for i in range(len(self.params))]
        if isinstance(msg, ParamRequestReadIn):
            index = msg.index if msg.index >= 0 else self.params.index_of(msg.name)
            if index is None or not 0 <= index < len(self.params):
                return []
            return [self._param_value(index)]
        if isinstance(msg, ParamSetIn):
            return self._param_set(msg)
        if isinstance(msg, (MissionRequestListIn, MissionCountIn, MissionItemIn, MissionRequestIn,
                            MissionClearAllIn, MissionSetCurrentIn)):
            if getattr(msg, "target_component", 0) not in (0, 1):
                self.counters.not_for_us += 1
                return []
            running = self.mode == FlightMode.AUTO and self.armed
            out = self.mission_protocol.handle(msg, t_s, running)
            if isinstance(msg, MissionSetCurrentIn) and out:
                out += self._mission_jumped(state)
            return out
        if isinstance(msg, TimesyncIn):
            if msg.tc1 == 0:
                return [TimesyncOut(int(t_s * 1e9), msg.ts1)]
            return []
        return []

    def _heartbeat(self, msg: HeartbeatIn, t_s: float) -> None:
        if msg.sender.sysid == self.sysid and msg.sender.compid == 1:
            return
        watching = self.controller is None or msg.sender == self.controller
        if watching:
            self.last_heartbeat_s = t_s
            if self.gcs_failsafe:
                self.gcs_failsafe = False

    def _param_value(self, index: int) -> ParamValueOut:
        d, value = self.params.at(index)
        return ParamValueOut(d.name, value, int(d.param_type), len(self.params), index)

    def _param_set(self, msg: ParamSetIn) -> list[Outbound]:
        index = self.params.index_of(msg.name)
        if index is None:
            return [StatusTextOut(Severity.WARNING, f"Param: unknown {msg.name[:30]}")]
        problem = self.params.set(msg.name, msg.value)
        out: list[Outbound] = [self._param_value(index)]
        if problem is not None:
            out.append(StatusTextOut(Severity.WARNING, f"Param: {problem}"[:50]))
        return out

    # --- commands -----------------------------------------------------------------------------
    def _command(self, msg: CommandIn, state: VehicleState,
                 in_building: bool) -> tuple[Result, list[Outbound]]:
        p = msg.params
        c = msg.command
        if c == Cmd.COMPONENT_ARM_DISARM:
            return self._arm_disarm(p[0], p[1], state, in_building)
        if c == Cmd.DO_SET_MODE:
            if not math.isfinite(p[0]):
                return Result.DENIED, []
            return self._set_mode_request(int(p[0]), p[1], state)
        if c == Cmd.NAV_TAKEOFF:
            return self._takeoff(p[6], state)
        if c == Cmd.NAV_LAND:
            return self._set_mode(FlightMode.LAND, state)
        if c == Cmd.NAV_RETURN_TO_LAUNCH:
            return self._set_mode(FlightMode.RTL, state)
        if c == Cmd.MISSION_START:
            # GCS_Mavlink.cpp (Copter) handle_command_mission_start: no first/last item;
            # AUTO, then start or resume the mission unless it is already running.
            if p[0] != 0.0 or p[1] != 0.0:
                return Result.DENIED, []
            result, extra = self._set_mode(FlightMode.AUTO, state)
            if result != Result.ACCEPTED:
                return Result.FAILED, extra
            if self.mission.state != MissionState.ACTIVE:
                extra += self.auto.start(state, self.params)
            return Result.ACCEPTED, extra
        if c == Cmd.DO_SET_MISSION_CURRENT:
            seq = _as_int(p[0])
            if seq is None or not self.mission_protocol.set_current(seq):
                return Result.DENIED, []
            return Result.ACCEPTED, [MissionCurrentOut(seq), *self._mission_jumped(state)]
        if c == Cmd.REQUEST_MESSAGE:
            msg_id = _as_int(p[0])
            if msg_id is None or not self.schedule.known(msg_id):
                return Result.DENIED, []
            return Result.ACCEPTED, [SendMessageOut(msg_id)]
        if c == Cmd.REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] != 1.0:
                return Result.DENIED, []
            return Result.ACCEPTED, [SendMessageOut(int(MsgId.AUTOPILOT_VERSION))]
        if c == Cmd.SET_MESSAGE_INTERVAL:
            msg_id = _as_int(p[0])
            interval = p[1]
            if (msg_id is None or msg_id in INFO_MESSAGES or not math.isfinite(interval)
                    or (interval > 0 and not MIN_INTERVAL_US <= interval <= MAX_INTERVAL_US)
                    or not self.schedule.set_interval_us(msg_id, interval)):
                return Result.DENIED, []
            return Result.ACCEPTED, []
        if c == Cmd.GET_MESSAGE_INTERVAL:
            msg_id = _as_int(p[0])
            if msg_id is None or not self.schedule.known(msg_id):
                return Result.DENIED, []
            return Result.ACCEPTED, [MessageIntervalOut(msg_id, self.schedule.interval_us(msg_id))]
        return Result.UNSUPPORTED, []

    def _arm_disarm(self, arm: float, force: float, state: VehicleState,
                    in_building: bool) -> tuple[Result, list[Outbound]]:
        if arm == 1.0:
            if self.armed:
                return Result.ACCEPTED, []
            why = None
            if in_building:
                why = "inside a building"
            elif state.energy_j <= 0.0:
                why = "battery empty"
            elif self.mode in NOT_ARMABLE:
                why = f"mode {self.mode.name} not armable"
            if why is not None:
                return Result.DENIED, [StatusTextOut(Severity.CRITICAL, f"Arm: {why}")]
            self.armed = True
            self.battery_failsafe = False
            return Result.ACCEPTED, [StatusTextOut(Severity.INFO, "Arming motors")]
        if arm == 0.0:
            if not self.armed:
                return Result.ACCEPTED, []
            if state.up_m > AIRBORNE_M and force != FORCE_DISARM_MAGIC:
                return Result.DENIED, [StatusTextOut(Severity.WARNING,
                                                     "Disarm: flying (use force)")]
            self.armed = False
            return Result.ACCEPTED, [StatusTextOut(Severity.INFO, "Disarming motors")]
        return Result.DENIED, []

    def _set_mode_request(self, base_mode: int, custom: float,
                          state: VehicleState) -> tuple[Result, list[Outbound]]:
        mode_num = _as_int(custom)
        if not base_mode & CUSTOM_MODE_ENABLED or mode_num is None:
            return Result.DENIED, []
        if mode_num not in FlightMode._value2member_map_:
            self.counters.mode_changes_failed += 1
            name = ARDUCOPTER_MODE_NAMES.get(mode_num)
            if mode_num == SMART_RTL_MODE:
                # ModeSmartRTL::init fails when no return path was recorded; this emulator
                # records none (as SRTL_POINTS = 0), so it always fails, as ArduCopter does.
                text = f"Mode change to {name} failed: init failed"
            else:
                text = f"No such mode {mode_num}"[:50]
            return Result.FAILED, [StatusTextOut(Severity.WARNING, text)]
        return self._set_mode(FlightMode(mode_num), state)

    def _set_mode(self, mode: FlightMode, state: VehicleState) -> tuple[Result, list[Outbound]]:
        if mode == self.mode:
            return Result.ACCEPTED, []
        extra: list[Outbound] = []
        if mode == FlightMode.AUTO:
            why = self._auto_refusal(state)
            if why is not None:
                self.counters.mode_changes_failed += 1
                return Result.FAILED, [StatusTextOut(Severity.WARNING,
                                                     f"Mode change to AUTO failed: {why}")]
            extra = self.auto.start(state, self.params)
        if mode == FlightMode.GUIDED:
            self.target = HoldTarget(state.up_m)
        if mode == FlightMode.RTL:
            self.rtl = ReturnHome(rtl_height_m(state, self.params))
        self.mode = mode
        return Result.ACCEPTED, extra

    def _auto_refusal(self, state: VehicleState) -> str | None:
        """Why ModeAuto::init would fail (ArduCopter/mode_auto.cpp), or None."""
        if not self.mission.has_mission():
            return "init failed"
        if self.armed and state.up_m <= AIRBORNE_M and \
                self.auto.first_nav_command() != Cmd.NAV_TAKEOFF:
            return "Auto: Missing Takeoff Cmd"
        return None

    def _mission_jumped(self, state: VehicleState) -> list[Outbound]:
        """A new current item while AUTO flies: fly it from now (AP_Mission::set_current_cmd)."""
        if self.mode != FlightMode.AUTO:
            return []
        self.mission.state = MissionState.ACTIVE
        return self.auto.start(state, self.params)[1:]     # MISSION_CURRENT already sent

    def _takeoff(self, alt_m: float, state: VehicleState) -> tuple[Result, list[Outbound]]:
        if self.mode != FlightMode.GUIDED or not self.armed:
            return Result.TEMPORARILY_REJECTED, [
                StatusTextOut(Severity.WARNING, "Takeoff: needs GUIDED and armed")]
        if state.up_m > AIRBORNE_M:
            return Result.TEMPORARILY_REJECTED, [
                StatusTextOut(Severity.WARNING, "Takeoff: already flying")]
        if not (math.isfinite(alt_m) and 0.0 < alt_m <= MAX_ALTITUDE_M):
            return Result.DENIED, []
        self.target = TakeoffTarget(alt_m)
        return Result.ACCEPTED, []

    # --- setpoints ----------------------------------------------------------------------------
    def _setpoint(self, msg: SetpointIn, state: VehicleState) -> list[Outbound]:
        if self.mode != FlightMode.GUIDED:
            self.counters.setpoints_ignored += 1
            return []
        self.controller = msg.sender
        self.counters.setpoints += 1
        if msg.frame == TargetFrame.UNSUPPORTED or (msg.position_m is None
                                                    and msg.velocity_m_s is None):
            # ArduCopter stops on frames / mask combinations it cannot fly (incl. accel-only).
            self.counters.setpoints_rejected += 1
            self.target = HoldTarget(state.up_m)
            return []
        target = setpoint_target(msg, state)
        if target is None:
            self.counters.setpoints_rejected += 1
            target = HoldTarget(state.up_m)
        self.target = target
        return []

    # --- per tick -----------------------------------------------------------------------------
    def control(self, state: VehicleState) -> tuple[UnicycleCommand, list[Outbound]]:
        """The command for the next physics tick, and any events it raised."""
        events: list[Outbound] = []
        model = self.model()
        p = self.params
        dt = self.dt_s
        if not self.armed:
            sink = -model.max_climb_rate_m_s if state.up_m > 0.0 else 0.0
            return UnicycleCommand(0.0, 0.0, sink), events
        if self.mode == FlightMode.LAND:
            return UnicycleCommand(0.0, 0.0, -model.max_climb_rate_m_s), events
        if self.mode == FlightMode.RTL:
            return self.rtl.command(state, self.home.east_m, self.home.north_m, model, p,
                                    dt), events
        if self.mode == FlightMode.AUTO:
            return self.auto.control(state, model, p, dt)
        if self.mode != FlightMode.GUIDED:
            return UnicycleCommand(0.0, 0.0, 0.0), events      # HOLD_MODES
        target = self.target
        if isinstance(target, TakeoffTarget):
            climb = climb_to(target.up_m, state, model, p, dt)
            if abs(target.up_m - state.up_m) < TAKEOFF_DONE_M:
                self.target = HoldTarget(target.up_m)
            return UnicycleCommand(0.0, 0.0, climb), events
        if isinstance(target, HoldTarget):
            climb = 0.0 if target.up_m is None else climb_to(target.up_m, state, model, p, dt)
            return UnicycleCommand(0.0, 0.0, climb), events
        timeout = p["GUID_TIMEOUT"]
        if isinstance(target, VelocityTarget):
            if state.t_s - target.received_s > timeout:
                self.counters.guided_timeouts += 1
                self.target = HoldTarget(state.up_m)
                events.append(StatusTextOut(Severity.WARNING,
                                            "Guided timeout: stopping, holding"))
                return UnicycleCommand(0.0, 0.0, 0.0), events
            return velocity(target, state, p), events
        # PositionTarget
        ff = target.feedforward_m_s
        if ff is not None and state.t_s - target.received_s > timeout:
            self.target = target = replace(target, feedforward_m_s=None)
            ff = None
        return goto(target.east_m, target.north_m, target.up_m, target.heading_rad, ff,
                    state, model, p, dt), events

    def after_step(self, prev: VehicleState, state: VehicleState,
                   in_building: bool) -> list[Outbound]:
        """Events after a physics tick: building entry, battery, landing, failsafes."""
        events: list[Outbound] = []
        p = self.params
        if in_building and not self.in_building:
            self.counters.building_entries += 1
            events.append(StatusTextOut(
                Severity.CRITICAL,
                f"Entered building at E{state.east_m:.0f} N{state.north_m:.0f} "
                f"U{state.up_m:.0f}"))
        self.in_building = in_building
        airborne = state.up_m > AIRBORNE_M
        if state.energy_j <= 0.0 and not self.battery_empty:
            self.battery_empty = True
            if airborne:
                self.mode = FlightMode.LAND
            events.append(StatusTextOut(Severity.EMERGENCY, "Battery empty: landing"
                                        if airborne else "Battery empty"))
        elif state.energy_j > 0.0:
            self.battery_empty = False
        capacity = self.model().battery_capacity_j
        pct = 100.0 * state.energy_j / capacity if capacity > 0 else 0.0
        action = BatteryFailsafeAction(int(p["BATT_FS_LOW_ACT"]))
        if (self.armed and airborne and not self.battery_failsafe and pct < p["BATT_LOW_PCT"]
                and action != BatteryFailsafeAction.NONE):
            self.battery_failsafe = True
            self.counters.battery_failsafes += 1
            mode = FlightMode.RTL if action == BatteryFailsafeAction.RTL else FlightMode.LAND
            if self.mode not in (FlightMode.LAND, mode):
                events += self._set_mode(mode, state)[1]
            events.append(StatusTextOut(Severity.CRITICAL,
                                        f"Battery failsafe {pct:.0f}%: {mode.name}"))
        gcs_action = GcsFailsafeAction(int(p["FS_GCS_ENABLE"]))
        if (self.armed and airborne and not self.gcs_failsafe
                and gcs_action != GcsFailsafeAction.DISABLED
                and self.last_heartbeat_s is not None
                and state.t_s - self.last_heartbeat_s > self.gcs_timeout_s()):
            self.gcs_failsafe = True
            self.counters.gcs_failsafes += 1
            mode = {GcsFailsafeAction.RTL: FlightMode.RTL, GcsFailsafeAction.HOLD:
                    FlightMode.LOITER, GcsFailsafeAction.LAND: FlightMode.LAND}[gcs_action]
            if self.mode != FlightMode.LAND:
                events += self._set_mode(mode, state)[1]
            events.append(StatusTextOut(Severity.CRITICAL, f"GCS failsafe: {mode.name}"))
        if self.armed and prev.up_m > AIRBORNE_M and not airborne and self.landing():
            self.armed = False
            events.append(StatusTextOut(Severity.INFO, "Landed: disarming"))
            if self.mode == FlightMode.AUTO:
                events += self.auto.touchdown(state, p)     # the LAND / RTL item is done
        return events + self.mission_protocol.update(state.t_s)


def _as_int(value: float) -> int | None:
    if not math.isfinite(value) or value != int(value) or abs(value) > 2 ** 31:
        return None
    return int(value)
