"""Alg. 2 and 3: which target a UAV pursues next.

- Uncertainty gamma_j(t) (Fig. 6): zero for sigma seconds after the last visit, then
  non-decreasing: "linear" (t - t_last - sigma), "quadratic" (its square), "step" (1). A target
  never visited counts from t = 0.
- lambda_j = gamma_j / L_j (eq. 16) with L_j the length of the Alg. 1 path; the nearest
  neighbour (NN) is the largest lambda. Ties (e.g. at t = 0 every gamma is 0) go to the shorter
  path, then to the smaller target id, so the choice is deterministic.
- Policies: "nn_lambda" (the paper), "nn_distance" (lambda = 1 / L), "max_gamma" (longest
  unvisited first, ties to the shorter path), "random" (uniform over targets with a plan).
  A target without a found plan is never chosen.
- Partition (eq. 17): each target goes to the UAV nearest to it horizontally, ties to the
  smaller UAV id. A UAV chooses among its own partition minus targets claimed by others.
  A UAV whose candidate set is empty (empty partition, or everything in it claimed) falls back
  to every target not claimed by another UAV; if that is empty too it has nothing to pursue.

All functions are pure; `rng` is passed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from autonomy.rrt import InterceptPlan
from autonomy.scenario import PlannerSettings

UNCERTAINTY_SHAPES = ("linear", "quadratic", "step")
POLICIES = ("nn_lambda", "nn_distance", "max_gamma", "random")
# A plan from a UAV already covering its target has L = 0; lambda = gamma / max(L, this).
MIN_PATH_M = 1.0


def uncertainty(t_s: float, last_visit_s: float | None, settings: PlannerSettings) -> float:
    """gamma_j(t) for a target last seen at `last_visit_s` (None: never; counts from 0)."""
    since = t_s - (0.0 if last_visit_s is None else last_visit_s) - settings.sigma_s
    if since <= 0.0:
        return 0.0
    shape = settings.uncertainty
    if shape == "linear":
        return since
    if shape == "quadratic":
        return since * since
    if shape == "step":
        return 1.0
    raise ValueError(f"unknown uncertainty shape {shape!r} (one of {', '.join(UNCERTAINTY_SHAPES)})")


def partition(uav_xy: Mapping[int, tuple[float, float]],
              target_xy: Mapping[int, tuple[float, float]]) -> dict[int, tuple[int, ...]]:
    """Eq. 17: uav id -> ids of the targets nearest to it (ties to the smaller UAV id). Every
    UAV id is a key, possibly with an empty tuple."""
    uav_ids = sorted(uav_xy)
    out: dict[int, list[int]] = {u: [] for u in uav_ids}
    if not uav_ids:
        return {}
    ups = np.array([uav_xy[u] for u in uav_ids], dtype=float).reshape(-1, 2)
    for tid in sorted(target_xy):
        q = np.asarray(target_xy[tid], dtype=float)
        d = np.hypot(ups[:, 0] - q[0], ups[:, 1] - q[1])
        # argmin returns the first minimum: the smaller id on ties (ids are sorted).
        out[uav_ids[int(np.argmin(d))]].append(tid)
    return {u: tuple(ts) for u, ts in out.items()}


def candidates(own_id: int, parts: Mapping[int, Sequence[int]],
               claims_by_others: Mapping[int, int | None], all_targets: Sequence[int]
               ) -> tuple[int, ...]:
    """Targets UAV `own_id` may choose: its partition minus others' claims; if that is empty,
    every target not claimed by another UAV."""
    claimed = {c for u, c in claims_by_others.items() if u != own_id and c is not None}
    mine = tuple(t for t in parts.get(own_id, ()) if t not in claimed)
    if mine:
        return mine
    return tuple(t for t in sorted(all_targets) if t not in claimed)


@dataclass(frozen=True)
class Scored:
    """One candidate of a decision: its plan, gamma and the policy's score (larger wins)."""

    target_id: int
    plan: InterceptPlan
    gamma: float
    score: float


def score(plan: InterceptPlan, gamma: float, policy: str) -> float:
    length = max(plan.length_m, MIN_PATH_M)
    if policy == "nn_lambda":
        return gamma / length
    if policy == "nn_distance":
        return 1.0 / length
    if policy == "max_gamma":
        return gamma
    if policy == "random":
        return 0.0
    raise ValueError(f"unknown policy {policy!r} (one of {', '.join(POLICIES)})")


def choose(plans: Sequence[InterceptPlan], gammas: Mapping[int, float], policy: str,
           rng: np.random.Generator) -> Scored | None:
    """The NN among the found plans, or None when no plan was found."""
    found = [p for p in plans if p.found]
    if not found:
        return None
    scored = [Scored(p.target_id, p, gammas[p.target_id],
                     score(p, gammas[p.target_id], policy)) for p in found]
    if policy == "random":
        return scored[int(rng.integers(0, len(scored)))]
    return max(scored, key=lambda s: (s.score, -s.plan.length_m, -s.target_id))
