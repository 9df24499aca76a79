"""The navigator's value types: what it is given (`PeerView`, `FleetView`, `TargetView`,
`NavigatorConfig`), what it keeps (`NavigatorState`, `NavigatorStats`) and what it returns
(`NavigatorOutput`, `NavEvent`). All re-exported by `autonomy.navigator`."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np

from autonomy import ahead
from autonomy.rrt import InterceptPlan
from autonomy.trajectory import Trajectory
from autonomy.vehicle import UnicycleCommand


@dataclass(frozen=True)
class PeerView:
    """Another UAV as this one knows it (shared over the fleet bus)."""

    uav_id: int
    east_m: float
    north_m: float
    heading_rad: float = 0.0
    speed_m_s: float = 0.0
    claim: int | None = None        # target id it pursues


@dataclass(frozen=True)
class FleetView:
    """Snapshot of the rest of the fleet: the other UAVs, and the shared last visit time per
    target id (absent: never visited)."""

    peers: tuple[PeerView, ...] = ()
    last_visit_s: Mapping[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class TargetView:
    """A target's observed position now and its predicted trajectory."""

    target_id: int
    east_m: float
    north_m: float
    trajectory: Trajectory


@dataclass(frozen=True)
class NavigatorConfig:
    track_tolerance_m: float = 25.0      # target this far off its predicted track: replan
    deviation_tolerance_m: float = 15.0  # UAV this far off its planned path: replan
    revalidate_period_s: float = 5.0     # re-run the motion check on the rest of the path
    retry_period_s: float = 1.0          # after a decision found no plan


class Mode(enum.Enum):
    DECIDE = "decide"        # no NN yet (start, or the NN was surveyed)
    PURSUE = "pursue"        # following the plan to the NN
    AVOID = "avoid"          # giving way to a smaller-id UAV within d_safe
    FALLBACK = "fallback"    # no plan found: safe flight, retry later


class EventKind(enum.Enum):
    CHOSE = "chose"                  # a new NN and its plan
    REPLANNED = "replanned"          # a new plan to the same NN
    SURVEYED = "surveyed"            # the NN was surveyed
    PLAN_FAILED = "plan_failed"      # no candidate had a plan: safe flight
    AVOID_STARTED = "avoid_started"
    AVOID_ENDED = "avoid_ended"


@dataclass(frozen=True)
class NavEvent:
    t_s: float
    kind: EventKind
    target_id: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class NavigatorStats:
    plans: int = 0                              # intercept plans (one per target per call)
    found: int = 0
    failures: int = 0                           # plans without an intercept
    failed_decisions: int = 0                   # decisions where no candidate had a plan
    nodes: int = 0                              # tree vertices grown (each tree once)
    plan_times_s: tuple[float, ...] = ()        # per plan: time until it was settled
    decision_times_s: tuple[float, ...] = ()    # per planner call (a decision: all its
                                                # candidates; a replan: one target)
    prepared: int = 0                           # decisions made ahead (plan-ahead)
    adopted: int = 0                            # of which taken over at the survey

    def plus(self, other: "NavigatorStats") -> "NavigatorStats":
        """Both calls' counts (a decision prepared ahead adds its own to the UAV's)."""
        return NavigatorStats(
            self.plans + other.plans, self.found + other.found,
            self.failures + other.failures, self.failed_decisions + other.failed_decisions,
            self.nodes + other.nodes, self.plan_times_s + other.plan_times_s,
            self.decision_times_s + other.decision_times_s, self.prepared + other.prepared,
            self.adopted + other.adopted)

    def p(self, q: float, decisions: bool = False) -> float | None:
        values = self.decision_times_s if decisions else self.plan_times_s
        return float(np.percentile(values, q)) if values else None


@dataclass(frozen=True)
class NavigatorState:
    mode: Mode = Mode.DECIDE
    nn: int | None = None
    chosen_at_s: float = -math.inf
    plan: InterceptPlan | None = None
    plan_track: Trajectory | None = None    # the prediction the plan was made against
    plan_may_shade: bool = False            # energy-margin rule: the plan crosses shadow
    checked_at_s: float = -math.inf
    retry_at_s: float = -math.inf
    avoiding: tuple[int, ...] = ()
    stats: NavigatorStats = NavigatorStats()
    ahead: "ahead.PreparedDecision | None" = None   # the next decision, made ahead
    ahead_for: InterceptPlan | None = None    # the plan a preparation was last made for


@dataclass(frozen=True)
class NavigatorOutput:
    command: UnicycleCommand
    events: tuple[NavEvent, ...]
    mode: Mode
    nn: int | None


def count_call(stats: NavigatorStats, plans: Sequence[InterceptPlan],
               elapsed_s: float) -> NavigatorStats:
    """Add one planner call (one tree, one plan per target) to the stats."""
    found = sum(p.found for p in plans)
    return replace(stats, plans=stats.plans + len(plans), found=stats.found + found,
                   failures=stats.failures + len(plans) - found,
                   nodes=stats.nodes + max((p.nodes for p in plans), default=0),
                   plan_times_s=stats.plan_times_s + tuple(p.plan_time_s for p in plans),
                   decision_times_s=stats.decision_times_s + (elapsed_s,))
