"""The values the service's parts hand each other (docs/onboard.md, "Parts"): what the vehicle
reported, what the planner decided. The parts import this module, never each other, so each
can be built and tested with only the real thing on its other side."""

from __future__ import annotations

import threading
from dataclasses import dataclass

from autonomy.navigator import Mode
from autonomy.rrt import InterceptPlan
from autonomy.vehicle import UnicycleCommand

AIRBORNE_M = 1.0                 # reported height above which the vehicle is flying
VISIT_PUBLISH_PERIOD_S = 1.0     # a visit going on is republished this often (sim s)


@dataclass(frozen=True)
class Reported:
    """The vehicle as its telemetry last described it (sim time of arrival)."""

    t_s: float
    east_m: float
    north_m: float
    up_m: float
    heading_rad: float
    speed_m_s: float
    yaw_rate_rad_s: float


@dataclass(frozen=True)
class VehicleStatus:
    """What the fleet is told about the vehicle: the session's view of it at one moment."""

    reported: Reported | None
    mode_name: str                  # a fleet.schema.UavMode value
    battery_pct: float | None
    sunlit: bool | None             # the autopilot's SUNLIT report, None: not sent


@dataclass(frozen=True)
class Guidance:
    """What the planner last decided, for the control loop: from `from_s` on, follow `plan`
    (if any) else fly `command`."""

    from_s: float
    plan: InterceptPlan | None
    command: UnicycleCommand
    mode: Mode
    nn: int | None
    claim: int | None
    intercept_t_s: float | None


class GuidanceSlot:
    """Where the planner thread leaves guidance and the control loop picks it up.

    `current` is what is flown now; `pending` takes over once the control loop reaches its
    `from_s` (it was planned for that moment). The lock makes the pair change together: a
    hold while deciding must also drop a pending plan made before the decision."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.current: Guidance | None = None
        self.pending: Guidance | None = None

    def hold(self, guidance: Guidance) -> None:
        """Fly this at once, dropping anything pending (the planner is deciding)."""
        with self._lock:
            self.current, self.pending = guidance, None

    def offer(self, guidance: Guidance) -> None:
        """Take this over at its `from_s`."""
        with self._lock:
            self.pending = guidance

    def take(self, t_s: float) -> Guidance | None:
        """The guidance to fly at `t_s` (the control loop's call)."""
        with self._lock:
            pending = self.pending
            if pending is not None and t_s >= pending.from_s:
                self.current, self.pending = pending, None
            return self.current
