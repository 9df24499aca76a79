"""The SITL fleet recorder: the run directory of `sunpatrol simulate` (docs/outputs.md), built
from what actually crossed the wire.

Sources:
- MAVLink: every vehicle emulator's GCS link (`--gcs udpout:127.0.0.1:PORT`), all on one UDP
  port, told apart by system id: positions, attitude, battery voltage, solar power, sunlight,
  building-entry counter, status texts.
- zenoh (an observer on the fleet bus): target states with their predicted paths, the UAVs'
  claims and their visit reports, UAV states and presence.

Tracks are written on the same fixed grid as the in-process simulator (t_k = k dt), each row as
soon as every vehicle has reported past t_k (or has been silent for a while: its last values are
held). Coverage (Definition 1) is evaluated on those rows by the recorder itself, exactly as
`simulate` does; the UAVs' own zenoh visit reports are kept beside it in report.json's `sitl`
block. An interrupted recorder closes its CSVs and writes no report.json, so the directory is a
valid partial run (docs/outputs.md, "Interrupted runs").

Readiness and progress go to $NOTIFY_SOCKET (sd_notify: READY=1 once both links are open,
then STATUS=<json> about twice a wall second), which is how `sunpatrol sim` shows progress.
"""

from __future__ import annotations

import bisect
import importlib
import json
import math
import os
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from autonomy.bound import scenario_bound
from autonomy.coverage import Visit, max_gap_with_ends_s, merge_visits, revisit_time
from autonomy.flight_phase import (AT_ALTITUDE_TOLERANCE_M, at_altitude, building_clearance_m,
                                   phase_figures)
from autonomy.mission import (MERGE_GAP_FACTOR, MissionResult, PlannerStats, TargetSummary,
                              UavSummary, check_time_step, coverage_matrix, report_dict)
from autonomy.rundir import EventRecord, RunWriter, TargetSample, UavSample, VisitRecord
from autonomy.scenario import Scenario
from autonomy.scenario_load import scenario_to_dict
from autonomy.world import World
from fleet import mavlink_gcs as gcs
from fleet.bus import BusConfig, FleetBus, Handlers, ObserverRole
from fleet.schema import Claim, TargetState, UavState, VisitEvent
from autonomy.clock import SimClock

DEFAULT_DT_S = 0.25
# A UAV counts as surveying (Definition 1), and its shadow entries against the no-margin rule,
# only at its survey altitude (|up - z| within this): on the ground, climbing, or in an RTL
# above the roofs, the camera footprint is not the paper's and the planner is not flying it.
# One definition with the reports' "at z" phase, so the two never disagree.
ALTITUDE_TOLERANCE_M = AT_ALTITUDE_TOLERANCE_M
# A vehicle silent for this long (wall seconds) no longer holds back the rows: its last values
# are held (a dead emulator must not freeze the recording).
SILENT_WALL_S = 1.5
# A vehicle's frames of its last tick (at T) all arrive within this of its last position.
END_SETTLE_WALL_S = 0.1
STATUS_PERIOD_WALL_S = 0.5
DEFAULT_NOMINAL_VOLTAGE_V = 22.2    # the emulator's BATT_VOLT_NOM default (sim_bridge.params)
MAX_DATAGRAMS_PER_POLL = 512
NAMED_SOLAR, NAMED_SUNLIT, NAMED_BLDG = "SOLAR_W", "SUNLIT", "BLDG_HITS"


@dataclass(frozen=True)
class RecorderConfig:
    scenario: Scenario                     # as run (seed and policy resolved)
    out_dir: Path
    gcs_host: str                          # the UDP address every emulator's --gcs sends to
    gcs_port: int
    bus: BusConfig
    epoch_unix_s: float
    speedup: float = 1.0
    dt_s: float = DEFAULT_DT_S
    sysids: tuple[int, ...] = ()           # per scenario UAV, in order (default: id + 1)
    nominal_voltage_v: float = DEFAULT_NOMINAL_VOLTAGE_V
    scenario_file: str | None = None
    plots: bool = True
    end_grace_wall_s: float = 0.5          # after T: late visit reports still count
    extra_report: dict = field(default_factory=dict)
    resume: bool = False                   # go on after the rows on disk (recorder_resume.py)


class _Notify:
    """sd_notify datagrams to $NOTIFY_SOCKET; a no-op without it."""

    def __init__(self) -> None:
        address = os.environ.get("NOTIFY_SOCKET", "")
        self._address = ("\0" + address[1:]) if address.startswith("@") else address
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) if address else None

    def send(self, text: str) -> None:
        if self._sock is not None:
            try:
                self._sock.sendto(text.encode("utf-8"), self._address)
            except OSError:
                pass    # nobody listening any more: progress is best effort

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()


class _Series:
    """Time-stamped samples of one quantity, read in increasing time (sample-and-hold)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.v: list[tuple] = []

    def add(self, t_s: float, value: tuple) -> None:
        if self.t and t_s < self.t[-1]:
            return      # UDP may reorder: an older sample than the newest adds nothing
        if self.t and t_s == self.t[-1]:
            self.v[-1] = value
            return
        self.t.append(t_s)
        self.v.append(value)

    @property
    def last_t(self) -> float:
        return self.t[-1] if self.t else -math.inf

    def forget_before(self, t_s: float) -> None:
        """Drop the samples no later read can need: all before the last one at or before t_s
        (rows up to t_s are written). Kept, every sample of a run stayed in memory: about
        190 MB an hour for a 10-UAV fleet."""
        i = bisect.bisect_right(self.t, t_s + 1e-6) - 1
        if i > 0:
            del self.t[:i]
            del self.v[:i]

    def held(self, t_s: float) -> tuple | None:
        i = bisect.bisect_right(self.t, t_s + 1e-6)
        return self.v[i - 1] if i else None

    def interpolated(self, t_s: float) -> tuple | None:
        i = bisect.bisect_right(self.t, t_s + 1e-6)
        if i == 0:
            return None
        t0 = self.t[i - 1]
        if abs(t0 - t_s) <= 1e-6 or i == len(self.t):
            return self.v[i - 1]
        t1 = self.t[i]
        w = (t_s - t0) / (t1 - t0)
        a, b = self.v[i - 1], self.v[i]
        return tuple(x + w * (y - x) for x, y in zip(a, b))


class _Vehicle:
    """What one autopilot has told the GCS link."""

    def __init__(self) -> None:
        self.boot_offset_s = 0.0      # sim time = boot time + offset (from SYSTEM_TIME)
        self.position = _Series()     # (east, north, up, vel_east, vel_north)
        self.attitude = _Series()     # (cos heading, sin heading)
        self.yaw_rate = _Series()
        self.energy = _Series()       # (energy_j,)
        self.solar = _Series()
        self.sunlit = _Series()
        self.building_hits = 0
        self.consumed_j: float | None = None
        self.empty_reports = 0
        self.last_t_s = -math.inf
        self.last_wall_s = -math.inf
        self.mode: int | None = None
        self.armed = False
        self.reboots = 0              # new boots seen (a restarted emulator)
        self.seed_t_s: float | None = None    # resumed: the last row read back from disk
        self.first_new_t_s: float | None = None   # resumed: its first new position after it
        self.step_pending = False


@dataclass(frozen=True)
class _Pending:
    t_s: float
    event: EventRecord


class FleetRecorder:
    """The bookkeeping: typed telemetry and bus payloads in, run-directory rows out. No
    sockets; `main` feeds it. zenoh callbacks may call the `on_*` methods from other threads."""

    def __init__(self, config: RecorderConfig, writer: RunWriter | None, world: World):
        self.config = config
        self.scenario = s = config.scenario
        self.writer = writer
        self.world = world
        check_time_step(s.duration_s, config.dt_s)
        self.n_rows = int(round(s.duration_s / config.dt_s)) + 1
        sysids = config.sysids or tuple(u.id + 1 for u in s.uavs)
        self.index_of_sysid = {sid: i for i, sid in enumerate(sysids)}
        self.vehicles = [_Vehicle() for _ in s.uavs]
        self.radius = np.array([u.footprint_radius_m for u in s.uavs], dtype=float)
        self.target_index = {t.id: j for j, t in enumerate(s.targets)}
        self.uav_index = {u.id: i for i, u in enumerate(s.uavs)}
        self._lock = threading.Lock()
        # per target: (t_s, predicted path rows [t, east, north], velocity) in arrival order
        self._target_series: list[list[tuple]] = [[] for _ in s.targets]
        self._claims: dict[int, int | None] = {}
        self._events: list[_Pending] = []
        self._reported: list[list[Visit]] = [[] for _ in s.targets]
        self._uav_states: dict[int, UavState] = {}
        self._target_wall_s = -math.inf
        self._alive: set[int] = set()
        self.bus_messages = 0
        n_u, n_t = len(s.uavs), len(s.targets)
        self.rows_written = 0
        self.hist = np.zeros((self.n_rows, n_u, 9))   # east north up v omega energy solar sunlit heading
        self.target_xy = np.zeros((self.n_rows, n_t, 2))
        self.coverage = np.zeros((self.n_rows, n_t), dtype=bool)
        # Rows a resumed recorder filled for the time nobody recorded (recorder_resume.py):
        # they hold no measurement, so no coverage, entry, clearance or separation is read
        # from them (the vehicles' own building counter still counts).
        self.filled = np.zeros(self.n_rows, dtype=bool)
        self._open_since = np.full((n_u, n_t), np.nan)
        self._last_visit: list[float | None] = [None] * n_t
        self.shadow_entries = [0] * n_u
        self.link_visits = 0
        self.resumes: list[dict] = []
        self._events_after_s = -math.inf   # resumed: events up to here are already on disk

    # ------------------------------------------------------------ MAVLink side

    def on_telemetry(self, item: gcs.Telemetry, wall_s: float) -> None:
        i = self.index_of_sysid.get(item.sysid)
        if i is None:
            return
        v = self.vehicles[i]
        v.last_wall_s = wall_s
        if isinstance(item, gcs.SystemTime):
            offset = round(item.unix_s - self.config.epoch_unix_s - item.boot_s, 3)
            if v.position.t and abs(offset - v.boot_offset_s) > 1.0:
                # A new boot (the emulator was restarted): its first position is a step from
                # the last one, not a glide from where the dead process last was.
                v.reboots += 1
                v.step_pending = True
            v.boot_offset_s = offset
        elif isinstance(item, gcs.Position):
            t = item.boot_s + v.boot_offset_s
            if v.seed_t_s is not None and v.first_new_t_s is None and t > v.seed_t_s:
                v.first_new_t_s = t
            if v.step_pending and t > v.position.last_t:
                v.step_pending = False
                for series in (v.position, v.attitude, v.yaw_rate):
                    if series.v:
                        series.add(t - 1e-3, series.v[-1])
            v.position.add(t, (item.east_m, item.north_m, item.up_m, item.vel_east_m_s,
                               item.vel_north_m_s))
            v.last_t_s = max(v.last_t_s, t)
        elif isinstance(item, gcs.Attitude):
            t = item.boot_s + v.boot_offset_s
            # As a unit vector, so that interpolating between samples never wraps the long way.
            v.attitude.add(t, (math.cos(item.heading_rad), math.sin(item.heading_rad)))
            v.yaw_rate.add(t, (item.yaw_rate_rad_s,))
            v.last_t_s = max(v.last_t_s, t)
        elif isinstance(item, gcs.Battery):
            # BATTERY_STATUS carries no time: it goes out in the same tick as the positions.
            if item.voltage_v is not None:
                spec = self.scenario.uavs[i]
                v.energy.add(v.last_t_s, (gcs.energy_from_voltage_j(
                    item.voltage_v, self.config.nominal_voltage_v, spec.battery_capacity_j),))
            if item.consumed_j is not None:
                v.consumed_j = item.consumed_j
            if item.empty and v.position.t and v.position.v[-1][2] > 0.0:
                v.empty_reports += 1
        elif isinstance(item, gcs.NamedValue):
            t = item.boot_s + v.boot_offset_s
            if item.name == NAMED_SOLAR:
                v.solar.add(t, (item.value,))
            elif item.name == NAMED_SUNLIT:
                v.sunlit.add(t, (item.value,))
            elif item.name == NAMED_BLDG:
                v.building_hits = max(v.building_hits, int(item.value))
        elif isinstance(item, gcs.Heartbeat):
            v.mode, v.armed = item.custom_mode, item.armed
        elif isinstance(item, gcs.StatusText):
            uav_id = self.scenario.uavs[i].id
            with self._lock:
                self._events.append(_Pending(v.last_t_s, EventRecord(
                    max(0.0, v.last_t_s), uav_id, "autopilot", None, item.text)))

    # ------------------------------------------------------------ zenoh side

    def on_target_state(self, state: TargetState) -> None:
        j = self.target_index.get(state.target_id)
        if j is None:
            return
        path = np.array([(p.t_s, p.east_m, p.north_m) for p in state.trajectory], dtype=float)
        if len(path) == 0 or path[0, 0] > state.t_s:
            path = np.vstack([[state.t_s, state.east_m, state.north_m], path])
        with self._lock:
            self.bus_messages += 1
            self._target_wall_s = time.monotonic()
            series = self._target_series[j]
            if not series or state.t_s > series[-1][0]:
                series.append((state.t_s, path, (state.vel_east_m_s, state.vel_north_m_s)))

    def on_claim(self, claim: Claim) -> None:
        if claim.uav_id not in self.uav_index:
            return
        with self._lock:
            self.bus_messages += 1
            before = self._claims.get(claim.uav_id)
            if claim.target_id == before:
                return
            self._claims[claim.uav_id] = claim.target_id
            if claim.target_id is None:
                e = EventRecord(claim.t_s, claim.uav_id, "released", before, "zenoh claim released")
            else:
                when = ("" if claim.intercept_t_s is None
                        else f"expects intercept at t={claim.intercept_t_s:.1f} s ")
                e = EventRecord(claim.t_s, claim.uav_id, "chose", claim.target_id,
                                f"{when}(zenoh claim)")
            self._events.append(_Pending(claim.t_s, e))

    def on_visit(self, visit: VisitEvent) -> None:
        j = self.target_index.get(visit.target_id)
        if j is None:
            return
        with self._lock:
            self.bus_messages += 1
            self._reported[j].append(Visit(visit.start_s, visit.end_s))
            self.link_visits += 1

    def on_uav_state(self, state: UavState) -> None:
        with self._lock:
            self.bus_messages += 1
            self._uav_states[state.uav_id] = state

    def on_presence(self, uav_id: int, alive: bool) -> None:
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(uav_id)

    # ------------------------------------------------------------ rows

    def ready_until(self, now_sim_s: float, wall_s: float) -> float:
        """The latest grid time every source has reported past (silent sources aside)."""
        horizon = math.inf
        for v in self.vehicles:
            silent = wall_s - v.last_wall_s > SILENT_WALL_S
            if v.position.last_t >= self.scenario.duration_s - 1e-6 and \
                    wall_s - v.last_wall_s > END_SETTLE_WALL_S:
                continue    # its last tick is in: the emulator has stopped at T
            # The battery and named values of a tick follow its position frames: the row of
            # t_k waits for the next tick's position to be sure they are in.
            h = now_sim_s - SILENT_WALL_S * self.config.speedup if silent else \
                v.position.last_t - self.config.dt_s * 0.5
            horizon = min(horizon, h)
        with self._lock:
            if wall_s - self._target_wall_s > SILENT_WALL_S:
                return min(horizon, now_sim_s - SILENT_WALL_S * self.config.speedup)
            for series in self._target_series:
                if not series:
                    return -math.inf
                horizon = min(horizon, max(series[-1][1][-1, 0], series[-1][0]))
        return horizon

    def write_rows_until(self, t_limit_s: float) -> int:
        """Write every grid row with t_k <= t_limit_s not written yet. Returns rows written."""
        n = 0
        dt = self.config.dt_s
        while self.rows_written < self.n_rows and self.rows_written * dt <= t_limit_s + 1e-9:
            self._write_row(self.rows_written)
            self.rows_written += 1
            n += 1
        if n:
            done_s = self.rows_written * dt - dt
            self._flush_events(done_s)
            for v in self.vehicles:
                for series in (v.position, v.attitude, v.yaw_rate, v.energy, v.solar, v.sunlit):
                    series.forget_before(done_s)
        return n

    def _target_position(self, j: int, t_s: float) -> tuple[float, float]:
        with self._lock:
            series = self._target_series[j]
            times = [s[0] for s in series]
            k = bisect.bisect_right(times, t_s + 1e-6)
            entry = series[max(0, k - 1)] if series else None
            if k > 1:
                del series[:k - 2]   # older predictions will not be needed again
        if entry is None:
            tr = self.scenario.targets[j].waypoints[0]
            return tr.east_m, tr.north_m
        _, path, (ve, vn) = entry
        if t_s < path[0, 0]:
            # Before the first state the emulator published (it starts a few ms into the run).
            dt = t_s - path[0, 0]
            return float(path[0, 1] + ve * dt), float(path[0, 2] + vn * dt)
        return (float(np.interp(t_s, path[:, 0], path[:, 1])),
                float(np.interp(t_s, path[:, 0], path[:, 2])))

    def _write_row(self, k: int) -> None:
        s = self.scenario
        t = k * self.config.dt_s
        self.filled[k] = any(v.seed_t_s is not None and t > v.seed_t_s + 1e-6 and (
            v.first_new_t_s is None or t < v.first_new_t_s - 1e-6) for v in self.vehicles)
        for i, (spec, v) in enumerate(zip(s.uavs, self.vehicles)):
            p = v.position.interpolated(t)
            if p is None:
                p = (spec.start.east_m, spec.start.north_m, 0.0, 0.0, 0.0)
            # Vehicles tick on their own boot grid, a few ms off ours: positions and heading
            # are interpolated to t_k; the controls and the energy are held from the last tick.
            a = v.attitude.interpolated(t)
            heading = math.atan2(a[1], a[0]) if a is not None else spec.start.heading_rad
            omega = (v.yaw_rate.held(t) or (0.0,))[0]
            speed = p[3] * math.cos(heading) + p[4] * math.sin(heading)
            energy = (v.energy.held(t) or (spec.start_energy_j,))[0]
            solar = (v.solar.held(t) or (0.0,))[0]
            sunlit = (v.sunlit.held(t) or (1.0,))[0] >= 0.5
            self.hist[k, i] = (p[0], p[1], p[2], speed, omega, energy, solar, float(sunlit),
                               heading)
            if self.writer is not None:
                self.writer.uav_sample(spec.id, UavSample(t, p[0], p[1], p[2], heading, speed,
                                                          omega, energy, solar, sunlit))
        for j, spec in enumerate(s.targets):
            x, y = self._target_position(j, t)
            self.target_xy[k, j] = (x, y)
            if self.writer is not None:
                self.writer.target_sample(spec.id, TargetSample(t, x, y))
        self._evaluate_row(k)

    def _evaluate_row(self, k: int) -> None:
        """What row k adds to the figures (shadow entries, coverage, visits); also the replay
        of a resumed recorder over the rows it read back."""
        t = k * self.config.dt_s
        for i in range(len(self.scenario.uavs)):
            if k and self._at_altitude(k - 1, i) and self._at_altitude(k, i) and \
                    self.hist[k - 1, i, 7] > 0.5 and self.hist[k, i, 7] < 0.5:
                self.shadow_entries[i] += 1
        self._coverage(k, t)

    def resume_from(self, state, now_sim_s: float) -> None:
        """Take the rows read back from disk (fleet/recorder_resume.py) as written, replay
        their figures, and seed every series with the last of them, so that the rows nobody
        recorded while this recorder was down are filled from them to the first new sample."""
        n = state.rows
        dt = self.config.dt_s
        wall = time.monotonic()
        for k in range(n):
            for i, rows in enumerate(state.uav_rows):
                _t, x, y, z, heading, v, omega, energy, solar, sunlit = rows[k]
                self.hist[k, i] = (x, y, z, v, omega, energy, solar, sunlit, heading)
            for j, rows in enumerate(state.target_rows):
                self.target_xy[k, j] = rows[k, 1:3]
            self._evaluate_row(k)
        self.rows_written = n
        for i, rows in enumerate(state.uav_rows):
            veh = self.vehicles[i]
            for row in rows[max(0, n - 1):]:
                t, x, y, z, heading, v, omega, energy, solar, sunlit = row
                veh.position.add(t, (x, y, z, v * math.cos(heading), v * math.sin(heading)))
                veh.attitude.add(t, (math.cos(heading), math.sin(heading)))
                veh.yaw_rate.add(t, (omega,))
                veh.energy.add(t, (energy,))
                veh.solar.add(t, (solar,))
                veh.sunlit.add(t, (sunlit,))
                veh.last_t_s = t
                veh.seed_t_s = t
            # Not silent yet: wait the usual while for its telemetry before holding values.
            veh.last_wall_s = wall
        for j, rows in enumerate(state.target_rows):
            if not len(rows):
                continue
            t, x, y = rows[-1]
            ve, vn = ((rows[-1, 1:3] - rows[-2, 1:3]) / dt) if len(rows) > 1 else (0.0, 0.0)
            horizon = self.scenario.duration_s
            path = np.array([[t, x, y], [t + horizon, x + ve * horizon, y + vn * horizon]])
            self._target_series[j].append((t, path, (float(ve), float(vn))))
        self._target_wall_s = wall
        last_s = (n - 1) * dt if n else -math.inf
        self._events_after_s = last_s
        self.resumes.append({"rows_kept": n, "last_row_s": round(max(0.0, last_s), 3),
                             "resumed_at_s": round(now_sim_s, 3),
                             "torn_bytes_cut": state.cut_bytes})

    def merge_reported(self, ledger) -> None:
        """A resumed recorder missed the visit reports sent while it was down: the fleet's
        ledger (as synced at start and kept since) has them."""
        with self._lock:
            for j, spec in enumerate(self.scenario.targets):
                self._reported[j] = merge_visits([*self._reported[j],
                                                  *ledger.visits(spec.id)])

    def _at_altitude(self, k: int, i: int) -> bool:
        return bool(at_altitude(self.hist[k, i, 2], self.scenario.altitude_m))

    def _coverage(self, k: int, t: float) -> None:
        s = self.scenario
        n_u, n_t = len(s.uavs), len(s.targets)
        cov = np.zeros((n_u, n_t), dtype=bool)
        flying = np.array([self._at_altitude(k, i) for i in range(n_u)], dtype=bool)
        if self.filled[k]:
            flying[:] = False
        if n_t and flying.any():
            cov[flying] = coverage_matrix(self.world, self.hist[k, flying, :2],
                                          self.target_xy[k], self.radius[flying])
        self.coverage[k] = cov.any(axis=0)
        for j in np.flatnonzero(self.coverage[k]):
            self._last_visit[j] = t
        self._record_visits(cov, t, t - self.config.dt_s)

    def _record_visits(self, cov: np.ndarray, t: float, t_prev: float) -> None:
        starting = cov & np.isnan(self._open_since)
        ending = ~cov & ~np.isnan(self._open_since)
        for i, j in zip(*np.nonzero(ending)):
            if self.writer is not None:
                self.writer.visit(VisitRecord(float(self._open_since[i, j]),
                                              self.scenario.targets[j].id,
                                              self.scenario.uavs[i].id, t_prev))
            self._open_since[i, j] = np.nan
        self._open_since[starting] = t

    def _flush_events(self, t_limit_s: float) -> None:
        with self._lock:
            # Resumed: what the bus replays from before the restart is on disk already.
            due = [p for p in self._events if p.t_s <= t_limit_s
                   and p.t_s > self._events_after_s]
            self._events = [p for p in self._events if p.t_s > t_limit_s]
        if self.writer is not None:
            for p in sorted(due, key=lambda p: (p.t_s, p.event.uav)):
                self.writer.event(p.event)

    def close_open_visits(self) -> None:
        n_u, n_t = len(self.scenario.uavs), len(self.scenario.targets)
        last_t = (self.rows_written - 1) * self.config.dt_s
        self._record_visits(np.zeros((n_u, n_t), dtype=bool), last_t + self.config.dt_s, last_t)
        self._flush_events(math.inf)

    # ------------------------------------------------------------ figures

    def merged_visits(self, rows: int | None = None) -> list[list[Visit]]:
        rows = self.rows_written if rows is None else rows
        t = np.arange(rows) * self.config.dt_s
        gap = MERGE_GAP_FACTOR * self.config.dt_s
        out = []
        for j in range(len(self.scenario.targets)):
            flags = self.coverage[:rows, j]
            edges = np.diff(np.concatenate([[False], flags, [False]]).astype(np.int8))
            starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
            out.append(merge_visits([Visit(float(t[a]), float(t[b]))
                                     for a, b in zip(starts, ends)], gap))
        return out

    def status(self, now_sim_s: float) -> dict:
        rows = self.rows_written
        t = max(0.0, (rows - 1) * self.config.dt_s)
        visits = self.merged_visits(rows)
        revisit = max((revisit_time(v, t) for v in visits), default=0.0) if rows else 0.0
        battery = []
        for i, spec in enumerate(self.scenario.uavs):
            e = self.hist[rows - 1, i, 5] if rows else spec.start_energy_j
            battery.append(round(100.0 * e / spec.battery_capacity_j, 1))
        return {"t_s": round(t, 2), "now_s": round(now_sim_s, 2),
                "visits": sum(len(v) for v in visits), "max_revisit_s": round(revisit, 2),
                "battery_pct": battery, "uavs": [u.id for u in self.scenario.uavs],
                "alive": sorted(self._alive), "duration_s": self.scenario.duration_s}

    def summaries(self) -> tuple[UavSummary, ...]:
        s = self.scenario
        rows = self.rows_written
        hist = self.hist[:rows]
        dt = self.config.dt_s
        n_u = len(s.uavs)
        pos = hist[:, :, :3]
        inside = self.world.inside_building(pos.reshape(-1, 3)).reshape(rows, n_u) if rows else \
            np.zeros((0, n_u), dtype=bool)
        filled = self.filled[:rows]
        inside[filled] = False
        entries = np.diff(np.concatenate([np.zeros((1, n_u), dtype=bool), inside]).astype(
            np.int8), axis=0) == 1
        if n_u > 1 and rows:
            xy = pos[:, :, :2]
            sep = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)
            sep[:, np.arange(n_u), np.arange(n_u)] = np.inf
            # Separation matters in the air: two UAVs parked at a shared start are not a risk.
            # One-sided, unlike the "at z" phase: two UAVs meeting in an RTL above z still count.
            airborne = pos[:, :, 2] >= s.altitude_m - ALTITUDE_TOLERANCE_M
            both = airborne[:, :, None] & airborne[:, None, :]
            sep[~both] = np.inf
            sep[filled] = np.inf
            min_sep = sep.min(axis=(0, 2))
        else:
            min_sep = np.full(n_u, np.inf)
        clearance = building_clearance_m(self.world.polygons, self.world.heights_m,
                                         pos.reshape(-1, 3)).reshape(rows, n_u)
        clearance[filled] = np.inf
        out = []
        for i, (spec, v) in enumerate(zip(s.uavs, self.vehicles)):
            # Take-off, climb, landing and RTL are in the SITL rows: split them from the mission.
            ph = phase_figures(pos[:, i, 2], hist[:, i, 7] >= 0.5, inside[:, i], clearance[:, i],
                               s.altitude_m, dt)
            applied = hist[1:, i]
            energy = hist[:, i, 5] if rows else np.array([spec.start_energy_j])
            power = np.array([spec.power.power_w(x) for x in applied[:, 3]]) if rows > 1 else \
                np.zeros(0)
            used = v.consumed_j if v.consumed_j is not None else float(power.sum() * dt)
            out.append(UavSummary(
                id=spec.id,
                distance_m=float(np.abs(applied[:, 3]).sum() * dt),
                energy_used_j=float(used),
                energy_harvested_j=float(applied[:, 6].sum() * dt),
                start_energy_j=float(energy[0]),
                final_energy_j=float(energy[-1]),
                min_energy_j=float(energy.min()),
                shadow_time_s=float((applied[:, 7] < 0.5).sum() * dt),
                collisions=max(int(entries[:, i].sum()), v.building_hits),
                time_in_building_s=float(inside[1:, i].sum() * dt),
                min_separation_m=float(min_sep[i]),
                planner=PlannerStats(),
                shadow_time_at_z_s=ph.shadow_time_at_z_s,
                shadow_time_transit_s=ph.shadow_time_transit_s,
                time_in_building_at_z_s=ph.time_in_building_at_z_s,
                time_in_building_transit_s=ph.time_in_building_transit_s,
                min_clearance_at_z_m=ph.min_clearance_at_z_m,
                min_clearance_transit_m=ph.min_clearance_transit_m))
        return tuple(out)

    def report(self, wall_time_s: float, bus_rejections: int) -> dict:
        s = self.scenario
        rows = self.rows_written
        visits = self.merged_visits()
        T = s.duration_s
        targets = tuple(TargetSummary(t.id, tuple(v), revisit_time(v, T),
                                      max_gap_with_ends_s(v, T))
                        for t, v in zip(s.targets, visits))
        uavs = self.summaries()
        result = MissionResult(s.name, s.seed, s.planner.policy, T, self.config.dt_s, uavs,
                               targets, np.arange(rows) * self.config.dt_s,
                               self.coverage[:rows])
        # The bound depends only on the scenario, so SITL and in-process reports carry the same.
        report = report_dict(result, scenario_file=self.config.scenario_file,
                             revisit_bound=scenario_bound(s))
        # Plan counts and times live inside each onboard service; they do not cross the wire.
        report["planner"] = {k: None for k in report["planner"]}
        for u in report["uavs"]:
            u["plans"] = u["plan_failures"] = None
        with self._lock:
            reported = [merge_visits(v) for v in self._reported]
            link_visits, bus_messages = self.link_visits, self.bus_messages
        shadow_rule = s.planner.shadow_rule
        report["sitl"] = {
            "rows": rows,
            "complete": rows == self.n_rows,
            "reported_max_revisit_s": max((revisit_time(v, T) for v in reported), default=0.0),
            "reported_visits": [len(v) for v in reported],
            "reported_visit_intervals_s": {
                str(t.id): [[round(v.start_s, 6), round(v.end_s, 6)] for v in vis]
                for t, vis in zip(s.targets, reported)},
            "recorder_resumes": list(self.resumes),
            "vehicle_reboots": [v.reboots for v in self.vehicles],
            "filled_rows": int(self.filled[:rows].sum()),
            "visit_reports": link_visits,
            "bus_messages": bus_messages,
            "bus_rejections": bus_rejections,
            "shadow_rule": shadow_rule,
            "shadow_entries": list(self.shadow_entries),
            "empty_battery_reports": [v.empty_reports for v in self.vehicles],
            "building_hits_reported": [v.building_hits for v in self.vehicles],
            "safety": safety_violations(s, uavs, self.shadow_entries,
                                        [v.empty_reports for v in self.vehicles]),
            **self.config.extra_report,
        }
        report["wall_time_s"] = wall_time_s
        return report


def safety_violations(scenario: Scenario, uavs: Sequence[UavSummary],
                      shadow_entries: Sequence[int], empty_reports: Sequence[int]) -> list[str]:
    """One short sentence per broken rule (empty: none)."""
    out = []
    for spec, u, shadows, empties in zip(scenario.uavs, uavs, shadow_entries, empty_reports):
        if u.collisions:
            out.append(f"UAV {spec.id} entered a building {u.collisions} time(s)")
        if u.min_energy_j <= 0.0 or empties:
            out.append(f"UAV {spec.id} ran its battery empty")
        if shadows and scenario.planner.shadow_rule == "no_margin":
            out.append(f"UAV {spec.id} flew into shadow {shadows} time(s) under the "
                       f"no-margin rule")
    return out


def main(config: RecorderConfig) -> int:
    """Record until the mission's end (then write report and plots, exit 0) or until
    SIGTERM/SIGINT (close the partial run directory, exit 0 as well: it was asked to)."""
    scenario = config.scenario
    clock = SimClock(config.epoch_unix_s, config.speedup)
    world = World.from_scenario(scenario)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM,
                                                                     signal.SIGINT)}
    notify = _Notify()
    decoder = gcs.GcsDecoder()
    began = time.perf_counter()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        udp.bind((config.gcs_host, config.gcs_port))
        udp.setblocking(False)
        state = None
        if config.resume and all((config.out_dir / "tracks" / f"uav-{u.id}.csv").exists()
                                 for u in scenario.uavs):
            from fleet.recorder_resume import prepare_resume
            state = prepare_resume(config.out_dir, scenario, config.dt_s)
        with RunWriter(config.out_dir, scenario_to_dict(scenario), [u.id for u in scenario.uavs],
                       [t.id for t in scenario.targets], resume=state is not None) as writer:
            rec = FleetRecorder(config, writer, world)
            if state is not None:
                rec.resume_from(state, clock.now_s())
                print(f"recorder: resumed after {state.rows} rows on disk "
                      f"(t={max(0, state.rows - 1) * config.dt_s:.2f} s; {state.cut_bytes} torn "
                      f"bytes cut), now t={clock.now_s():.1f} s", flush=True)
            handlers = Handlers(on_uav_state=rec.on_uav_state, on_claim=rec.on_claim,
                                on_visit=rec.on_visit, on_target_state=rec.on_target_state,
                                on_presence=rec.on_presence)
            with FleetBus(config.bus, ObserverRole(), now_s=clock.now_s, handlers=handlers) as bus:
                if state is not None:
                    bus.sync()      # the fleet's ledgers: the visit reports it missed
                notify.send("READY=1\nSTATUS=" + json.dumps(rec.status(clock.now_s())))
                if config.plots:
                    # matplotlib takes seconds to import: do it while the fleet flies, not after.
                    threading.Thread(target=importlib.import_module, args=("autonomy.plots",),
                                     daemon=True).start()
                finished = _loop(rec, udp, decoder, clock, stop, notify, writer)
                if finished:
                    end_wall = time.monotonic() + config.end_grace_wall_s
                    while time.monotonic() < end_wall and not stop.is_set():
                        _drain(udp, decoder, rec)
                        time.sleep(0.02)
                rejections = bus.rejection_counter.total
                if state is not None:
                    rec.merge_reported(bus.ledger)
            rec.close_open_visits()
            writer.close()
            if not finished:
                notify.send("STOPPING=1\nSTATUS=" + json.dumps(
                    {**rec.status(clock.now_s()), "interrupted": True}))
                print(f"recorder: interrupted at t={rec.rows_written * config.dt_s:.1f} s; "
                      f"partial run directory {config.out_dir}", flush=True)
                return 0
            report = rec.report(time.perf_counter() - began, rejections)
            report["sitl"]["mavlink_frames"] = decoder.accepted
            report["sitl"]["mavlink_rejected"] = decoder.rejected
            plots = []
            if config.plots:
                from autonomy.plots import plot_run
                plots = plot_run(config.out_dir, scenario, world, report)
            report["plots"] = [str(p.relative_to(config.out_dir)) for p in plots]
            writer.finish(report)
            notify.send("STOPPING=1\nSTATUS=" + json.dumps({**rec.status(clock.now_s()),
                                                            "finished": True}))
            print(f"recorder: {rec.rows_written} rows, {decoder.accepted} MAVLink frames "
                  f"({decoder.rejected} rejected), {rec.bus_messages} bus messages "
                  f"({rejections} rejected); max revisit {report['max_revisit_s']:.1f} s",
                  flush=True)
            return 0
    finally:
        udp.close()
        notify.close()
        for s, handler in previous.items():
            signal.signal(s, handler)


def _drain(udp: socket.socket, decoder: gcs.GcsDecoder, rec: FleetRecorder) -> int:
    n = 0
    wall = time.monotonic()
    for _ in range(MAX_DATAGRAMS_PER_POLL):
        try:
            data, source = udp.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            break
        n += 1
        for item in decoder.decode(data, source):
            rec.on_telemetry(item, wall)
    return n


def _loop(rec: FleetRecorder, udp: socket.socket, decoder: gcs.GcsDecoder, clock: SimClock,
          stop: threading.Event, notify: _Notify, writer: RunWriter) -> bool:
    """True when every row up to T is written; False when stopped early."""
    next_status = 0.0
    T = rec.scenario.duration_s
    while not stop.is_set():
        try:
            select.select([udp], [], [], 0.02)
        except InterruptedError:
            pass
        while _drain(udp, decoder, rec) == MAX_DATAGRAMS_PER_POLL:
            pass
        now = clock.now_s()
        wall = time.monotonic()
        rec.write_rows_until(min(T, rec.ready_until(now, wall)))
        if wall >= next_status:
            next_status = wall + STATUS_PERIOD_WALL_S
            writer.flush()
            notify.send("STATUS=" + json.dumps(rec.status(now)))
        if rec.rows_written == rec.n_rows:
            return True
    return False
