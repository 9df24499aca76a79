"""Coverage s_j(t) (eq. 11) and revisit time tau_j (eq. 12).

A *visit* is one maximal stretch of time during which the target is covered by at least one
UAV (Definition 1: within R horizontally and with LoS). Coverage is observed at sample instants;
two covered samples at most `merge_gap_s` apart belong to the same stretch (the sampler's own
period, so a stretch is never split by sampling alone). Visits reported by several UAVs, or the
same visit reported twice, merge by union of their intervals, so duplicates and out-of-order
reports never change the result.

Eq. 12 read literally: tau_j is the longest gap between the end of one visit and the start of
the next; with exactly one visit, ending at t1, tau_j = T - t1; with none, tau_j = T. (The time
before the first visit and after the last of several visits does not count in eq. 12;
`max_gap_with_ends_s` reports the stricter figure that includes both.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np


@dataclass(frozen=True, order=True)
class Visit:
    """One stretch of coverage of one target: [start_s, end_s]."""

    start_s: float
    end_s: float


def covered(uav_xy: np.ndarray, target_xy: np.ndarray, radius_m: np.ndarray | float,
            los: np.ndarray) -> np.ndarray:
    """Definition 1 for (U, 2) UAVs and (N, 2) targets: (U, N) distance test AND the given
    (U, N) LoS matrix."""
    d = np.linalg.norm(uav_xy[:, None, :] - target_xy[None, :, :], axis=-1)
    radius = np.asarray(radius_m, dtype=float).reshape(-1, 1) if np.ndim(radius_m) else radius_m
    return (d <= radius) & los


def merge_visits(visits: Iterable[Visit], merge_gap_s: float = 0.0) -> list[Visit]:
    """Union of intervals; idempotent and independent of order."""
    ordered = sorted(visits)
    merged: list[Visit] = []
    for v in ordered:
        if merged and v.start_s <= merged[-1].end_s + merge_gap_s:
            last = merged[-1]
            merged[-1] = Visit(last.start_s, max(last.end_s, v.end_s))
        else:
            merged.append(v)
    return merged


def visits_from_samples(t_s: np.ndarray, covered_flags: np.ndarray) -> list[Visit]:
    """Stretches of consecutive covered samples."""
    flags = np.asarray(covered_flags, dtype=bool)
    t = np.asarray(t_s, dtype=float)
    if flags.size == 0:
        return []
    edges = np.diff(np.concatenate([[False], flags, [False]]).astype(np.int8))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [Visit(float(t[a]), float(t[b])) for a, b in zip(starts, ends)]


def revisit_time(visits: Iterable[Visit], duration_s: float, merge_gap_s: float = 0.0) -> float:
    """tau_j of eq. 12 with the paper's end rules."""
    merged = merge_visits(visits, merge_gap_s)
    if not merged:
        return float(duration_s)
    if len(merged) == 1:
        return float(duration_s - merged[0].end_s)
    return float(max(b.start_s - a.end_s for a, b in zip(merged[:-1], merged[1:])))


def max_gap_with_ends_s(visits: Iterable[Visit], duration_s: float,
                        merge_gap_s: float = 0.0) -> float:
    """Longest uncovered stretch of [0, T], counting the start and the end."""
    merged = merge_visits(visits, merge_gap_s)
    marks = [0.0] + [x for v in merged for x in (v.start_s, v.end_s)] + [duration_s]
    return float(max(marks[k + 1] - marks[k] for k in range(0, len(marks), 2)))
