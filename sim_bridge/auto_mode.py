"""AUTO: the stored mission flown one navigation item at a time, with the same guidance laws
(sim_bridge.guidance) and so the same limits as GUIDED; the failsafes and the building check
of Autopilot.after_step apply in every mode.

As ArduCopter's ModeAuto (ArduCopter/mode_auto.cpp) and AP_Mission: entering AUTO resumes at
the current item (MIS_RESTART = 0); a navigation item that is done is reported with
MISSION_ITEM_REACHED and MISSION_CURRENT moves on; DO_ items act at once and are not
reported; after the last item the vehicle holds where it is (still in AUTO), and the next
entry to AUTO starts again from item 1. Lat/lon both 0 in an item means "where the vehicle
is when the item starts", as in ArduPilot.
"""

from __future__ import annotations

import math

from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState
from sim_bridge.guidance import TAKEOFF_DONE_M, ReturnHome, climb_to, goto, rtl_height_m
from sim_bridge.messages import (
    Cmd, MissionCurrentOut, MissionItem, MissionItemReachedOut, MissionState, Outbound,
)
from sim_bridge.mission import NAV_COMMANDS, MissionStore
from sim_bridge.params import ParamStore
from sim_bridge.telemetry import Home

AIRBORNE_M = 0.05


class AutoRunner:
    def __init__(self, store: MissionStore, home: Home):
        self.store = store
        self.home = home
        self.item: MissionItem | None = None
        self.seq = 0
        self.started_s = 0.0
        self.hold_from_s: float | None = None    # a waypoint's hold time runs from here
        self.anchor: tuple[float, float, float] = (0.0, 0.0, 0.0)   # where the item started
        self.speed_m_s: float | None = None      # DO_CHANGE_SPEED
        self.rtl: ReturnHome | None = None

    # --- entry -----------------------------------------------------------------------------
    def first_nav_command(self) -> int | None:
        store = self.store
        start = 1 if store.state == MissionState.COMPLETE else store.current
        for seq in range(start, store.count):
            if store.items[seq].command in NAV_COMMANDS:
                return store.items[seq].command
        return None

    def start(self, state: VehicleState, params: ParamStore) -> list[Outbound]:
        store = self.store
        if store.state == MissionState.COMPLETE or not 1 <= store.current < store.count:
            store.current = 1
        store.state = MissionState.ACTIVE
        return self._load(store.current, state, params)

    def _load(self, seq: int, state: VehicleState, params: ParamStore) -> list[Outbound]:
        self.seq = seq
        self.item = self.store.items[seq]
        self.started_s = state.t_s
        self.hold_from_s = None
        self.anchor = (state.east_m, state.north_m, state.up_m)
        self.rtl = None
        if self.item.command == Cmd.NAV_RETURN_TO_LAUNCH:
            self.rtl = ReturnHome(rtl_height_m(state, params))
        return [MissionCurrentOut(seq)]

    @property
    def landing(self) -> bool:
        """Flying a LAND item, or the descent of an RTL item (disarm on touchdown)."""
        item = self.item
        if item is None or self.store.state != MissionState.ACTIVE:
            return False
        if item.command == Cmd.NAV_LAND:
            return True
        return item.command == Cmd.NAV_RETURN_TO_LAUNCH and self.rtl is not None \
            and self.rtl.landing

    # --- per tick ----------------------------------------------------------------------------
    def control(self, state: VehicleState, model: VehicleModel, params: ParamStore,
                dt_s: float) -> tuple[UnicycleCommand, list[Outbound]]:
        events: list[Outbound] = []
        # DO_ items act at once; a few in a row are taken in one tick.
        for _ in range(self.store.count):
            item = self.item
            if self.store.state != MissionState.ACTIVE or item is None:
                # Mission complete (or none): hold where it is, still in AUTO.
                return UnicycleCommand(0.0, 0.0, 0.0), events
            if item.command in NAV_COMMANDS:
                break
            if item.command == Cmd.DO_CHANGE_SPEED and item.params[1] > 0.0:
                self.speed_m_s = item.params[1]
            events += self._advance(state, params, reached=False)
        command, done = self._nav(state, model, params, dt_s)
        if done:
            events += self._advance(state, params, reached=True)
        return command, events

    def touchdown(self, state: VehicleState, params: ParamStore) -> list[Outbound]:
        """The vehicle landed (and disarmed) flying a LAND or RTL item: that item is done."""
        if not self.landing:
            return []
        return self._advance(state, params, reached=True)

    def _advance(self, state: VehicleState, params: ParamStore, reached: bool) -> list[Outbound]:
        events: list[Outbound] = [MissionItemReachedOut(self.seq)] if reached else []
        store = self.store
        if self.seq + 1 >= store.count:
            store.state = MissionState.COMPLETE
            self.item = None
            return events
        store.current = self.seq + 1
        return events + self._load(store.current, state, params)

    def _target(self, item: MissionItem) -> tuple[float, float]:
        if item.east_m is None or item.north_m is None:
            return self.anchor[0], self.anchor[1]
        return item.east_m, item.north_m

    def _nav(self, state: VehicleState, model: VehicleModel, params: ParamStore,
             dt_s: float) -> tuple[UnicycleCommand, bool]:
        item = self.item
        airborne = state.up_m > AIRBORNE_M
        if item.command == Cmd.NAV_TAKEOFF:
            climb = climb_to(item.up_m, state, model, params, dt_s)
            done = state.up_m >= item.up_m - TAKEOFF_DONE_M
            return UnicycleCommand(0.0, 0.0, 0.0 if done else climb), done
        if item.command == Cmd.NAV_RETURN_TO_LAUNCH:
            cmd = self.rtl.command(state, self.home.east_m, self.home.north_m, model, params,
                                   dt_s)
            return cmd, self.rtl.landing and not airborne
        east, north = self._target(item)
        radius = item.params[1] if item.command == Cmd.NAV_WAYPOINT and item.params[1] > 0.0 \
            else params["WP_RADIUS_M"]
        far = math.hypot(east - state.east_m, north - state.north_m) >= radius
        if item.command == Cmd.NAV_LAND:
            if far and airborne:
                return goto(east, north, state.up_m, None, None, state, model, params, dt_s,
                            max_speed_m_s=self.speed_m_s), False
            return UnicycleCommand(0.0, 0.0, -model.max_climb_rate_m_s), not airborne
        # NAV_WAYPOINT: reach it (horizontally and in height), then hold p1 seconds.
        cmd = goto(east, north, item.up_m, None, None, state, model, params, dt_s,
                   radius_m=radius, max_speed_m_s=self.speed_m_s)
        if far or abs(item.up_m - state.up_m) > TAKEOFF_DONE_M:
            return cmd, False
        if self.hold_from_s is None:
            self.hold_from_s = state.t_s
        hold_s = item.params[0] if item.params[0] > 0.0 else 0.0
        return cmd, state.t_s - self.hold_from_s >= hold_s
