"""The onboard service: the wiring of its parts and the phases it runs (docs/onboard.md has
the behaviour in prose, and "Parts" the map of this package).

connect (own HEARTBEAT, wait for the autopilot's) -> READY -> setup (streams, GUIDED, arm,
takeoff to z; skipped parts when the vehicle is already flying) -> mission: the control loop
streams velocity setpoints at `control.setpoint_hz` of vehicle time from the path tracker,
while a planner thread runs the navigator (Alg. 2/3) on the fleet state from the bus -> end
(at T, on SIGTERM/SIGINT) by the configured action.

Parts: Session (MAVLink), ControlGuard (setpoints), FleetParticipant (bus), StateRecords
(state directory), PlannerWorker (the planner thread), Lifecycle (systemd). They do not know
each other: this module hands each one callables onto the others, so every dependency
between parts is written here.

Threads: the control loop owns the MAVLink link and runs every part but the planner; the
planner thread owns the Navigator; the bus calls back on zenoh's threads (only into
FleetBus's own locked state, plus presence logs). Signal handlers only set a flag.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from autonomy.navigator import NavigatorConfig, Navigator, uav_rng
from autonomy.onboard.config import EndAction, OnboardConfig
from autonomy.onboard.controller import Setpoint
from autonomy.onboard.grid_cache import GridCacheDir
from autonomy.onboard.guard import ControlGuard
from autonomy.onboard.lifecycle import INTERNAL_ERROR_EXIT, Lifecycle, run_process
from autonomy.onboard.log import EventLog
from autonomy.onboard.mavlink_link import FlightMode, MavlinkLink, Result
from autonomy.onboard.notify import Notifier
from autonomy.onboard.participant import FleetParticipant
from autonomy.onboard.planner_worker import PREPARATION_THREAD, PREPARATION_YIELD_S, PlannerWorker
from autonomy.onboard.records import StateRecords
from autonomy.onboard.session import LinkLost, Session, SessionHooks, Stop, open_link
from autonomy.onboard.state import GuidanceSlot, Reported
from autonomy.onboard.store import MissionStore, state_dir
from autonomy.vehicle import UnicycleCommand, VehicleModel
from autonomy.world import World

if TYPE_CHECKING:
    from fleet.bus_open import BusWait

STATUS_PERIOD_WALL_S = 5.0
SETUP_RETRY_WALL_S = 1.0
SLOW_LOOP_FRACTION = 0.25        # a control iteration over this share of GUID_TIMEOUT is slow


def vehicle_model(spec) -> VehicleModel:
    return VehicleModel(max_speed_m_s=spec.max_speed_m_s,
                        max_yaw_rate_rad_s=spec.max_yaw_rate_rad_s,
                        battery_capacity_j=spec.battery_capacity_j, power=spec.power,
                        solar=spec.solar)


class Service:
    def __init__(self, config: OnboardConfig, *, now_s: Callable[[], float],
                 log: EventLog, notifier: Notifier, stop: threading.Event,
                 wall_s: Callable[[], float] = time.monotonic,
                 epoch_unix_s: float | None = None) -> None:
        self.config = config
        self.now_s = now_s
        self.epoch_unix_s = epoch_unix_s     # the mission clock's epoch: keys the stored records
        self.wall_s = wall_s
        self.log = log
        self.stop = stop
        self.lifecycle = Lifecycle(notifier, wall_s)
        scenario = config.scenario
        self.spec = next(u for u in scenario.uavs if u.id == config.uav_id)
        self.model = vehicle_model(self.spec)
        self.world = World.from_scenario(scenario)
        self.merge_gap_s = 1.5 * (1.0 / config.mavlink.telemetry_hz) * 2.0
        self.grid_cache = GridCacheDir(self._grid_cache_dir(), log)
        rng = uav_rng(config.seed, config.uav_id)
        self.navigator = Navigator(self.spec.id, self.world, self.model,
                                   self.spec.footprint_radius_m, scenario.planner, rng,
                                   config=NavigatorConfig(deviation_tolerance_m=30.0),
                                   grid_source=self.grid_cache, clock=planner_clock)
        self.slot = GuidanceSlot()
        # Built in run(): they need the state directory (the link's signing timestamp too).
        self.link: MavlinkLink | None = None
        self.session: Session | None = None
        self.records: StateRecords | None = None
        self.fleet = FleetParticipant(config, self.world, self.model,
                                      self.spec.footprint_radius_m, log=log, now_s=now_s,
                                      record_visit=self._record_visit)
        self.guard = ControlGuard(config, self.world, self.model, self.slot, self._send, log)
        self.planner = PlannerWorker(config, self.navigator, vehicle=self._vehicle,
                                     fleet=self.fleet, slot=self.slot, now_s=now_s,
                                     wall_s=wall_s, log=log, stop=stop,
                                     beat=self.lifecycle.planner_turn)
        self._last_status_wall = -math.inf
        self.slow_loops = 0
        self.link_losses = 0

    # ------------------------------------------------------------------ wiring
    def _grid_cache_dir(self) -> Path:
        # In the state directory by default: a restarted service finds its grids there.
        if self.config.grid_cache_dir is not None:
            return self.config.grid_cache_dir
        return state_dir(self.config.state_dir) / "grid-cache"

    def _send(self, sp: Setpoint) -> None:
        self.link.send_velocity(sp.vel_east_m_s, sp.vel_north_m_s, sp.climb_m_s,
                                sp.yaw_rate_rad_s)

    def _vehicle(self) -> tuple[Reported | None, UnicycleCommand]:
        return self.session.reported if self.session else None, self.guard.command

    def _record_visit(self, target_id: int, start_s: float, end_s: float) -> None:
        self.records.visit(target_id, start_s, end_s)

    def _store_phase(self, phase: str, t_s: float) -> None:
        if self.records is not None:
            self.records.phase(phase, t_s)

    def _publish_state(self, t: float, force: bool = False) -> None:
        self.fleet.publish_state(t, self.session.status(), self.slot.current, force)

    def _idle(self, t: float) -> None:
        # While connecting and setting up: the fleet still hears from us, systemd too.
        self._publish_state(t)
        self.lifecycle.waiting()

    def _coverage(self, t: float) -> None:
        self.fleet.coverage(t, self.session.reported)

    def warm_up(self) -> None:
        """Build the world's and the planner's lazy tables now, before flying: the first
        decision would otherwise hold the interpreter for a second or more while the control
        loop waits."""
        began = self.wall_s()
        t = max(0.0, self.now_s())
        grid = getattr(self.navigator.check, "grid", None)
        if callable(grid):
            grid(t)
        spec = self.spec.start
        self.world.camera_los(np.array([[spec.east_m, spec.north_m]] * 8),
                              np.array([[spec.east_m + 1.0, spec.north_m]] * 8))
        self.world.sunlit_at(spec.east_m, spec.north_m, self.config.altitude_m, t)
        self.log.info("warm_up", took_wall_s=self.wall_s() - began,
                      grids_built=self.grid_cache.built, grids_mapped=self.grid_cache.hits,
                      grids_rejected=self.grid_cache.rejected)

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        from fleet.bus import BusConfig, FleetBus, Handlers, UavRole
        from fleet.bus_open import OpenStopped
        cfg = self.config
        z = cfg.zenoh
        bus_config = BusConfig(z.config_file, fleet=z.fleet, listen=z.listen, connect=z.connect,
                               visit_merge_gap_s=self.merge_gap_s)
        directory = state_dir(cfg.state_dir)
        self.records = StateRecords(MissionStore(directory, cfg.uav_id, self.merge_gap_s),
                                    log=self.log, notifier=self.lifecycle.notifier,
                                    wall_s=self.wall_s)
        if self.epoch_unix_s is not None:
            self.records.begin_mission(self.epoch_unix_s)
        self.link = open_link(cfg, directory)
        self.session = Session(cfg, self.link, now_s=self.now_s, wall_s=self.wall_s,
                               log=self.log, notifier=self.lifecycle.notifier, stop=self.stop,
                               hooks=SessionHooks(idle=self._idle, reports=self._coverage,
                                                  airborne=lambda t: self._store_phase(
                                                      "airborne", t)))
        why = "signal"
        # No log line yet: a bad zenoh file must stay a one-line error. A wait says so
        # within seconds (waiting_for_fleet_bus).
        self.lifecycle.status("opening the fleet bus")
        try:
            with FleetBus(bus_config, UavRole(cfg.uav_id), now_s=self.now_s,
                          handlers=Handlers(on_presence=self.fleet.on_presence),
                          stop=self.stop, on_wait=self._bus_waiting,
                          tick=self.lifecycle.waiting) as bus:
                self.fleet.attach(bus)
                self.log.info("bus_open", fleet=z.fleet, session=bus.session_id)
                try:
                    # Bounded (BusConfig.sync_timeout_s, 2 s): a signal meanwhile is seen
                    # right after it.
                    bus.sync()
                    self.session.check_stop()
                    self.fleet.restore(self.records.loaded, self.records.store.path)
                    self.warm_up()
                    why = self._phases()
                except Stop:
                    why = "signal"
                except Exception as exc:  # noqa: BLE001 - a bug: leave, let systemd restart us
                    # No end action: without setpoints the autopilot holds after GUID_TIMEOUT
                    # and the restarted service resumes from there.
                    self.log.error("internal_error", error=f"{type(exc).__name__}: {exc}")
                    self.lifecycle.stopping(f"internal error: {type(exc).__name__}")
                    return INTERNAL_ERROR_EXIT
                self.planner.pause()
                # Still on the bus: the last visits and the final state reach the fleet.
                self.lifecycle.stopping(f"ending the mission: {why}")
                self.fleet.close_visits()
                self.end(why)
                self.fleet.detach()
                self._fleet_summary(bus)
        except OpenStopped:
            # Never on the bus, so nothing to end: the vehicle was never commanded.
            self.lifecycle.stopping("stopped while waiting for the fleet bus")
            why = "signal (waiting for the fleet bus)"
        finally:
            self.stop.set()
            # The planner thread is a daemon: a decision still running is not waited for
            # long (systemd's stop, and ours, must stay within seconds).
            self.planner.join(timeout_s=1.0)
            self.records.close()
            self.link.close()
        self._exit_line(why)
        return 0

    def _bus_waiting(self, wait: BusWait) -> None:
        """The fleet bus is not up yet (fleet/bus_open.py): say where and why, in the log
        and in systemd's STATUS=, at growing intervals. READY=1 waits for it."""
        self.log.warning("waiting_for_fleet_bus", endpoint=wait.endpoint,
                         waited_s=round(wait.waited_s, 1), attempt=wait.attempt,
                         reason=wait.reason)
        self.lifecycle.status(f"waiting for the fleet bus ({wait.endpoint}) for "
                              f"{wait.waited_s:.0f} s: {wait.reason}")

    def _fleet_summary(self, bus) -> None:
        rejections = {r.value: n for r, n in bus.rejections().items() if n}
        ledger = bus.ledger
        self.log.info("fleet_summary", accepted=bus.accepted,
                      rejected=sum(rejections.values()),
                      reasons=",".join(f"{k}:{v}" for k, v in rejections.items()) or "-",
                      ledger=";".join(f"{tid}:{v.start_s:.2f}-{v.end_s:.2f}"
                                      for tid in ledger.target_ids
                                      for v in ledger.visits(tid)) or "-")

    def _exit_line(self, why: str) -> None:
        g, link = self.guard, self.link
        self.log.info("exit", why=why, setpoints=g.setpoints, guard_stops=g.guard_stops,
                      guard_slowdowns=g.guard_slowdowns, slow_control_loops=self.slow_loops,
                      bad_mavlink_frames=link.bad_frames,
                      signing_rejected=",".join(
                          f"{k}:{v}" for k, v in link.signing_rejections.items())
                      if link.signing_rejections else "-",
                      store_errors=self.records.errors, command_retries=link.retries_sent,
                      max_setpoint_gap_s=g.max_setpoint_gap_s,
                      visits=self.fleet.visits_recorded, link_losses=self.link_losses,
                      decisions_prepared=self.navigator.stats.prepared,
                      decisions_adopted=self.navigator.stats.adopted,
                      decisions_live=self.planner.live_decisions,
                      prepare_errors=self.planner.prepare_errors)

    def _phases(self) -> str:
        cfg = self.config
        session = self.session
        while True:
            try:
                session.connect()
                if self.lifecycle.ready_once(f"link and bus up (UAV {cfg.uav_id})"):
                    self.log.info("ready")
                if self.now_s() >= cfg.end_s:
                    return "mission time up"
                if not session.setup():
                    self.log.warning("setup_failed", retry_in_s=SETUP_RETRY_WALL_S)
                    time.sleep(SETUP_RETRY_WALL_S)
                    continue
                return self.fly()
            except LinkLost:
                self.link_losses += 1
                self.planner.pause()
                self.guard.interrupted()
                silent_s = session.lost()
                self.fleet.close_visits()
                self.log.warning("link_lost", t_s=self.now_s(), silent_s=silent_s)
                self.lifecycle.status("autopilot link lost: the vehicle flies its own "
                                      "failsafe; reconnecting")
                self._publish_state(self.now_s(), force=True)

    def fly(self) -> str:
        """The mission until T, an override or stop; raises LinkLost. Returns why it ended."""
        cfg, session = self.config, self.session
        session.start_mission()
        self.lifecycle.status(f"flying the mission (UAV {cfg.uav_id})")
        self.log.info("mission", end_s=cfg.end_s)
        self.planner.start()
        period = 1.0 / cfg.control.setpoint_hz
        slow_wall_s = SLOW_LOOP_FRACTION * cfg.control.guided_timeout_s / cfg.speedup
        next_s = self.now_s()
        last_loop_s = next_s
        while True:
            if self.stop.is_set():
                raise Stop()
            began = self.wall_s()
            session.pump()
            t = self.now_s()
            self._check_stall(t, last_loop_s)
            last_loop_s = t
            if t >= cfg.end_s:
                self.log.info("mission_time_up", t_s=t)
                return "mission time up"
            if session.overridden(t):
                return "operator override"
            session.heartbeat_due(t, active=True)
            if t >= next_s:
                self.guard.control(t, session.reported)
                next_s = max(next_s + period, t)
            self._publish_state(t)
            self.lifecycle.control_turn()
            self.records.watch()
            self._status_line(t)
            self._slow_loop(t, self.wall_s() - began, slow_wall_s)
            wait = (next_s - self.now_s()) / cfg.speedup
            time.sleep(min(max(wait, 0.0005), 0.02))

    def _check_stall(self, t: float, last_loop_s: float) -> None:
        """A control loop that did not run for a link timeout (the process was stopped or
        starved) left the vehicle on its own failsafes, exactly as a lost link does: resume
        the same way (setup again from the vehicle's state), so a failsafe's mode change is
        not taken for an operator's override."""
        if t - last_loop_s > self.session.link_timeout_s:
            self.log.warning("stalled", t_s=t, gap_s=t - last_loop_s)
            raise LinkLost()

    def _slow_loop(self, t: float, took_wall_s: float, limit_wall_s: float) -> None:
        """Count (and log, sparsely) control iterations that took a good share of
        GUID_TIMEOUT: on a CPU-starved machine they are where setpoint gaps come from."""
        if took_wall_s <= limit_wall_s:
            return
        self.slow_loops += 1
        if self.slow_loops % 20 == 1:
            self.log.warning("slow_control_loop", t_s=t, took_wall_s=took_wall_s,
                             vehicle_s=took_wall_s * self.config.speedup, count=self.slow_loops)

    def _status_line(self, t: float) -> None:
        w = self.wall_s()
        if w - self._last_status_wall < STATUS_PERIOD_WALL_S:
            return
        self._last_status_wall = w
        g, mode, rep = self.slot.current, self.session.mode_name, self.session.reported
        bus = self.fleet.bus
        rejected = sum(bus.rejections().values()) if bus is not None else 0
        visits = self.fleet.visits_recorded
        text = f"t={t:.0f}s mode={mode} nn={g.nn if g else None} visits={visits} " \
               f"rejected={rejected}"
        if self.records.alarm is not None:
            text = f"ALARM: state directory failing ({self.records.alarm}); " + text
        self.lifecycle.status(text)
        self.log.info("status", t_s=t, mode=mode, nn=g.nn if g else None, visits=visits,
                      setpoints=self.guard.setpoints,
                      max_setpoint_gap_s=self.guard.max_setpoint_gap_s, rejected=rejected,
                      nav_updates=self.planner.updates,
                      max_tracking_error_m=self.guard.max_tracking_error_m,
                      store_pending=self.records.pending, lag_s=t - (rep.t_s if rep else t))
        self.guard.max_tracking_error_m = 0.0

    def end(self, why: str) -> None:
        if why == "operator override":
            # The vehicle is in someone else's hands: commanding it now would fight them.
            self.session.mode_name = "hold"
            self.log.info("end_action", why=why, action="none", mode="-", result="-")
            self._store_phase("ended:override", self.now_s())
            self._publish_state(self.now_s(), force=True)
            return
        action = self.config.mission.end_action
        mode = {EndAction.HOLD: FlightMode.LOITER, EndAction.RTL: FlightMode.RTL,
                EndAction.LAND: FlightMode.LAND}[action]
        self.session.mode_name = {EndAction.HOLD: "hold", EndAction.RTL: "rtl",
                                  EndAction.LAND: "land"}[action]
        result: Result = self.session.end_action(mode)
        self.log.info("end_action", why=why, action=action.value, mode=mode.name,
                      result=result.name)
        self._store_phase(f"ended:{action.value}", self.now_s())
        self._publish_state(self.now_s(), force=True)


def planner_clock() -> float:
    """The planner's clock on board: the calling thread's CPU time (the deadline then does
    not depend on the speed-up or the machine's load). A plan-ahead preparation, which runs
    beside the planner thread, gives up the GIL for a moment at each of its clock reads (one
    per RRT round): two CPU-bound threads otherwise starved the planner's updates by
    seconds of vehicle time at x20."""
    if threading.current_thread().name.startswith(PREPARATION_THREAD):
        time.sleep(PREPARATION_YIELD_S)
    return time.thread_time()


def main(config: OnboardConfig) -> int:
    return run_process(config, Service)
