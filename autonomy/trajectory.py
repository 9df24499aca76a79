"""Known target trajectories: timed waypoints, piecewise linear in time (vectorised lookup)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autonomy.scenario import TargetSpec


@dataclass(frozen=True)
class Trajectory:
    """Positions q(t) of one target. Before the first waypoint it waits there; after the last it
    stays at the last one."""

    target_id: int
    t_s: np.ndarray        # (K,), strictly increasing
    east_m: np.ndarray     # (K,)
    north_m: np.ndarray    # (K,)

    @classmethod
    def from_spec(cls, spec: TargetSpec) -> "Trajectory":
        wps = spec.waypoints
        return cls(spec.id,
                   np.array([w.t_s for w in wps], dtype=float),
                   np.array([w.east_m for w in wps], dtype=float),
                   np.array([w.north_m for w in wps], dtype=float))

    def position(self, t_s: float) -> tuple[float, float]:
        return (float(np.interp(t_s, self.t_s, self.east_m)),
                float(np.interp(t_s, self.t_s, self.north_m)))

    def positions(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 2) east/north at each time in `t_s`."""
        t = np.asarray(t_s, dtype=float)
        return np.stack([np.interp(t, self.t_s, self.east_m),
                         np.interp(t, self.t_s, self.north_m)], axis=-1)

    def velocity(self, t_s: float) -> tuple[float, float]:
        """East/north velocity on the segment containing t (zero outside the waypoints)."""
        if len(self.t_s) < 2 or t_s < self.t_s[0] or t_s >= self.t_s[-1]:
            return 0.0, 0.0
        k = int(np.searchsorted(self.t_s, t_s, side="right")) - 1
        dt = self.t_s[k + 1] - self.t_s[k]
        return (float((self.east_m[k + 1] - self.east_m[k]) / dt),
                float((self.north_m[k + 1] - self.north_m[k]) / dt))
