"""In-process mission simulation: every UAV of a scenario over [0, T] on one fixed time grid.

No sockets, no global RNG, and no clock reads except the planner's own (its injected clock
measures plan times and enforces `planner.deadline_s`). Each tick k (t_k = k * dt):

1. coverage s_j(t_k) (eq. 11) for all U x N pairs at once: horizontal distance <= R, then
   camera LoS only for the pairs within R;
2. the shared status (the paper's full information sharing, section 4.4): any target covered
   by any UAV at t_k is visited for every UAV at t_k, before anyone decides;
3. each UAV's pilot (the per-UAV decision logic, `autonomy.navigator`) returns the command for
   [t_k, t_k+1], seeing all UAV states, the shared visit status and the other UAVs' claims;
4. the shared physics `autonomy.vehicle.step` (the same step the SITL emulator uses) moves each
   UAV, updates sun exposure and battery.

Visits are stretches of consecutive covered samples; the revisit time is eq. 12 by
`autonomy.coverage`. Determinism: all randomness comes from one stream per UAV,
`autonomy.navigator.uav_rng(seed, uav_id)` (the onboard service draws from the same), and the
planner's deadline counts the planning thread's CPU time, so a seed gives the same run whatever
else the machine is doing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Protocol, Sequence

import numpy as np

from autonomy.coverage import Visit, max_gap_with_ends_s, merge_visits, revisit_time
from autonomy.navigator import uav_rng
from autonomy.rundir import EventRecord, TargetSample, UavSample, VisitRecord
from autonomy.scenario import Scenario, UavSpec
from autonomy.trajectory import Trajectory
from autonomy.vehicle import UnicycleCommand, VehicleModel, VehicleState, step
from autonomy.world import World

DEFAULT_DT_S = 0.25
# Slower than this backwards is a hover's noise, not flying backwards.
BACKWARD_SPEED_M_S = 0.5
# A visit stretch ends when a sample is not covered; consecutive covered samples are dt apart,
# one missed sample makes a 2 dt gap. Merging at 1.5 dt sits safely between the two whatever
# the rounding of the sample times.
MERGE_GAP_FACTOR = 1.5


# --- what a pilot sees and returns --------------------------------------------------------------

@dataclass(frozen=True)
class FleetView:
    """What UAV `uav_index` knows at `t_s`: every UAV's state, the shared target status and
    the other UAVs' claims (full information sharing)."""

    t_s: float
    uav_index: int
    states: tuple[VehicleState, ...]         # per UAV, in scenario order
    target_xy: tuple[tuple[float, float], ...]  # per target: true position at t
    last_visit_s: tuple[float | None, ...]   # per target: last covered sample, None if never
    covered_now: tuple[bool, ...]            # per target: s_j(t) (any UAV)
    covered_by_me: tuple[bool, ...]          # per target: covered by this UAV at t
    claims: tuple[int | None, ...]           # per UAV: target id it pursues, None if none


@dataclass(frozen=True)
class PlannerStats:
    """Planner figures of one UAV over a mission."""

    plans: int = 0                              # Alg. 1 calls
    failures: int = 0                           # calls that found no intercept
    nodes: int = 0                              # tree vertices over all calls
    plan_times_s: tuple[float, ...] = ()        # per call, wall clock
    decision_times_s: tuple[float, ...] = ()    # per planner call (a decision: one tree for
                                                # all candidates; a replan: one target)
    failed_decisions: int = 0                   # decisions where no candidate had a plan
    prepared: int = 0                           # decisions made ahead (planner.plan_ahead)
    adopted: int = 0                            # of which taken over at the survey


@dataclass(frozen=True)
class PilotEvent:
    """Something a pilot decided, for the run's events.csv."""

    kind: str
    target: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class PilotOutput:
    command: UnicycleCommand
    events: tuple[PilotEvent, ...] = ()


class Pilot(Protocol):
    """The per-UAV decision logic the simulator drives."""

    def update(self, view: FleetView) -> PilotOutput: ...

    @property
    def claim(self) -> int | None: ...

    def stats(self) -> PlannerStats: ...


PilotFactory = Callable[[Scenario, World, tuple[Trajectory, ...], int, np.random.Generator], Pilot]


class Recorder(Protocol):
    """Where samples go (`autonomy.rundir.RunWriter` implements it)."""

    def uav_sample(self, uav_id: int, s: UavSample) -> None: ...

    def target_sample(self, target_id: int, s: TargetSample) -> None: ...

    def visit(self, v: VisitRecord) -> None: ...

    def event(self, e: EventRecord) -> None: ...


# --- results -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class UavSummary:
    id: int
    distance_m: float
    energy_used_j: float           # integral of P(v) dt
    energy_harvested_j: float      # integral of P_sun b(t) dt (incl. what a full battery wastes)
    start_energy_j: float
    final_energy_j: float
    min_energy_j: float
    shadow_time_s: float           # all phases: shadow_time_at_z_s + shadow_time_transit_s
    collisions: int                # entries into a building (eq. 7); must be 0
    time_in_building_s: float      # all phases, as shadow_time_s
    min_separation_m: float        # closest approach to another UAV (inf with one UAV)
    planner: PlannerStats
    # Split by flight phase (autonomy.flight_phase): at z (within AT_ALTITUDE_TOLERANCE_M, the
    # mission) and transit (ground, climb, descent, RTL), so that a take-off through a shadowed
    # street does not read as a broken no-fly rule at z.
    shadow_time_at_z_s: float
    shadow_time_transit_s: float
    time_in_building_at_z_s: float
    time_in_building_transit_s: float
    min_clearance_at_z_m: float    # horizontal, to walls of buildings at least as tall as
    min_clearance_transit_m: float  # the UAV; < 0 inside one; inf: no such sample or building
    backward_time_s: float = 0.0   # flown at negative speed (the paper's back-up turns)


@dataclass(frozen=True)
class TargetSummary:
    id: int
    visits: tuple[Visit, ...]      # merged over all UAVs
    revisit_s: float               # eq. 12 with the paper's end rules
    max_gap_with_ends_s: float     # longest uncovered stretch of [0, T] incl. start and end


@dataclass(frozen=True)
class MissionResult:
    scenario: str
    seed: int
    policy: str
    duration_s: float
    dt_s: float
    uavs: tuple[UavSummary, ...]
    targets: tuple[TargetSummary, ...]
    coverage_t_s: np.ndarray = field(repr=False)      # (K+1,) sample times
    coverage: np.ndarray = field(repr=False)          # (K+1, N) bool s_j(t_k)

    @property
    def max_revisit_s(self) -> float:
        return max((t.revisit_s for t in self.targets), default=0.0)

    @property
    def mean_revisit_s(self) -> float:
        return float(np.mean([t.revisit_s for t in self.targets])) if self.targets else 0.0

    @property
    def max_gap_with_ends_s(self) -> float:
        return max((t.max_gap_with_ends_s for t in self.targets), default=0.0)

    @property
    def planner(self) -> PlannerStats:
        ps = [u.planner for u in self.uavs]
        return PlannerStats(sum(p.plans for p in ps), sum(p.failures for p in ps),
                            sum(p.nodes for p in ps),
                            tuple(x for p in ps for x in p.plan_times_s),
                            tuple(x for p in ps for x in p.decision_times_s),
                            sum(p.failed_decisions for p in ps), sum(p.prepared for p in ps),
                            sum(p.adopted for p in ps))

    @property
    def collisions(self) -> int:
        return sum(u.collisions for u in self.uavs)


def vehicle_model(spec: UavSpec) -> VehicleModel:
    return VehicleModel(max_speed_m_s=spec.max_speed_m_s,
                        max_yaw_rate_rad_s=spec.max_yaw_rate_rad_s,
                        battery_capacity_j=spec.battery_capacity_j,
                        power=spec.power, solar=spec.solar)


def initial_state(spec: UavSpec, altitude_m: float) -> VehicleState:
    return VehicleState(t_s=0.0, east_m=spec.start.east_m, north_m=spec.start.north_m,
                        up_m=altitude_m, heading_rad=spec.start.heading_rad,
                        energy_j=spec.start_energy_j)


def coverage_matrix(world: World, uav_xy: np.ndarray, target_xy: np.ndarray,
                    radius_m: np.ndarray, uav_up_m: np.ndarray | None = None) -> np.ndarray:
    """(U, N) Definition 1: within R horizontally, and camera LoS (tested only where in range,
    the expensive part). LoS is from the flight altitude z unless `uav_up_m` gives UAV
    heights that differ from it (a UAV sinking on an empty battery)."""
    d = np.linalg.norm(uav_xy[:, None, :] - target_xy[None, :, :], axis=-1)
    near = d <= radius_m[:, None]
    if near.any():
        ui, tj = np.nonzero(near)
        if uav_up_m is None or np.all(uav_up_m == world.altitude_m):
            near[ui, tj] = world.camera_los(uav_xy[ui], target_xy[tj])
        else:
            air = np.column_stack([uav_xy[ui], uav_up_m[ui]])
            ground = np.column_stack([target_xy[tj], np.zeros(len(tj))])
            near[ui, tj] = world.los(air, ground)
    return near


def check_time_step(duration_s: float, dt_s: float) -> None:
    """dt must be positive and divide T, so that the last tick is exactly T."""
    if not (dt_s > 0.0 and math.isfinite(dt_s)):
        raise ValueError(f"the time step must be a positive number of seconds, got {dt_s}")
    n_ticks = round(duration_s / dt_s)
    if n_ticks < 1 or abs(n_ticks * dt_s - duration_s) > 1e-6 * max(1.0, duration_s):
        raise ValueError(f"the time step {dt_s:g} s does not divide the mission duration "
                         f"{duration_s:g} s")


def simulate(scenario: Scenario, pilot_factory: PilotFactory, *, seed: int,
             policy: str | None = None, dt_s: float = DEFAULT_DT_S,
             world: World | None = None, recorder: Recorder | None = None,
             progress: Callable[[float], None] | None = None) -> MissionResult:
    """Run the mission. `policy` overrides `scenario.planner.policy`. `progress(fraction)` is
    called once per tick (the caller throttles)."""
    check_time_step(scenario.duration_s, dt_s)
    if policy is not None and policy != scenario.planner.policy:
        scenario = replace(scenario, planner=replace(scenario.planner, policy=policy))
    policy = scenario.planner.policy
    world = world if world is not None else World.from_scenario(scenario)
    uav_specs, target_specs = scenario.uavs, scenario.targets
    n_uav, n_tgt = len(uav_specs), len(target_specs)
    trajectories = tuple(Trajectory.from_spec(t) for t in target_specs)
    rngs = [uav_rng(seed, u.id) for u in uav_specs]
    pilots = [pilot_factory(scenario, world, trajectories, i, rngs[i]) for i in range(n_uav)]
    models = [vehicle_model(u) for u in uav_specs]
    states = [initial_state(u, scenario.altitude_m) for u in uav_specs]
    radius = np.array([u.footprint_radius_m for u in uav_specs], dtype=float)

    n_ticks = int(round(scenario.duration_s / dt_s))
    t_grid = np.arange(n_ticks + 1, dtype=float) * dt_s
    # Targets' true positions at every tick, (K+1, N, 2), one vectorised lookup per target.
    target_xy = (np.stack([tr.positions(t_grid) for tr in trajectories], axis=1)
                 if n_tgt else np.zeros((n_ticks + 1, 0, 2)))

    coverage = np.zeros((n_ticks + 1, n_tgt), dtype=bool)
    open_since = np.full((n_uav, n_tgt), np.nan)    # start of each (uav, target) open stretch
    last_visit: list[float | None] = [None] * n_tgt

    # Per tick and UAV: the state at t_k, kept as numbers for the vectorised summaries below
    # (one batched building query for the whole run instead of one per tick).
    hist = np.zeros((n_ticks + 1, n_uav, len(_HIST)))

    for k in range(n_ticks + 1):
        t_s = float(t_grid[k])
        hist[k] = [[s.east_m, s.north_m, s.up_m, s.speed_m_s, s.power_w, s.solar_w,
                    float(s.sunlit), s.energy_j] for s in states]
        uav_xy = hist[k, :, :2]
        cov = (coverage_matrix(world, uav_xy, target_xy[k], radius, hist[k, :, 2]) if n_tgt
               else np.zeros((n_uav, 0), dtype=bool))
        coverage[k] = cov.any(axis=0)
        for j in np.flatnonzero(coverage[k]):
            last_visit[j] = t_s
        if recorder is not None:
            _record_samples(recorder, scenario, states, target_xy[k], t_s)
            _record_visits(recorder, scenario, cov, open_since, t_s, t_grid[k - 1] if k else 0.0)
        if progress is not None:
            progress(k / n_ticks)
        if k == n_ticks:
            break
        claims = tuple(p.claim for p in pilots)
        shared = tuple(bool(c) for c in coverage[k])
        visits_now = tuple(last_visit)
        all_states = tuple(states)
        where = tuple((float(x), float(y)) for x, y in target_xy[k])
        outputs = [pilot.update(FleetView(t_s, i, all_states, where, visits_now, shared,
                                          tuple(bool(c) for c in cov[i]), claims))
                   for i, pilot in enumerate(pilots)]
        commands = [o.command for o in outputs]
        if recorder is not None:
            for spec, o in zip(uav_specs, outputs):
                for e in o.events:
                    recorder.event(EventRecord(t_s, spec.id, e.kind, e.target, e.detail))
        states = [step(s, c, dt_s, m, world) for s, c, m in zip(states, commands, models)]

    if recorder is not None:
        # Stretches still open at T end at the last sample.
        _record_visits(recorder, scenario, np.zeros((n_uav, n_tgt), dtype=bool), open_since,
                       float(t_grid[-1]) + dt_s, float(t_grid[-1]))

    merge_gap = MERGE_GAP_FACTOR * dt_s
    targets = []
    for j, spec in enumerate(target_specs):
        visits = tuple(merge_visits(_stretches(t_grid, coverage[:, j]), merge_gap))
        targets.append(TargetSummary(spec.id, visits,
                                     revisit_time(visits, scenario.duration_s),
                                     max_gap_with_ends_s(visits, scenario.duration_s)))
    uavs = _uav_summaries(uav_specs, hist, dt_s, world, [p.stats() for p in pilots])
    return MissionResult(scenario.name, seed, policy, scenario.duration_s, dt_s, uavs,
                         tuple(targets), t_grid, coverage)


_HIST = ("east_m", "north_m", "up_m", "speed_m_s", "power_w", "solar_w", "sunlit", "energy_j")
_H = {name: n for n, name in enumerate(_HIST)}


def _uav_summaries(specs: Sequence[UavSpec], hist: np.ndarray, dt_s: float, world: World,
                   stats: Sequence[PlannerStats]) -> tuple[UavSummary, ...]:
    """Per-UAV figures from the (K+1, U, fields) history. Row 0 is the start state; the speed,
    power and solar power of row k > 0 were applied over [t_k-1, t_k]."""
    from autonomy.flight_phase import building_clearance_m, phase_figures

    n_rows, n_uav, _ = hist.shape
    applied = hist[1:]
    pos = hist[:, :, [_H["east_m"], _H["north_m"], _H["up_m"]]]
    inside = world.inside_building(pos.reshape(-1, 3)).reshape(n_rows, n_uav)
    entries = np.diff(np.concatenate([np.zeros((1, n_uav), dtype=bool), inside]).astype(np.int8),
                      axis=0) == 1
    if n_uav > 1:
        xy = pos[:, :, :2]
        sep = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)
        sep[:, np.arange(n_uav), np.arange(n_uav)] = np.inf
        min_sep = sep.min(axis=(0, 2))
    else:
        min_sep = np.full(n_uav, np.inf)
    clearance = building_clearance_m(world.polygons, world.heights_m,
                                     pos.reshape(-1, 3)).reshape(n_rows, n_uav)
    phases = [phase_figures(pos[:, i, 2], hist[:, i, _H["sunlit"]] >= 0.5, inside[:, i],
                            clearance[:, i], world.altitude_m, dt_s) for i in range(n_uav)]
    return tuple(UavSummary(
        id=spec.id,
        distance_m=float(np.abs(applied[:, i, _H["speed_m_s"]]).sum() * dt_s),
        energy_used_j=float(applied[:, i, _H["power_w"]].sum() * dt_s),
        energy_harvested_j=float(applied[:, i, _H["solar_w"]].sum() * dt_s),
        start_energy_j=float(hist[0, i, _H["energy_j"]]),
        final_energy_j=float(hist[-1, i, _H["energy_j"]]),
        min_energy_j=float(hist[:, i, _H["energy_j"]].min()),
        shadow_time_s=float((applied[:, i, _H["sunlit"]] < 0.5).sum() * dt_s),
        collisions=int(entries[:, i].sum()),
        time_in_building_s=float(inside[1:, i].sum() * dt_s),
        min_separation_m=float(min_sep[i]),
        planner=stats[i],
        shadow_time_at_z_s=phases[i].shadow_time_at_z_s,
        shadow_time_transit_s=phases[i].shadow_time_transit_s,
        time_in_building_at_z_s=phases[i].time_in_building_at_z_s,
        time_in_building_transit_s=phases[i].time_in_building_transit_s,
        min_clearance_at_z_m=phases[i].min_clearance_at_z_m,
        min_clearance_transit_m=phases[i].min_clearance_transit_m,
        backward_time_s=float((applied[:, i, _H["speed_m_s"]] < -BACKWARD_SPEED_M_S).sum()
                              * dt_s))
        for i, spec in enumerate(specs))


def _stretches(t_grid: np.ndarray, flags: np.ndarray) -> list[Visit]:
    edges = np.diff(np.concatenate([[False], flags, [False]]).astype(np.int8))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [Visit(float(t_grid[a]), float(t_grid[b])) for a, b in zip(starts, ends)]


def _record_samples(recorder: Recorder, scenario: Scenario, states: Sequence[VehicleState],
                    target_xy: np.ndarray, t_s: float) -> None:
    for spec, s in zip(scenario.uavs, states):
        recorder.uav_sample(spec.id, UavSample(t_s, s.east_m, s.north_m, s.up_m, s.heading_rad,
                                               s.speed_m_s, s.yaw_rate_rad_s, s.energy_j,
                                               s.solar_w, s.sunlit))
    for spec, (x, y) in zip(scenario.targets, target_xy):
        recorder.target_sample(spec.id, TargetSample(t_s, float(x), float(y)))


def _record_visits(recorder: Recorder, scenario: Scenario, cov: np.ndarray,
                   open_since: np.ndarray, t_s: float, t_prev_s: float) -> None:
    """Open a stretch where coverage starts, write it out where it stops (ending at the
    previous sample, the last covered one)."""
    starting = cov & np.isnan(open_since)
    ending = ~cov & ~np.isnan(open_since)
    for i, j in zip(*np.nonzero(ending)):
        recorder.visit(VisitRecord(float(open_since[i, j]), scenario.targets[j].id,
                                   scenario.uavs[i].id, t_prev_s))
        open_since[i, j] = np.nan
    open_since[starting] = t_s


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else None


def report_dict(result: MissionResult, *, scenario_file: str | None = None,
                revisit_bound=None) -> dict:
    """report.json (spec: docs/outputs.md). `revisit_bound`: the scenario's
    `autonomy.bound.RevisitBound`, reported beside the achieved figures."""
    def finite_or_none(x: float) -> float | None:
        # JSON has no inf: a figure with nothing to measure (one UAV, no tall building) is null.
        return x if math.isfinite(x) else None

    p = result.planner
    bound = None
    if revisit_bound is not None:
        b = revisit_bound
        bound = {"bound_s": b.bound_s, "first_coverage_s": b.first_coverage_s,
                 "window_s": b.window_s, "fleet_speed_m_s": b.fleet_speed_m_s,
                 "radius_m": b.radius_m,
                 "ratio": (result.max_gap_with_ends_s / b.bound_s) if b.bound_s > 0 else None}
    return {
        "scenario": result.scenario,
        "scenario_file": scenario_file,
        "seed": result.seed,
        "policy": result.policy,
        "duration_s": result.duration_s,
        "dt_s": result.dt_s,
        "max_revisit_s": result.max_revisit_s,
        "mean_revisit_s": result.mean_revisit_s,
        "max_gap_with_ends_s": result.max_gap_with_ends_s,
        "revisit_bound": bound,
        "collisions": result.collisions,
        "targets": [{
            "id": t.id,
            "revisit_s": t.revisit_s,
            "max_gap_with_ends_s": t.max_gap_with_ends_s,
            "visits": len(t.visits),
            "visit_times_s": [v.start_s for v in t.visits],
            "visit_intervals_s": [[v.start_s, v.end_s] for v in t.visits],
        } for t in result.targets],
        "uavs": [{
            "id": u.id,
            "distance_m": u.distance_m,
            "energy_used_j": u.energy_used_j,
            "energy_harvested_j": u.energy_harvested_j,
            "start_energy_j": u.start_energy_j,
            "final_energy_j": u.final_energy_j,
            "min_battery_j": u.min_energy_j,
            "shadow_time_s": u.shadow_time_s,
            "shadow_time_at_z_s": u.shadow_time_at_z_s,
            "shadow_time_transit_s": u.shadow_time_transit_s,
            "collisions": u.collisions,
            "time_in_building_s": u.time_in_building_s,
            "time_in_building_at_z_s": u.time_in_building_at_z_s,
            "time_in_building_transit_s": u.time_in_building_transit_s,
            "min_clearance_at_z_m": finite_or_none(u.min_clearance_at_z_m),
            "min_clearance_transit_m": finite_or_none(u.min_clearance_transit_m),
            "backward_time_s": u.backward_time_s,
            "backward_share": (u.backward_time_s / result.duration_s
                               if result.duration_s > 0 else 0.0),
            "min_separation_m": finite_or_none(u.min_separation_m),
            "plans": u.planner.plans,
            "plan_failures": u.planner.failures,
        } for u in result.uavs],
        "planner": {
            "plans": p.plans,
            "failures": p.failures,
            "failure_rate": (p.failures / p.plans) if p.plans else 0.0,
            "nodes": p.nodes,
            "plan_time_p50_s": percentile(p.plan_times_s, 50),
            "plan_time_p95_s": percentile(p.plan_times_s, 95),
            "plan_time_max_s": max(p.plan_times_s) if p.plan_times_s else None,
            "planner_calls": len(p.decision_times_s),
            "planning_time_s": float(sum(p.decision_times_s)),
            "failed_decisions": p.failed_decisions,
            "decision_time_p50_s": percentile(p.decision_times_s, 50),
            "decision_time_p95_s": percentile(p.decision_times_s, 95),
            "decisions_prepared": p.prepared,
            "decisions_adopted": p.adopted,
        },
    }


class NavigatorPilot:
    """The paper's per-UAV decision logic, `autonomy.navigator.Navigator`, fed from the
    simulator's shared state: peers with their claims, the shared last-visit times, and each
    target's true position now with its known trajectory as the prediction -- or, with
    `planner.target_knowledge: position_only`, a `TargetPredictor`'s estimate and prediction."""

    def __init__(self, scenario: Scenario, world: World, trajectories: tuple[Trajectory, ...],
                 index: int, rng: np.random.Generator, motion_check=None,
                 clock: Callable[[], float] | None = None):
        from autonomy.navigator import Navigator

        self.index = index
        self.uav_ids = tuple(u.id for u in scenario.uavs)
        self.trajectories = trajectories
        self.predictor = (TargetPredictor(scenario, trajectories)
                          if scenario.planner.target_knowledge == "position_only" else None)
        extra = {} if clock is None else {"clock": clock}
        self.navigator = Navigator.from_scenario(scenario, world, index, rng,
                                                 motion_check=motion_check, **extra)

    @property
    def claim(self) -> int | None:
        return self.navigator.claim

    def stats(self) -> PlannerStats:
        s = self.navigator.stats
        return PlannerStats(s.plans, s.failures, s.nodes, s.plan_times_s, s.decision_times_s,
                            s.failed_decisions, s.prepared, s.adopted)

    def update(self, view: FleetView) -> PilotOutput:
        from autonomy.navigator import FleetView as NavFleetView
        from autonomy.navigator import PeerView, TargetView

        peers = tuple(PeerView(self.uav_ids[i], s.east_m, s.north_m, s.heading_rad,
                               s.speed_m_s, view.claims[i])
                      for i, s in enumerate(view.states) if i != self.index)
        seen = {tr.target_id: t for tr, t in zip(self.trajectories, view.last_visit_s)
                if t is not None}
        if self.predictor is not None:
            targets = [TargetView(tid, x, y, tr) for tid, (x, y), tr
                       in self.predictor.update(view)]
        else:
            targets = [TargetView(tr.target_id, x, y, tr)
                       for tr, (x, y) in zip(self.trajectories, view.target_xy)]
        fleet = NavFleetView(peers, seen)
        own = view.states[self.index]
        out = self.navigator.update(view.t_s, own, fleet, targets)
        if self.navigator.needs_preparation():
            # Time stands still here, so the decision after this leg is made at once; the
            # onboard service makes it in a worker while the vehicle flies the leg.
            plan = self.navigator.state.plan
            self.navigator.offer(self.navigator.prepare(own, fleet, targets), plan)
        return PilotOutput(out.command, tuple(PilotEvent(e.kind.value, e.target_id, e.detail)
                                              for e in out.events))


class TargetPredictor:
    """Position-only target knowledge (`planner.target_knowledge: position_only`): what the
    planner may know of each target is its position at t = 0 (the mission brief), at every
    broadcast fix (every `planner.target_fix_period_s`; 0: none) and at every tick some UAV's
    camera covers it (shared, as the visit status). Between those an `autonomy.predict` track
    predicts it; when a UAV is within `LOST_SHARE` R of the predicted position and no camera
    sees the target, the track is lost and the prediction becomes a search spiral. The true
    trajectories are used for nothing else (coverage is the simulator's, from the truth)."""

    LOST_SHARE = 0.5
    REBUILD_S = 10.0     # a prediction built this long ago is rebuilt (its horizon runs out)

    def __init__(self, scenario: Scenario, trajectories: tuple[Trajectory, ...]):
        from autonomy.rrt import cruise_speed_m_s

        self.ids = tuple(tr.target_id for tr in trajectories)
        self.area = scenario.area
        self.settings = scenario.planner
        self.radius_m = min((u.footprint_radius_m for u in scenario.uavs), default=50.0)
        self.speed_m_s = min((cruise_speed_m_s(vehicle_model(u), scenario.planner)
                              for u in scenario.uavs), default=10.0)
        self.period_s = scenario.planner.target_fix_period_s
        self.next_fix_s = 0.0
        self.tracks: dict[int, object] = {}
        self._cache: dict[int, tuple[object, float, Trajectory]] = {}

    def update(self, view: FleetView) -> list[tuple[int, tuple[float, float], Trajectory]]:
        """(target id, estimated position now, predicted trajectory) per target."""
        from autonomy import predict

        t = view.t_s
        fix = t >= self.next_fix_s - 1e-9
        if fix:
            self.next_fix_s = (t + self.period_s) if self.period_s > 0 else math.inf
        uav_xy = np.array([[s.east_m, s.north_m] for s in view.states], dtype=float)
        out = []
        for j, tid in enumerate(self.ids):
            tr = self.tracks.get(tid)
            x, y = view.target_xy[j]
            if tr is None:
                tr = predict.start_track(tid, t, x, y)
            elif fix or view.covered_now[j]:
                tr = predict.observe(tr, t, x, y)
            elif not tr.lost:
                px, py = predict.predicted_position(tr, t, self.area)
                near = np.hypot(uav_xy[:, 0] - px, uav_xy[:, 1] - py)
                if near.size and near.min() <= self.LOST_SHARE * self.radius_m:
                    tr = predict.mark_lost(tr, t, self.area)
            self.tracks[tid] = tr
            cached = self._cache.get(tid)
            if cached is None or cached[0] is not tr or t - cached[1] >= self.REBUILD_S:
                traj = predict.predicted_trajectory(
                    tr, t, self.settings.horizon_s, self.settings.step_s, self.area,
                    radius_m=self.radius_m, uav_speed_m_s=self.speed_m_s)
                self._cache[tid] = cached = (tr, t, traj)
            out.append((tid, cached[2].position(t), cached[2]))
        return out


class NavigatorPilots:
    """Pilot factory for `simulate`: the paper's Alg. 2/3 navigator for every UAV. The
    planner's motion check (an occupancy grid of buildings and shadows, the costly part to
    build) depends on the world only, so the UAVs of one run share one. Use one factory per
    run. `clock` (default: the navigator's wall clock) times plans and enforces the planner's
    deadline; a benchmark on a shared machine passes `time.process_time` so that the load of
    other processes neither inflates the times nor cuts plans short."""

    def __init__(self, clock: Callable[[], float] | None = None) -> None:
        self._world: World | None = None
        self._check = None
        self._clock = clock

    def __call__(self, scenario: Scenario, world: World, trajectories: tuple[Trajectory, ...],
                 index: int, rng: np.random.Generator) -> Pilot:
        from autonomy.plan_grid import GridMotionCheck

        if self._world is not world:
            self._world = world
            self._check = GridMotionCheck(world,
                                          shadow_margin_m=scenario.planner.shadow_margin_m)
        return NavigatorPilot(scenario, world, trajectories, index, rng, self._check,
                              clock=self._clock)
