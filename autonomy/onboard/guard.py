"""The control guard: one velocity setpoint per control period, from the guidance in force and
the reported pose, made safe to hold before it is sent (docs/onboard.md, "Guidance").

`controller.py` has the pure tracking law and arc checks; this part adds what they need from
the running service (the guard horizon at this speed-up, the report's age) and keeps the
control statistics. Runs on the control loop's thread; the planner thread reads `command`.
"""

from __future__ import annotations

from typing import Callable

from autonomy.onboard import controller
from autonomy.onboard.config import OnboardConfig
from autonomy.onboard.log import EventLog
from autonomy.onboard.state import GuidanceSlot, Reported
from autonomy.vehicle import UnicycleCommand, VehicleModel
from autonomy.world import World

GUARD_HORIZON_S = 0.5          # the setpoint held this long must stay clear of buildings,
GUARD_LATENCY_WALL_S = 0.05     # plus this much wall time of link and loop latency
GUARD_TICK_S = 0.1              # an autopilot control tick: when a timeout is noticed


class ControlGuard:
    def __init__(self, config: OnboardConfig, world: World, model: VehicleModel,
                 slot: GuidanceSlot, send: Callable[[controller.Setpoint], None],
                 log: EventLog) -> None:
        self.config = config
        self.world = world
        self.model = model
        self.slot = slot
        self.send = send
        self.log = log
        self._no_margin = config.scenario.planner.shadow_rule == "no_margin"
        # The command last sent, for the planner to predict from: replaced whole.
        self.command = UnicycleCommand()
        self._last_setpoint_s: float | None = None
        self.max_setpoint_gap_s = 0.0
        self.max_tracking_error_m = 0.0
        self.guard_stops = 0
        self.guard_slowdowns = 0
        self.setpoints = 0

    def interrupted(self) -> None:
        """The setpoint stream stopped (a lost link): the gap until it resumes is not a
        control gap."""
        self._last_setpoint_s = None

    def guarded(self, t: float, rep: Reported, sp: controller.Setpoint) -> controller.Setpoint:
        """The setpoint made safe to hold, not just for the guard horizon but for as long as
        the autopilot would hold it if no other came (GUID_TIMEOUT): a stalled control loop
        (10 services on 2 cores at x5 stalled for up to 20 vehicle seconds) must not leave
        the vehicle on an arc into a wall or a shadow. Slowed if that is enough, else hover."""
        # From the report's time, not now: a starved loop acts on a report that is already
        # old (a SITL run flew 3.5 s of a 3 s-checked setpoint into a wall). The wall-time
        # latency allowance of the short guard is not added to GUID_TIMEOUT: the autopilot
        # counts its timeout in vehicle time from when the setpoint arrived; adding it made
        # a 5 s+ horizon at x40 and hovered UAVs next to every wall.
        age_s = max(0.0, t - rep.t_s)
        hold_s = max(GUARD_HORIZON_S + GUARD_LATENCY_WALL_S * self.config.speedup,
                     self.config.control.guided_timeout_s + GUARD_TICK_S) + age_s
        safe = controller.stall_safe(sp, rep.east_m, rep.north_m, rep.up_m, rep.heading_rad,
                                     hold_s, self.world,
                                     shadow_t_s=t if self._no_margin else None)
        if safe is None:
            self.guard_stops += 1
            if self.guard_stops % 50 == 1:
                self.log.warning("guard_hover", t_s=t, count=self.guard_stops,
                                 east_m=rep.east_m, north_m=rep.north_m)
            return controller.hover(sp)
        if safe is not sp:
            self.guard_slowdowns += 1
        return safe

    def control(self, t: float, rep: Reported | None) -> None:
        """One setpoint at `t` from the report `rep` (none without a report)."""
        if rep is None:
            return
        guidance = self.slot.take(t)
        plan = guidance.plan if guidance is not None else None
        fallback = guidance.command if guidance is not None else UnicycleCommand()
        sp = controller.setpoint(t, rep.east_m, rep.north_m, rep.up_m, rep.heading_rad, plan,
                                 fallback, self.config.altitude_m, self.model,
                                 self.config.control)
        sp = self.guarded(t, rep, sp)
        self.send(sp)
        self.command = sp.command
        if sp.tracking_error_m is not None:
            self.max_tracking_error_m = max(self.max_tracking_error_m, sp.tracking_error_m)
        if self._last_setpoint_s is not None:
            self.max_setpoint_gap_s = max(self.max_setpoint_gap_s, t - self._last_setpoint_s)
        self._last_setpoint_s = t
        self.setpoints += 1
