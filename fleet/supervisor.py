"""Supervision of `sunpatrol sim`'s children the way their systemd units supervise them, and the
`--chaos SEED` fault schedule.

Restart policy (docs/deploy.md, "Supervision"), per role, copied from deploy/systemd/*.service
(tests/test_supervisor.py reads the units and fails if these drift apart):

    onboard   sunpatrol-onboard@.service   Restart=on-failure RestartSec=2s
                                           StartLimitIntervalSec=120 StartLimitBurst=5
    vehicle   sunpatrol-vehicle@.service   Restart=on-failure RestartSec=2s  (start limit:
    targets   sunpatrol-targets.service     systemd's defaults, DefaultStartLimitIntervalSec=10s,
                                            DefaultStartLimitBurst=5)
    recorder  (no unit: `sunpatrol record` runs by hand on a ground station) the SITL units'
              policy: on-failure, 2 s, 10 s / 5

Semantics are systemd's (systemd.service(5), Restart=on-failure; systemd.unit(5), StartLimit*):
a process that exits non-zero or is killed by a signal other than the "clean" ones (SIGHUP,
SIGINT, SIGTERM, SIGPIPE) is started again RestartSec later; every start, the first included,
counts against the start limit, a fixed window of StartLimitIntervalSec that opens at the first
start in it; a start beyond StartLimitBurst in the window is refused and the child is given up
(the unit "failed"). Times are wall seconds, as systemd's are, whatever the speed-up.
"""

from __future__ import annotations

import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# systemd's clean signals: a death by one of these is not a failure for Restart=on-failure.
CLEAN_SIGNALS = frozenset({signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGPIPE})
SYSTEMD_DEFAULT_START_LIMIT_INTERVAL_S = 10.0
SYSTEMD_DEFAULT_START_LIMIT_BURST = 5


@dataclass(frozen=True)
class RestartPolicy:
    restart: str = "on-failure"           # on-failure | no
    restart_sec: float = 2.0
    start_limit_interval_s: float = SYSTEMD_DEFAULT_START_LIMIT_INTERVAL_S
    start_limit_burst: int = SYSTEMD_DEFAULT_START_LIMIT_BURST
    unit: str | None = None               # the systemd unit it comes from

    def wants_restart(self, returncode: int) -> bool:
        """Restart=on-failure: a non-zero exit or an unclean signal (returncode as Popen's:
        negative = killed by that signal)."""
        if self.restart != "on-failure":
            return False
        if returncode < 0:
            return -returncode not in CLEAN_SIGNALS
        return returncode != 0


POLICIES: dict[str, RestartPolicy] = {
    "onboard": RestartPolicy("on-failure", 2.0, 120.0, 5, "sunpatrol-onboard@.service"),
    "vehicle": RestartPolicy("on-failure", 2.0, unit="sunpatrol-vehicle@.service"),
    "targets": RestartPolicy("on-failure", 2.0, unit="sunpatrol-targets.service"),
    "recorder": RestartPolicy("on-failure", 2.0, unit=None),
}


@dataclass
class StartLimit:
    """systemd's start rate limit (src/basic/ratelimit.c): a window opens at the first start
    after the previous window ended; at most `burst` starts in it."""

    interval_s: float
    burst: int
    window_begin: float = -math.inf
    starts: int = 0

    def allow(self, now_wall_s: float) -> bool:
        if now_wall_s - self.window_begin > self.interval_s:
            self.window_begin, self.starts = now_wall_s, 0
        if self.starts < self.burst:
            self.starts += 1
            return True
        return False


# ------------------------------------------------------------------ chaos

CHAOS_KINDS = ("kill", "stop")
CHAOS_ROLES = ("onboard", "vehicle", "targets", "recorder")
DEFAULT_CHAOS_RATE_PER_100_S = 1.0       # faults per 100 sim s: 5 in reference-2uav's 500 s
CHAOS_STOP_WALL_S = (1.0, 6.0)           # SIGSTOP .. SIGCONT, wall seconds (below the onboard
                                          # unit's WatchdogSec=10s, which sim does not emulate)
# No fault in the first and last stretch of the mission: the start-up is not the mission, and
# a fault in the last seconds leaves nothing to see of the recovery.
CHAOS_MARGIN_FRACTION = 0.1


@dataclass(frozen=True)
class ChaosAction:
    t_sim_s: float
    target: str                 # child name (onboard-0, vehicle-1, targets, recorder)
    kind: str                   # kill (SIGKILL) | stop (SIGSTOP, SIGCONT after pause_wall_s)
    pause_wall_s: float = 0.0

    def describe(self) -> str:
        if self.kind == "stop":
            return f"t={self.t_sim_s:6.1f} s  SIGSTOP {self.target} for {self.pause_wall_s:.1f} s wall"
        return f"t={self.t_sim_s:6.1f} s  SIGKILL {self.target}"


def chaos_schedule(seed: int, names_by_role: dict[str, list[str]], duration_s: float, *,
                   rate_per_100_s: float = DEFAULT_CHAOS_RATE_PER_100_S,
                   kinds: tuple[str, ...] = CHAOS_KINDS,
                   roles: tuple[str, ...] = CHAOS_ROLES) -> list[ChaosAction]:
    """The faults of a run, fixed before launch from np.random.default_rng(seed): the count is
    round(rate x T / 100) (a fixed count, so a seed always gives a handful, not zero), times
    uniform in the middle of the mission, target a role then a child of it (so the one
    recorder is hit as often as all services together), kind uniform over `kinds`."""
    rng = np.random.default_rng(seed)
    count = int(round(rate_per_100_s * duration_s / 100.0))
    pool = [r for r in roles if names_by_role.get(r)]
    if count <= 0 or not pool or not kinds:
        return []
    lo, hi = CHAOS_MARGIN_FRACTION * duration_s, (1.0 - CHAOS_MARGIN_FRACTION) * duration_s
    times = np.sort(rng.uniform(lo, hi, count))
    out = []
    for t in times:
        role = pool[int(rng.integers(len(pool)))]
        names = names_by_role[role]
        name = names[int(rng.integers(len(names)))]
        kind = kinds[int(rng.integers(len(kinds)))]
        pause = float(rng.uniform(*CHAOS_STOP_WALL_S)) if kind == "stop" else 0.0
        out.append(ChaosAction(round(float(t), 1), name, kind, round(pause, 2)))
    return out


# ------------------------------------------------------------------ what happened

@dataclass
class Fault:
    """One death or stop of a child, and what supervision did about it."""

    child: str
    role: str
    cause: str                          # chaos-kill | chaos-stop | crash
    t_sim_s: float                      # when it died / was stopped
    status: str = ""                    # "killed by SIGKILL", "exit code 3", "stopped"
    restart: int | None = None          # the restart count after this fault (None: not restarted)
    back_sim_s: float | None = None     # restarted (or SIGCONT) at
    down_wall_s: float | None = None
    ready_sim_s: float | None = None    # onboard: READY=1 from the new process
    gave_up: bool = False
    detail: str = ""
    stopped_wall_s: float | None = None  # chaos-stop: when SIGSTOP was sent (wall)

    @property
    def down_sim_s(self) -> float | None:
        return None if self.back_sim_s is None else round(self.back_sim_s - self.t_sim_s, 2)

    def as_dict(self) -> dict:
        return {"child": self.child, "role": self.role, "cause": self.cause,
                "t_sim_s": round(self.t_sim_s, 2), "status": self.status,
                "back_sim_s": None if self.back_sim_s is None else round(self.back_sim_s, 2),
                "down_sim_s": self.down_sim_s,
                "down_wall_s": None if self.down_wall_s is None else round(self.down_wall_s, 2),
                "ready_sim_s": None if self.ready_sim_s is None else round(self.ready_sim_s, 2),
                "restart": self.restart, "gave_up": self.gave_up, "detail": self.detail}


@dataclass
class SupervisionLog:
    faults: list[Fault] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)
    gave_up: list[str] = field(default_factory=list)


# ------------------------------------------------------------------ the supervisor

class Supervisor:
    """Restarts the launcher's crashed children by their role's RestartPolicy and runs the
    chaos schedule. Called from the launcher's loop only (one thread): `handle_crash` for each
    child that ended before its time, `tick` every pass."""

    def __init__(self, launcher, chaos: list[ChaosAction] | None = None) -> None:
        self.launcher = launcher
        self.chaos = list(chaos or [])
        self._chaos_next = 0
        self.log = SupervisionLog()
        self.limits: dict[str, StartLimit] = {}
        self._due: dict[str, tuple[float, Fault]] = {}       # name -> (wall time, its fault)
        self._continue: list[tuple[float, object, Fault]] = []   # (wall time, child, fault)
        self._awaiting_ready: dict[str, Fault] = {}
        self.events: list[tuple[float, int, str, str]] = []     # (t sim, uav or -1, kind, detail)
        self.failures: list[str] = []      # crashes not caused by --chaos, give-ups
        self.log_path = launcher.out / "logs" / "launcher.log"

    def policy(self, role: str) -> RestartPolicy:
        return (self.launcher.config.restart_policies or POLICIES)[role]

    def started(self, now_wall_s: float) -> None:
        """Every child's first start counts against its start limit, as in systemd."""
        for child in self.launcher.children:
            policy = self.policy(child.role)
            limit = StartLimit(policy.start_limit_interval_s, policy.start_limit_burst)
            limit.allow(now_wall_s)
            self.limits[child.name] = limit
            self.log.restarts[child.name] = 0

    # ---------------------------------------------------------------- log
    def _event(self, child, kind: str, detail: str) -> None:
        t = self.launcher.sim_now_s()
        uav = child.uav_id if child.uav_id is not None else -1
        self.events.append((t, uav, kind, f"{child.name}: {detail}"))
        line = (f"t_sim_s={t:.2f} wall_unix_s={time.time():.3f} event={kind} "
                f"child={child.name} {detail}\n")
        try:
            with open(self.log_path, "a", encoding="utf-8") as fh:
                fh.write(line)
        except OSError:
            pass    # the log is for reading afterwards; the run's events keep the record

    # ---------------------------------------------------------------- crashes
    def handle_crash(self, child) -> bool:
        """A child ended before its time. True when supervision took it over (a restart is
        scheduled, or the mission is over for it); False for an end its unit would not restart
        (exit 0, a clean signal) or the recorder given up: the launcher fails the run."""
        rc = child.returncode
        policy = self.policy(child.role)
        status = f"killed by {_signal_name(-rc)}" if rc < 0 else f"exit code {rc}"
        planned = child.chaos_kill and rc == -signal.SIGKILL
        t = child.ended_sim_s if child.ended_sim_s is not None else self.launcher.sim_now_s()
        if not policy.wants_restart(rc):
            return False
        fault = Fault(child.name, child.role, "chaos-kill" if planned else "crash", t, status)
        self.log.faults.append(fault)
        self._event(child, "killed" if planned else "crashed", f"status={status.replace(' ', '_')}")
        if not planned:
            self.failures.append(f"{child.name} {status} at t={t:.1f} s (restarted: see "
                                 f"{child.log_path})")
        T = self.launcher.config.scenario.duration_s
        if child.role != "recorder" and t >= T - 1.0:
            fault.detail = "not restarted: its mission is over"
            return True
        self._due[child.name] = (time.time() + policy.restart_sec, fault)
        return True

    def on_ready(self, name: str) -> None:
        fault = self._awaiting_ready.pop(name, None)
        if fault is not None:
            fault.ready_sim_s = self.launcher.sim_now_s()

    # ---------------------------------------------------------------- each pass
    def tick(self) -> bool:
        """Due restarts, due SIGCONTs, due chaos actions. True when the recorder restarted."""
        now = time.time()
        recorder_restarted = False
        for name, (due, fault) in list(self._due.items()):
            if now >= due:
                del self._due[name]
                recorder_restarted |= self._restart(self._child(name), fault, now)
        for item in [c for c in self._continue if now >= c[0]]:
            self._continue.remove(item)
            _, child, fault = item
            self._sigcont(child, fault)
        sim = self.launcher.sim_now_s()
        while self._chaos_next < len(self.chaos) and sim >= self.chaos[self._chaos_next].t_sim_s:
            self._act(self.chaos[self._chaos_next])
            self._chaos_next += 1
        return recorder_restarted

    def _child(self, name: str):
        return next(c for c in self.launcher.children if c.name == name)

    def _restart(self, child, fault: Fault, now: float) -> bool:
        if not self.limits[child.name].allow(now):
            policy = self.policy(child.role)
            fault.gave_up = True
            self.log.gave_up.append(child.name)
            self._event(child, "gave_up", f"start_limit={policy.start_limit_burst}"
                        f"_in_{policy.start_limit_interval_s:g}s restarts={child.restarts}")
            self.failures.append(
                f"{child.name} gave up after {child.restarts} restarts (start limit "
                f"{policy.start_limit_burst} in {policy.start_limit_interval_s:g} s, as "
                f"{policy.unit or 'the SITL units'})")
            if child.role == "recorder":
                from fleet.launcher import LaunchFailed
                raise LaunchFailed(self.failures[-1] + ": nothing records the run any more")
            return False
        argv = self.restart_argv(child)
        self.launcher.respawn(child, argv)
        self.log.restarts[child.name] = child.restarts
        fault.restart = child.restarts
        fault.back_sim_s = self.launcher.sim_now_s()
        fault.down_wall_s = now - fault_wall(fault, self.launcher)
        if child.role == "onboard":
            self._awaiting_ready[child.name] = fault
        self._event(child, "restarted", f"restart={child.restarts} after={fault.status.replace(' ', '_')}"
                    f" down_sim_s={fault.down_sim_s:.1f} pid={child.pid}")
        return child.role == "recorder"

    def restart_argv(self, child) -> list[str]:
        argv = list(child.argv)
        if child.role == "recorder" and "--resume" not in argv:
            # Keep the rows already on disk and go on after them (fleet/recorder_resume.py).
            argv.append("--resume")
        if child.role == "vehicle":
            argv = self._vehicle_argv(child, argv)
        return argv

    def _vehicle_argv(self, child, argv: list[str]) -> list[str]:
        """A restarted emulator boots as ArduPilot SITL does: landed, disarmed, at home (its
        scenario start), its physics state lost. The battery is the one thing carried over
        (from the last recorded track row), so that a crash does not hand out a charged pack."""
        import dataclasses

        import yaml

        from autonomy.scenario_load import scenario_to_dict

        launcher = self.launcher
        scenario = launcher.config.scenario
        energy = last_recorded_energy_j(launcher.out, child.uav_id)
        sitl = launcher.out / "sitl"
        n = child.restarts + 1
        if energy is not None:
            uavs = tuple(dataclasses.replace(u, initial_energy_j=min(energy, u.battery_capacity_j))
                         if u.id == child.uav_id else u for u in scenario.uavs)
            path = sitl / f"scenario-vehicle-{child.uav_id}.restart-{n}.yaml"
            path.write_text(yaml.safe_dump(scenario_to_dict(dataclasses.replace(
                scenario, uavs=uavs)), sort_keys=False), encoding="utf-8")
            argv[argv.index("--scenario") + 1] = str(path)
        if "--tlog" in argv:
            # The emulator opens its tlog for writing: a new file per restart keeps the old one.
            k = argv.index("--tlog") + 1
            base = Path(argv[k]).name.split(".")[0]
            argv[k] = str(Path(argv[k]).with_name(f"{base}.restart-{n}.tlog"))
        return argv

    # ---------------------------------------------------------------- chaos
    def _act(self, action: ChaosAction) -> None:
        child = next((c for c in self.launcher.children if c.name == action.target), None)
        if child is None:
            return
        if child.returncode is not None or child.stopped:
            # Down (waiting for its restart) or already stopped: the fault would hit nothing.
            self._event(child, "chaos_skipped", f"{action.kind} at t={action.t_sim_s:.1f} "
                        f"(not running)")
            return
        if action.kind == "kill":
            child.chaos_kill = True
            _signal(child.pid, signal.SIGKILL, group=False)
            return      # reaped and restarted like any crash; handle_crash sees chaos_kill
        child.stopped = True
        _signal(child.pid, signal.SIGSTOP, group=True)
        fault = Fault(child.name, child.role, "chaos-stop", self.launcher.sim_now_s(), "stopped",
                      detail=f"SIGCONT after {action.pause_wall_s:.1f} s wall")
        fault.stopped_wall_s = time.time()
        self.log.faults.append(fault)
        self._event(child, "stopped", f"pause_wall_s={action.pause_wall_s:.2f}")
        self._continue.append((time.time() + action.pause_wall_s, child, fault))

    def _sigcont(self, child, fault: Fault) -> None:
        if child.stopped:
            _signal(child.pid, signal.SIGCONT, group=True)
            child.stopped = False
            fault.back_sim_s = self.launcher.sim_now_s()
            fault.down_wall_s = time.time() - fault.stopped_wall_s
            self._event(child, "continued", f"down_sim_s={fault.down_sim_s:.1f}")

    def continue_stopped(self) -> None:
        for _, child, fault in list(self._continue):
            self._sigcont(child, fault)
        self._continue.clear()

    # ---------------------------------------------------------------- report
    def report(self) -> dict:
        chaos = None
        if self.launcher.config.chaos_seed is not None:
            c = self.launcher.config
            chaos = {"seed": c.chaos_seed, "rate_per_100_s": c.chaos_rate_per_100_s,
                     "kinds": list(c.chaos_kinds), "roles": list(c.chaos_roles),
                     "schedule": [{"t_sim_s": a.t_sim_s, "child": a.target, "kind": a.kind,
                                   "pause_wall_s": a.pause_wall_s} for a in self.chaos]}
        return {"chaos": chaos,
                "policies": {role: {"restart": p.restart, "restart_sec": p.restart_sec,
                                    "start_limit_interval_s": p.start_limit_interval_s,
                                    "start_limit_burst": p.start_limit_burst, "unit": p.unit}
                             for role, p in (self.launcher.config.restart_policies
                                             or POLICIES).items()},
                "faults": [f.as_dict() for f in self.log.faults],
                "restarts": dict(self.log.restarts),
                "gave_up": list(self.log.gave_up),
                "unplanned": list(self.failures)}


def fault_wall(fault: Fault, launcher) -> float:
    """Wall time of a fault's death, from its sim time (the launcher's clock)."""
    return launcher.epoch_unix_s + fault.t_sim_s / launcher.config.speedup


def last_recorded_energy_j(out_dir: Path, uav_id: int | None) -> float | None:
    """energy_j of the last whole row of tracks/uav-<id>.csv (None: no row yet)."""
    path = Path(out_dir) / "tracks" / f"uav-{uav_id}.csv"
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            tail = fh.read().decode("utf-8", "replace")
    except OSError:
        return None
    lines = tail.split("\n")[:-1]        # the part after the last newline may be torn
    for line in reversed(lines):
        cells = line.split(",")
        if len(cells) == 10:
            try:
                return float(cells[7])
            except ValueError:
                return None      # the header: no row yet
    return None


def _signal(pid: int, sig: int, *, group: bool) -> None:
    try:
        (os.killpg if group else os.kill)(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"
