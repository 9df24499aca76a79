"""Alg. 1: an RRT that intercepts a moving target (paper section 4.2).

The loop reads like the paper's pseudocode:

    tree = [x(t0)]
    until some vertex of timestamp k has d(t0 + k delta) <= R and LoS to q(t0 + k delta):
        s     = sample(D, goal-biased toward the target's predicted positions)
        x     = nearest(tree, s)
        x_new = steer(x, s)              # the control within limits that ends closest to s
        if is_valid(motion x -> x_new):  # buildings taller than z, shadows, area D
            add x_new (parent x, control, timestamp k + 1)

Choices (documented in docs/planner.md):
- Goal bias: with probability `goal_bias` the sample is the target's predicted position
  q(t0 + k delta) at a step k drawn uniformly from the steps at which the target is not yet
  provably out of reach (|q - p0| <= v k delta + R). Such a sample is then *connected*:
  from its nearest vertex the tree is extended greedily, one step at a time, toward the
  target's position at the end of each step, until the target is reached, the motion becomes
  invalid, or the horizon ends (RRT-Connect's CONNECT, for a moving goal). The valid prefix
  is kept.
- Random samples are drawn in D within FOCUS_MARGIN_M of the box around the start and the
  target's reachable positions, 32 per round; each is steered toward for up to EXTEND_STEPS.
- Controls: v in {+v_cmd, -v_cmd} (the paper lets the UAV back up; |v| from the speed policy),
  omega in {-1, -1/2, 0, 1/2, 1} x Omega_max; the one whose end point lies nearest the sample.
- Several targets (`plan_intercepts`, one Alg. 2 step): a motion's validity does not depend on
  the target, so one tree serves them all; each plan is the branch to its own target.
- Motion check (exact, `WorldMotionCheck`): each step's arc is split into SUBSTEPS sub-arcs;
  each sub-arc lies inside the triangle of its chord and its two end tangents, so the three
  sides of every triangle are checked (segments; their ends keep the corners in the convex D).
  A polygon cannot hide inside a triangle a few metres wide, so this is exact for the arc, not
  an approximation. The navigator plans with the conservative grid of `autonomy.plan_grid`.
- Termination is tested at vertex times t0 + k delta, as in the paper.

Pure: no clock except the injected `clock` (used only for the deadline and `plan_time_s`),
randomness only from the passed `np.random.Generator`, so the same rng state gives the same plan.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from autonomy.scenario import PlannerSettings
from autonomy.trajectory import Trajectory
from autonomy.vehicle import VehicleModel, VehicleState, move, wrap_angle

# Fractions of Omega_max tried by `steer`; five turn rates are enough for the tree to bend
# around corners, and keep each expansion a handful of numpy ops.
TURN_FRACTIONS = (-1.0, -0.5, 0.0, 0.5, 1.0)
# Sub-arcs per step for the motion check: at 10 m/s and delta = 1 s a side is <= 2.5 m.
SUBSTEPS = 4
# Steps an ordinary sample is steered toward before the next sample (RRT-Connect's EXTEND
# repeated): fewer, longer growth rounds.
EXTEND_STEPS = 4
# Random samples are drawn this far around the start and the target's reachable positions.
FOCUS_MARGIN_M: float | None = 150.0
# Greedy connect length cap, in steps, so one goal sample cannot eat the whole budget.
CONNECT_STEPS = 80
# The pursuit is checked and added in chunks so a blocked pursuit stops early.
CONNECT_CHUNK = 8
# Steps a pursuit continues inside R, for the camera to see past a wall.
CONNECT_CLOSE_STEPS = 3
# Node budget of a tree shared by several targets, in units of max_nodes: one tree for n
# targets replaces n trees, but n x max_nodes would let one hard target stall a decision.
SHARED_TREE_BUDGET = 2.0
# Entries of a motion check's time -> sun memo before it is cleared.
_SUN_MEMO_SIZE = 100_000


class SunMemo:
    """`world.sun_state(t)` memoised per exact time: motion checks ask for the same few plan
    times over and over, and only a changed sun state needs new shadow geometry."""

    def __init__(self, world) -> None:
        self.world = world
        self._by_t: dict[float, object] = {}

    def __call__(self, t_s: float):
        sun = self._by_t.get(t_s)
        if sun is None:
            if len(self._by_t) >= _SUN_MEMO_SIZE:
                # Plans start at ever later times on a long mission: keep the memo bounded.
                self._by_t.clear()
            sun = self.world.sun_state(t_s)
            self._by_t[t_s] = sun
        return sun
# Probe length for the start check: a point is valid when a zero-length move from it is.
_PROBE_M = 1e-6


class PlanStatus(enum.Enum):
    FOUND = "found"
    NODE_BUDGET = "node_budget"
    DEADLINE = "deadline"
    START_INVALID = "start_invalid"
    NO_TARGET_IN_HORIZON = "no_target_in_horizon"


@dataclass(frozen=True)
class PathPoint:
    """One vertex of the path; (speed, yaw rate) is the control applied FROM this point for one
    step (zero at the last point)."""

    t_s: float
    east_m: float
    north_m: float
    heading_rad: float
    speed_m_s: float
    yaw_rate_rad_s: float


@dataclass(frozen=True)
class InterceptPlan:
    status: PlanStatus
    target_id: int
    path: tuple[PathPoint, ...]
    length_m: float
    intercept_t_s: float | None
    nodes: int
    plan_time_s: float
    reason: str
    step_s: float = 1.0

    @property
    def found(self) -> bool:
        return self.status is PlanStatus.FOUND

    @property
    def start_t_s(self) -> float:
        return self.path[0].t_s if self.path else math.nan

    def point_at(self, t_s: float) -> PathPoint | None:
        """The path point whose step contains t (None outside [start, intercept))."""
        if not self.path:
            return None
        k = int(math.floor((t_s - self.path[0].t_s) / self.step_s + 1e-9))
        if k < 0 or k >= len(self.path) - 1:
            return None
        return self.path[k]


class MotionCheck(Protocol):
    """Validity of straight horizontal segments at altitude z flown around time t:
    (S, 2) starts, (S, 2) ends, (S,) times -> (S,) bool."""

    def __call__(self, a_xy: np.ndarray, b_xy: np.ndarray, t_s: np.ndarray) -> np.ndarray: ...


class WorldMotionCheck:
    """The default check: inside D, clear of buildings taller than z (with the world's safety
    radius) and never inside a shadow (the paper's no-margin rule), with the sun of time t."""

    def __init__(self, world, *, shadows: bool = True) -> None:
        """`shadows=False`: buildings and D only (`shadow_rule: energy_margin`)."""
        self.world = world
        self.shadows = bool(shadows)
        self._sun = SunMemo(world)


    def __call__(self, a_xy: np.ndarray, b_xy: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        a_xy = np.asarray(a_xy, dtype=float).reshape(-1, 2)
        b_xy = np.asarray(b_xy, dtype=float).reshape(-1, 2)
        t = np.broadcast_to(np.asarray(t_s, dtype=float), (len(a_xy),))
        ok = self.world.in_area(a_xy) & self.world.in_area(b_xy)
        idx = np.flatnonzero(ok)
        if idx.size:
            ok[idx] = self.world.obstacle_free(a_xy[idx], b_xy[idx])
        idx = np.flatnonzero(ok)
        if idx.size and self.shadows:
            t_lo, t_hi = float(t[idx].min()), float(t[idx].max())
            sun_lo = self._sun(t_lo)
            # The sun moves one way over a plan's horizon: equal at both ends means constant.
            if sun_lo == self._sun(t_hi):
                if sun_lo.elevation_rad <= 0.0:
                    ok[idx] = False
                else:
                    ok[idx] = self.world.segments_sunlit(a_xy[idx], b_xy[idx], t_lo)
                return ok
            unique_t, inverse = np.unique(t[idx], return_inverse=True)
            suns = [self._sun(float(u)) for u in unique_t]
            groups: dict[object, list[int]] = {}
            for u, sun in enumerate(suns):
                groups.setdefault(sun, []).append(u)
            for sun, members in groups.items():
                sel = idx[np.isin(inverse, members)]
                rep_t = float(unique_t[members[0]])
                if sun.elevation_rad <= 0.0:
                    ok[sel] = False
                else:
                    ok[sel] = self.world.segments_sunlit(a_xy[sel], b_xy[sel], rep_t)
        return ok


def cruise_speed_m_s(model: VehicleModel, settings: PlannerSettings) -> float:
    """|v| the planner flies at: v_opt of eq. 4 (the paper's energy rule) or V_max."""
    if settings.speed_policy == "v_max":
        return model.max_speed_m_s
    if settings.speed_policy != "v_opt":
        raise ValueError(f"unknown speed policy {settings.speed_policy!r}")
    v_opt, _ = model.power.optimal()
    return min(v_opt, model.max_speed_m_s)


# --- geometry of one step ---------------------------------------------------------------------
def move_many(x: np.ndarray, y: np.ndarray, th: np.ndarray, v: np.ndarray, w: np.ndarray,
              dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`autonomy.vehicle.move` over arrays (same formula, same straight-line branch)."""
    dth = w * dt_s
    straight = np.abs(dth) < 1e-9
    safe_w = np.where(straight, 1.0, w)
    radius = v / safe_w
    nth = th + dth
    mid = th + 0.5 * dth
    dist = v * dt_s
    xs = np.where(straight, x + dist * np.cos(mid), x + radius * (np.sin(nth) - np.sin(th)))
    ys = np.where(straight, y + dist * np.sin(mid), y - radius * (np.cos(nth) - np.cos(th)))
    return xs, ys, nth


def arc_coefficients(v: np.ndarray, w: np.ndarray, dt_s) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) with move(x, y, th, v, w, dt) = (x + a cos th + b sin th, y + a sin th - b cos th,
    th + w dt): the arc of eq. 1 in the vehicle's own frame, branch-free (sinc) so it holds for
    straight lines too."""
    d = w * dt_s
    dist = v * dt_s
    a = dist * np.sinc(d / np.pi)                       # r sin d
    b = -dist * (0.5 * d) * np.sinc(d / (2 * np.pi)) ** 2  # r (cos d - 1)
    return a, b


def motion_triangles(x: np.ndarray, y: np.ndarray, th: np.ndarray, v: np.ndarray,
                     w: np.ndarray, dt_s: float, substeps: int = SUBSTEPS
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For M motions: the sides (M, 3*substeps, 2) starts and ends of the triangles that contain
    each sub-arc, and their corners (M, 2*substeps+1, 2).

    A sub-arc from P (heading th) turning by dth lies in the triangle P, T, P' where T is where
    the tangents at both ends meet, at signed distance v * tan(w h / 2) / w from P along th."""
    h = dt_s / substeps
    px, py, pth = [x], [y], [th]
    for _ in range(substeps):
        nx, ny, nth = move_many(px[-1], py[-1], pth[-1], v, w, h)
        px.append(nx)
        py.append(ny)
        pth.append(nth)
    P = np.stack([np.stack(px, -1), np.stack(py, -1)], -1)            # (M, n+1, 2)
    heading = np.stack(pth[:-1], -1)                                  # (M, n)
    half = 0.5 * w * h
    small = np.abs(half) < 1e-9
    tdist = np.where(small, 0.5 * v * h, v * np.tan(half) / np.where(small, 1.0, w))
    T = P[:, :-1, :] + tdist[:, None, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    starts = np.concatenate([P[:, :-1], T, P[:, :-1]], axis=1)
    ends = np.concatenate([T, P[:, 1:], P[:, 1:]], axis=1)
    corners = np.concatenate([P, T], axis=1)
    return starts, ends, corners


# --- the tree -----------------------------------------------------------------------------
class _Tree:
    """Vertices as flat arrays: state (x, y, theta), control (v, omega) from the parent,
    parent index, timestamp k; and per target, whether a pursuit already started here."""

    def __init__(self, capacity: int, n_targets: int, max_k: int, x0: float, y0: float,
                 th0: float) -> None:
        self.max_k = max_k
        # For `nearest`: positions as rows, and |p|^2 (infinite once k reaches the horizon,
        # so such a vertex is never the nearest).
        self.xy = np.empty((capacity, 2))
        self.sq = np.full(capacity, np.inf)
        self.x = np.empty(capacity)
        self.y = np.empty(capacity)
        self.th = np.empty(capacity)
        self.v = np.zeros(capacity)
        self.w = np.zeros(capacity)
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.k = np.zeros(capacity, dtype=np.int64)
        self.connected = np.zeros((capacity, n_targets), dtype=bool)
        self.limit = capacity        # vertices allowed now (<= capacity)
        self.x[0], self.y[0], self.th[0] = x0, y0, th0
        self.xy[0] = x0, y0
        self.sq[0] = x0 * x0 + y0 * y0
        self.n = 1

    @property
    def full(self) -> bool:
        return self.n >= self.limit

    def add(self, x: float, y: float, th: float, v: float, w: float, parent: int) -> int:
        i = self.n
        self.x[i], self.y[i], self.th[i] = x, y, th
        self.v[i], self.w[i] = v, w
        self.parent[i] = parent
        k = self.k[parent] + 1
        self.k[i] = k
        self.xy[i] = x, y
        self.sq[i] = x * x + y * y if k < self.max_k else math.inf
        self.n += 1
        return i

    def branch(self, leaf: int) -> list[int]:
        out = [leaf]
        while self.parent[out[-1]] >= 0:
            out.append(int(self.parent[out[-1]]))
        return out[::-1]


@dataclass(frozen=True)
class _Goal:
    """One target of the search: its trajectory and the predicted positions it may be met at."""

    index: int
    trajectory: Trajectory
    q_k: np.ndarray           # (K + 1, 2) predicted positions q(t0 + k delta), k = 0..K
    goal_xy: np.ndarray       # (G, 2) those not provably out of reach
    box: tuple[float, float, float, float]


# --- the verbs of Alg. 1 ----------------------------------------------------------------------
def sample(rng: np.random.Generator, box: tuple[float, float, float, float],
           goals: Sequence[_Goal], goal_bias: float, count: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """`count` points in the box (east_min, north_min, east_max, north_max); each is, with
    probability goal_bias, a predicted position of one of the open targets instead.
    Returns (count, 2) points and, per point, the goal's index in `goals` (-1: random)."""
    u = rng.random(count)
    pts = np.column_stack([rng.uniform(box[0], box[2], count),
                           rng.uniform(box[1], box[3], count)])
    which = np.full(count, -1, dtype=np.int64)
    goal = np.flatnonzero(u < goal_bias)
    if goal.size:
        which[goal] = rng.integers(0, len(goals), goal.size)
        pick = rng.random(goal.size)
        for i, r in zip(goal.tolist(), pick.tolist()):
            g = goals[which[i]].goal_xy
            pts[i] = g[min(int(r * len(g)), len(g) - 1)]
    return pts, which


def sampling_box(area, x0: float, y0: float, goal_xy: np.ndarray
                 ) -> tuple[float, float, float, float]:
    """Where random samples are drawn: the part of D within FOCUS_MARGIN_M of the box around
    the start and the target's reachable predicted positions (all of D if the margin is None)."""
    a = (area.east_min_m, area.north_min_m, area.east_max_m, area.north_max_m)
    if FOCUS_MARGIN_M is None:
        return a
    m = FOCUS_MARGIN_M
    return (max(a[0], min(x0, goal_xy[:, 0].min()) - m),
            max(a[1], min(y0, goal_xy[:, 1].min()) - m),
            min(a[2], max(x0, goal_xy[:, 0].max()) + m),
            min(a[3], max(y0, goal_xy[:, 1].max()) + m))


def _union_box(goals: Sequence[_Goal]) -> tuple[float, float, float, float]:
    return (min(g.box[0] for g in goals), min(g.box[1] for g in goals),
            max(g.box[2] for g in goals), max(g.box[3] for g in goals))


def nearest(tree: _Tree, points: np.ndarray, max_k: int) -> np.ndarray:
    """Index of the vertex nearest (horizontally) to each point, among vertices that can still
    grow (timestamp below the horizon)."""
    n = tree.n
    # |p - x|^2 = |x|^2 - 2 p.x + |p|^2; the last term does not change the argmin.
    return np.argmin(tree.sq[None, :n] - 2.0 * (points @ tree.xy[:n].T), axis=1)


@dataclass(frozen=True)
class Controls:
    """The discrete control set of `steer` with each control's one-step arc precomputed."""

    speed_m_s: np.ndarray
    yaw_rate_rad_s: np.ndarray
    a: np.ndarray
    b: np.ndarray
    dtheta: np.ndarray
    dt_s: float = 1.0
    # Metres added to a control's distance to the sample when `steer` compares them: > 0 for
    # backing up, so the tree flies forward unless a reverse step gains more than this.
    penalty_m: np.ndarray | None = None
    _samples: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def build(cls, speed_m_s: float, max_yaw_rate_rad_s: float, dt_s: float,
              reverse_penalty_m: float = 0.0) -> "Controls":
        v = np.repeat([speed_m_s, -speed_m_s], len(TURN_FRACTIONS))
        w = np.tile(np.array(TURN_FRACTIONS) * max_yaw_rate_rad_s, 2)
        a, b = arc_coefficients(v, w, dt_s)
        penalty = np.where(v < 0.0, float(reverse_penalty_m), 0.0) if reverse_penalty_m else None
        return cls(v, w, a, b, w * dt_s, dt_s, penalty)

    def cost(self, d2: np.ndarray) -> np.ndarray:
        """What `steer` minimises over the controls (last axis): the squared distance, or,
        with a reverse penalty, the distance plus the penalty."""
        return d2 if self.penalty_m is None else np.sqrt(d2) + self.penalty_m

    def samples(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(C, n) arc offsets of each control at n evenly spaced times over one step."""
        hit = self._samples.get(n)
        if hit is None:
            u = np.linspace(0.0, self.dt_s, n)[None, :]
            hit = arc_coefficients(self.speed_m_s[:, None], self.yaw_rate_rad_s[:, None], u)
            self._samples[n] = hit
        return hit


def steer(x: np.ndarray, y: np.ndarray, th: np.ndarray, toward: np.ndarray,
          controls: Controls) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For M states, the control from the discrete set whose end point after delta is nearest
    to `toward` (M, 2). Returns the control indices and the end states (x, y, theta)."""
    c, s_ = np.cos(th)[:, None], np.sin(th)[:, None]
    ex = x[:, None] + controls.a * c + controls.b * s_
    ey = y[:, None] + controls.a * s_ - controls.b * c
    d2 = (ex - toward[:, 0:1]) ** 2 + (ey - toward[:, 1:2]) ** 2
    best = np.argmin(controls.cost(d2), axis=1)
    rows = np.arange(len(x))
    return best, ex[rows, best], ey[rows, best], th + controls.dtheta[best]


def is_valid(check: MotionCheck, x: np.ndarray, y: np.ndarray, th: np.ndarray, v: np.ndarray,
             w: np.ndarray, t_s: np.ndarray, dt_s: float, *, controls: Controls | None = None,
             control_index: np.ndarray | None = None) -> np.ndarray:
    """For M motions starting at times t_s: does the whole arc stay valid? A check that has
    `motions_valid(x, y, th, v, w, t_s, dt_s)` answers for whole arcs itself (the grid does);
    one with `arcs_valid` takes the planner's precomputed arc samples of each control."""
    arcs = getattr(check, "arcs_valid", None)
    if arcs is not None and controls is not None and control_index is not None:
        n = check.samples_per_arc(float(np.abs(controls.speed_m_s).max()) * dt_s)
        a_tab, b_tab = controls.samples(n)
        return arcs(x, y, th, a_tab[control_index], b_tab[control_index], t_s)
    fast = getattr(check, "motions_valid", None)
    if fast is not None:
        return fast(x, y, th, v, w, t_s, dt_s)
    starts, ends, _ = motion_triangles(x, y, th, v, w, dt_s)
    m, s = starts.shape[:2]
    h = dt_s / SUBSTEPS
    sub_t = t_s[:, None] + h * (np.arange(s) % SUBSTEPS)[None, :]
    ok_seg = check(starts.reshape(-1, 2), ends.reshape(-1, 2), sub_t.reshape(-1))
    # Every triangle corner is an end of some side, so a check that keeps segment ends in D
    # keeps the whole arc in D (D is convex).
    return ok_seg.reshape(m, s).all(axis=1)


def reached(world, target: Trajectory, radius_m: float, t0_s: float, dt_s: float,
            x: np.ndarray, y: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Termination test of Alg. 1 for vertices (x, y, k): d(t0 + k delta) <= R and camera LoS."""
    q = target.positions(t0_s + k * dt_s)
    close = np.hypot(x - q[:, 0], y - q[:, 1]) <= radius_m
    out = np.zeros(len(x), dtype=bool)
    idx = np.flatnonzero(close)
    if idx.size:
        out[idx] = world.camera_los(np.column_stack([x[idx], y[idx]]), q[idx])
    return out


# --- Alg. 1 ----------------------------------------------------------------------------------
def plan_intercept(start: VehicleState, target: Trajectory, world, model: VehicleModel,
                   radius_m: float, settings: PlannerSettings, rng: np.random.Generator, *,
                   is_valid: MotionCheck | None = None,
                   clock: Callable[[], float] = time.perf_counter,
                   speed_m_s: float | None = None, batch_size: int = 32) -> InterceptPlan:
    """Plan a path from `start` (pose and time) that brings the target under surveillance.

    `is_valid` replaces the default `WorldMotionCheck(world)` (e.g. to add other UAVs' paths);
    `clock` is read only for the deadline and the reported plan time."""
    return plan_intercepts(start, (target,), world, model, radius_m, settings, rng,
                           is_valid=is_valid, clock=clock, speed_m_s=speed_m_s,
                           batch_size=batch_size)[0]


def plan_intercepts(start: VehicleState, targets: Sequence[Trajectory], world,
                    model: VehicleModel, radius_m: float, settings: PlannerSettings,
                    rng: np.random.Generator, *, is_valid: MotionCheck | None = None,
                    clock: Callable[[], float] = time.perf_counter,
                    speed_m_s: float | None = None, batch_size: int = 32
                    ) -> tuple[InterceptPlan, ...]:
    """Alg. 1 for several targets from one start, as Alg. 2 needs: one tree rooted at x(t0)
    grows (goal samples biased toward every target not yet reached) until each target is
    reached or the budgets run out. The motions' validity does not depend on the target, so a
    single tree serves all of them; each plan is the tree's branch to its target's first
    intercept vertex. Budgets: the tree may grow to max_nodes vertices (SHARED_TREE_BUDGET x
    max_nodes when it serves more than one target); the deadline is deadline_s per target. A
    plan's `nodes` and `plan_time_s` are the tree's size and the elapsed time when that plan's
    target was first reached."""
    began = clock()
    n_t = len(targets)
    check = is_valid if is_valid is not None else WorldMotionCheck(world)
    dt = float(settings.step_s)
    t0 = float(start.t_s)
    max_k = max(1, int(math.floor(settings.horizon_s / dt + 1e-9)))
    v_cmd = float(speed_m_s) if speed_m_s is not None else cruise_speed_m_s(model, settings)
    v_cmd = min(abs(v_cmd), model.max_speed_m_s)
    controls = Controls.build(v_cmd, model.max_yaw_rate_rad_s, dt,
                              settings.reverse_penalty_m)
    share = SHARED_TREE_BUDGET if n_t > 1 else 1.0
    node_budget = max(2, int(settings.max_nodes * share))
    deadline_s = settings.deadline_s * max(1, n_t)
    results: list[InterceptPlan | None] = [None] * n_t

    def fail(j: int, status: PlanStatus, reason: str, nodes: int) -> None:
        results[j] = InterceptPlan(status, targets[j].target_id, (), 0.0, None, nodes,
                                   clock() - began, reason, dt)

    x0, y0, th0 = float(start.east_m), float(start.north_m), float(start.heading_rad)
    p0 = np.array([[x0, y0]])
    if not bool(check(p0, p0 + _PROBE_M, np.array([t0]))[0]):
        for j in range(n_t):
            fail(j, PlanStatus.START_INVALID,
                 "start is outside D, inside a building's safety zone or in shadow", 1)
        return tuple(results)
    tree = _Tree(node_budget, n_t, max_k, x0, y0, th0)
    ks = np.arange(max_k + 1)
    goals: list[_Goal] = []
    for j, tr in enumerate(targets):
        if reached(world, tr, radius_m, t0, dt, p0[:, 0], p0[:, 1], np.array([0]))[0]:
            results[j] = _found(tree, 0, t0, dt, tr, clock() - began, 1)
            continue
        # Steps at which the target is not provably out of reach: its goal samples.
        q_all = tr.positions(t0 + ks * dt)
        reachable = np.hypot(q_all[:, 0] - x0, q_all[:, 1] - y0) <= v_cmd * ks * dt + radius_m
        if not reachable.any():
            fail(j, PlanStatus.NO_TARGET_IN_HORIZON,
                 f"the target stays farther than v*t + R within the {settings.horizon_s:g} s "
                 "horizon", 1)
            continue
        goal_xy = q_all[reachable]
        goals.append(_Goal(j, tr, q_all, goal_xy, sampling_box(world.area, x0, y0, goal_xy)))

    settled: list[tuple[_Goal, int, int, float]] = []   # (goal, leaf, nodes, elapsed)
    while goals:
        if tree.full:
            for g in goals:
                fail(g.index, PlanStatus.NODE_BUDGET,
                     f"no intercept within {node_budget} nodes", tree.n)
            break
        if clock() - began > deadline_s:
            for g in goals:
                fail(g.index, PlanStatus.DEADLINE,
                     f"no intercept within the {deadline_s:g} s deadline", tree.n)
            break
        if (tree.k[:tree.n] >= max_k).all():
            for g in goals:
                fail(g.index, PlanStatus.NO_TARGET_IN_HORIZON,
                     "every branch reached the horizon without an intercept", tree.n)
            break
        points, which = sample(rng, _union_box(goals), goals, settings.goal_bias, batch_size)
        parents = nearest(tree, points, max_k)
        # A goal sample is pursued from its nearest vertex, once per (vertex, target): the
        # pursuit is deterministic. Otherwise it is an ordinary sample.
        pursue = which >= 0
        pursue[pursue] = ~tree.connected[parents[pursue],
                                         [goals[w].index for w in which[pursue]]]
        added = _extend(tree, parents[~pursue], points[~pursue], controls, dt, t0, max_k, check)
        hits = _reached_by(tree, added, goals, t0, dt, world, radius_m)
        for i in np.flatnonzero(pursue):
            if tree.full:
                break
            g = goals[which[i]]
            if g.index in hits or tree.connected[parents[i], g.index]:
                continue
            leaf = _connect(tree, int(parents[i]), g, controls, dt, t0, max_k, check, world,
                            radius_m)
            if leaf is not None:
                hits[g.index] = leaf
        if hits:
            for j, leaf in hits.items():
                goal = next(g for g in goals if g.index == j)
                settled.append((goal, leaf, tree.n, clock() - began))
            goals = [g for g in goals if g.index not in hits]
    for goal, leaf, nodes, elapsed_s in settled:
        results[goal.index] = _found(tree, leaf, t0, dt, goal.trajectory, elapsed_s, nodes)
    return tuple(results)


def _extend(tree: _Tree, parents: np.ndarray, points: np.ndarray, controls: Controls,
            dt: float, t0: float, max_k: int, check: MotionCheck) -> list[int]:
    """RRT steps for each (parent, sample): steer, and keep steering toward the same sample for
    up to EXTEND_STEPS steps (until within one step of it), check every motion, add each valid
    prefix. Returns the added vertices."""
    m = len(parents)
    if m == 0:
        return []
    x, y, th = tree.x[parents], tree.y[parents], tree.th[parents]
    k = tree.k[parents]
    reach2 = (np.abs(controls.speed_m_s).max() * dt) ** 2
    # Per (sample, step): the motion's start state, control, timestamp, and whether it is live.
    xs = np.empty((m, EXTEND_STEPS))
    ys, ths = np.empty_like(xs), np.empty_like(xs)
    cs = np.zeros((m, EXTEND_STEPS), dtype=np.int64)
    ks = np.zeros((m, EXTEND_STEPS), dtype=np.int64)
    lives = np.zeros((m, EXTEND_STEPS), dtype=bool)
    live = np.ones(m, dtype=bool)
    n = 0
    for step_i in range(EXTEND_STEPS):
        best, nx, ny, nth = steer(x, y, th, points, controls)
        live &= k < max_k
        xs[:, step_i], ys[:, step_i], ths[:, step_i] = x, y, th
        cs[:, step_i], ks[:, step_i], lives[:, step_i] = best, k, live
        n = step_i + 1
        x, y, th = nx, ny, nth
        k = k + 1
        live &= (points[:, 0] - x) ** 2 + (points[:, 1] - y) ** 2 > reach2
        if not live.any():
            break
    sl = (slice(None), slice(0, n))
    ok = np.zeros((m, n), dtype=bool)
    idx = np.nonzero(lives[sl])
    if idx[0].size:
        ci = cs[sl][idx]
        ok[idx] = is_valid(check, xs[sl][idx], ys[sl][idx], ths[sl][idx],
                           controls.speed_m_s[ci], controls.yaw_rate_rad_s[ci],
                           t0 + ks[sl][idx] * dt, dt, controls=controls, control_index=ci)
    # Only a prefix of valid motions joins the tree.
    prefix = np.cumprod(ok, axis=1).sum(axis=1)
    speeds, rates = controls.speed_m_s.tolist(), controls.yaw_rate_rad_s.tolist()
    added = []
    for i in np.flatnonzero(prefix).tolist():
        prev = int(parents[i])
        px, py, pth = float(tree.x[prev]), float(tree.y[prev]), float(tree.th[prev])
        for c in cs[i, :int(prefix[i])].tolist():
            if tree.full:
                break
            vv, ww = speeds[c], rates[c]
            # The vertex itself comes from the physics' own integrator.
            px, py, pth = move(px, py, pth, vv, ww, dt)
            pth = wrap_angle(pth)
            prev = tree.add(px, py, pth, vv, ww, prev)
            added.append(prev)
    return added


def _connect(tree: _Tree, parent: int, goal: _Goal, controls: Controls, dt: float, t0: float,
             max_k: int, check: MotionCheck, world, radius_m: float) -> int | None:
    """Greedy pursuit of `goal` from `parent`, toward the target's position at the end of each
    step, in chunks; the valid prefix joins the tree. The pursuit from a vertex is
    deterministic, so every vertex it starts from or passes through is marked connected for
    this target. Returns the vertex that reached the target, or None."""
    x, y, th = float(tree.x[parent]), float(tree.y[parent]), float(tree.th[parent])
    k = int(tree.k[parent])
    col = goal.index
    tree.connected[parent, col] = True
    budget = min(CONNECT_STEPS, max_k - k)
    prev = parent
    close_for = 0
    table = list(zip(controls.a.tolist(), controls.b.tolist(), controls.dtheta.tolist()))
    penalty = (controls.penalty_m.tolist() if controls.penalty_m is not None
               else [0.0] * len(table))
    r2 = radius_m * radius_m
    while budget > 0 and not tree.full:
        n = min(CONNECT_CHUNK, budget, tree.limit - tree.n)
        q = goal.q_k[k + 1:k + 1 + n].tolist()
        rx, ry, rth, rc = [], [], [], []
        for j in range(n):
            c, s_ = math.cos(th), math.sin(th)
            qx, qy = q[j]
            best_cost, best_d2, best_i = math.inf, math.inf, 0
            for i, (a, b, _) in enumerate(table):
                dx = x + a * c + b * s_ - qx
                dy = y + a * s_ - b * c - qy
                d2 = dx * dx + dy * dy
                cost = d2 if not penalty[i] else (math.sqrt(d2) + penalty[i]) ** 2
                if cost < best_cost:
                    best_cost, best_d2, best_i = cost, d2, i
            rx.append(x), ry.append(y), rth.append(th), rc.append(best_i)
            a, b, dth = table[best_i]
            x, y, th = x + a * c + b * s_, y + a * s_ - b * c, th + dth
            # A few steps inside R give the camera a chance to see past a wall.
            if best_d2 <= r2:
                close_for += 1
                if close_for >= CONNECT_CLOSE_STEPS:
                    break
        m = len(rx)
        ci = np.array(rc)
        ok = is_valid(check, np.array(rx), np.array(ry), np.array(rth),
                      controls.speed_m_s[ci], controls.yaw_rate_rad_s[ci],
                      t0 + (k + np.arange(m)) * dt, dt, controls=controls, control_index=ci)
        bad = np.flatnonzero(~ok)
        keep = m if bad.size == 0 else int(bad[0])
        added = []
        px, py, pth = float(tree.x[prev]), float(tree.y[prev]), float(tree.th[prev])
        for j in range(keep):
            vv = float(controls.speed_m_s[rc[j]])
            ww = float(controls.yaw_rate_rad_s[rc[j]])
            px, py, pth = move(px, py, pth, vv, ww, dt)
            pth = wrap_angle(pth)
            prev = tree.add(px, py, pth, vv, ww, prev)
            tree.connected[prev, col] = True
            added.append(prev)
        hit = _reached_by(tree, added, [goal], t0, dt, world, radius_m)
        if hit or keep < m or close_for >= CONNECT_CLOSE_STEPS:
            return hit.get(col)
        # Continue from the exact vertex, not the rollout's estimate.
        x, y, th = px, py, pth
        k += m
        budget -= m
    return None


def _reached_by(tree: _Tree, added: list[int], goals: Sequence[_Goal], t0: float, dt: float,
                world, radius_m: float) -> dict[int, int]:
    """Target index -> the earliest added vertex that reaches it (targets not reached are
    absent). All (vertex, target) pairs within R share one LoS query."""
    if not added or not goals:
        return {}
    idx = np.array(added)
    k = tree.k[idx]
    xs, ys = tree.x[idx], tree.y[idx]
    pair_v, pair_g, pair_q = [], [], []
    for gi, g in enumerate(goals):
        q = g.q_k[k]
        close = np.flatnonzero(np.hypot(xs - q[:, 0], ys - q[:, 1]) <= radius_m)
        if close.size:
            pair_v.append(close)
            pair_g.append(np.full(close.size, gi))
            pair_q.append(q[close])
    if not pair_v:
        return {}
    pv, pg, pq = np.concatenate(pair_v), np.concatenate(pair_g), np.concatenate(pair_q)
    seen = world.camera_los(np.column_stack([xs[pv], ys[pv]]), pq)
    hits: dict[int, int] = {}
    for v_i, g_i in zip(pv[seen], pg[seen]):
        j = goals[g_i].index
        leaf = int(idx[v_i])
        if j not in hits or tree.k[leaf] < tree.k[hits[j]]:
            hits[j] = leaf
    return hits


def _found(tree: _Tree, leaf: int, t0: float, dt: float, target: Trajectory,
           elapsed_s: float, nodes: int) -> InterceptPlan:
    branch = tree.branch(leaf)
    points = []
    for j, i in enumerate(branch):
        nxt = branch[j + 1] if j + 1 < len(branch) else None
        v = float(tree.v[nxt]) if nxt is not None else 0.0
        w = float(tree.w[nxt]) if nxt is not None else 0.0
        points.append(PathPoint(t0 + int(tree.k[i]) * dt, float(tree.x[i]), float(tree.y[i]),
                                float(tree.th[i]), v, w))
    length = sum(abs(p.speed_m_s) * dt for p in points)
    k_hit = int(tree.k[leaf])
    return InterceptPlan(PlanStatus.FOUND, target.target_id, tuple(points), length,
                         t0 + k_hit * dt, nodes, elapsed_s,
                         f"intercept after {k_hit} steps", dt)
