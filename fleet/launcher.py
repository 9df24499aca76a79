"""The SITL fleet launcher behind `sunpatrol sim`: every process of a run, on one clock.

Processes (each in its own process group, output to `DIR/logs/<name>.log`):

    recorder      sunpatrol record    zenoh hub (listens on a free port) + GCS UDP port
    targets       sunpatrol targets   zenoh peer -> hub
    vehicle-<id>  sunpatrol vehicle   MAVLink udpin:<free port>, GCS udpout -> recorder
    onboard-<id>  sunpatrol onboard   MAVLink udpout -> its vehicle, zenoh peer -> hub

All get the same epoch (a Unix time a few seconds ahead, so that they are all up when sim time
0 comes) and speed-up, so their SimClocks agree without talking. Ports come from the kernel
(bind to port 0); zenoh peers find each other through the hub's endpoint and gossip.

The run ends when the recorder has written report.json (it stops by itself at T); the
vehicles and the target emulator stop at T too (--duration); the onboard services are then
sent SIGTERM. A child that crashes is restarted as its systemd unit would restart it
(fleet/supervisor.py) and the run goes on; at the end, a crash that --chaos did not cause or a
child given up on fails the run with a one-line reason (its report kept), as does a process
that ends before its time without a crash (exit 0, a clean signal: at once), a recorder that
does not finish, or a broken safety rule in the report. SIGINT/SIGTERM to
the launcher stops every child: SIGTERM to its process group, SIGKILL after a grace period,
recorder last so that it closes a valid partial run directory.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import yaml

from autonomy.errors import UserError
from autonomy.rundir import REPORT_FILE, SCENARIO_FILE, prepare_run_dir, write_json_atomic
from autonomy.scenario import Scenario
from autonomy.scenario_load import scenario_to_dict
from fleet.progress import FleetProgress, result_table
from fleet.faults_report import append_supervision_events, committed_vs_reported
from fleet.supervisor import Supervisor, chaos_schedule

SIGNING_KEY_FILE = "mavlink.key"   # in SITL_DIR, with --signing
SITL_DIR = "sitl"          # generated configs of the run (scenario, zenoh, onboard)
LOGS_DIR = "logs"
TLOGS_DIR = "tlogs"
STOP_GRACE_WALL_S = 5.0    # SIGTERM -> SIGKILL
# Telemetry every row of the recorder needs, at its 4 Hz row rate (sim time). The onboard
# service may ask for more (SET_MESSAGE_INTERVAL); it cannot ask for less than it needs.
RECORDER_RATES = ("LOCAL_POSITION_NED=4", "ATTITUDE=4", "BATTERY_STATUS=4",
                  "NAMED_VALUE_FLOAT=4", "SYSTEM_TIME=1")
# Wall seconds a process needs to import and open its links on a loaded 2-core machine.
START_DELAY_BASE_S = 2.0
START_DELAY_PER_PROCESS_S = 0.45
# After T (wall seconds): time for the recorder to write its last rows, report and plots.
FINISH_TIMEOUT_WALL_S = 60.0
EXIT_FAILED, EXIT_INTERRUPTED = 1, 130


@dataclass(frozen=True)
class LaunchConfig:
    scenario: Scenario                  # as run (seed resolved)
    scenario_file: str                  # what the user named ("<embedded reference>" if none)
    out_dir: Path
    zenoh_config_file: Path             # base peer configuration (endpoints are replaced)
    speedup: float = 20.0
    tlog: bool = False
    plots: bool = True
    vehicle_dt_s: float = 0.1           # the emulators' physics tick (their default, which the
                                        # onboard control loop is tuned against)
    record_dt_s: float = 0.25           # the run directory's row period (= simulate's default)
    # Target states per sim second. Each carries the path over the planner horizon, so the
    # services and the recorder need no more than this; every service decodes every state
    # (50 targets at 2 Hz: 500 decodes per wall second each at x5), and 1 Hz stays well inside
    # the bus's 10 s max age.
    target_rate_hz: float = 1.0
    start_delay_s: float | None = None  # None: from the number of processes
    fleet: str = "sitl"
    onboard_command: tuple[str, ...] | None = None   # None: `sunpatrol onboard`
    onboard_settings: dict = field(default_factory=dict)  # merged into each onboard.yaml
    signing: bool = False               # MAVLink 2 signing on every vehicle <-> service link
    chaos_seed: int | None = None       # --chaos SEED: faults from this seed's schedule
    chaos_rate_per_100_s: float = 1.0   # faults per 100 sim s
    chaos_kinds: tuple[str, ...] = ("kill", "stop")
    chaos_roles: tuple[str, ...] = ("onboard", "vehicle", "targets", "recorder")
    # role -> fleet.supervisor.RestartPolicy; None: the systemd units' (tests shorten them)
    restart_policies: dict | None = None
    progress_stream: TextIO | None = None
    show_progress: bool = True


@dataclass
class Child:
    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    role: str                           # recorder | targets | vehicle | onboard
    returncode: int | None = None
    cpu_s: float = 0.0
    max_rss_kb: int = 0
    signalled: bool = False             # we asked it to stop
    ended_wall_s: float | None = None
    ended_sim_s: float | None = None    # sim time at which it ended
    uav_id: int | None = None
    restarts: int = 0
    chaos_kill: bool = False            # the launcher's --chaos sent this process SIGKILL
    stopped: bool = False               # SIGSTOPped by --chaos, SIGCONT not sent yet
    env: dict | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid


class LaunchFailed(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port the kernel just handed out on 127.0.0.1 (released at once for the child to
    bind; the kernel does not hand it out again soon)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prepare_out_dir(out_dir: Path) -> None:
    """The run-directory rule of autonomy.rundir (empty, or an earlier run directory), applied
    before anything is written; the stale logs of an earlier run go too."""
    prepare_run_dir(out_dir, (f"{LOGS_DIR}/*.log", f"{TLOGS_DIR}/*.tlog"))


def load_peer_config(base: Path):
    """The base zenoh configuration, which must be peer mode: the run's processes find each
    other through the recorder's listener."""
    import zenoh

    try:
        config = zenoh.Config.from_file(str(base))
    except zenoh.ZError as exc:
        raise UserError(f"{base}: not a valid zenoh configuration: {exc}") from None
    mode = json.loads(config.get_json("mode"))
    if mode != "peer":
        raise UserError(f"{base}: zenoh mode {mode!r}: `sunpatrol sim` needs a peer-mode "
                        f"configuration (e.g. deploy/zenoh/sitl-peer.json5)")
    return config


def write_zenoh_config(base: Path, path: Path, listen: list[str], connect: list[str]) -> Path:
    import zenoh

    config = load_peer_config(base)
    try:
        config.insert_json5("listen/endpoints", json.dumps(listen))
        config.insert_json5("connect/endpoints", json.dumps(connect))
    except zenoh.ZError as exc:
        raise UserError(f"{base}: not a valid zenoh configuration: {exc}") from None
    path.write_text(str(config) + "\n", encoding="utf-8")
    return path


class NotifyListener:
    """The sd_notify socket the children report readiness and status to (like systemd's):
    datagrams tagged with the sender's pid (SO_PASSCRED)."""

    def __init__(self) -> None:
        self._dir = tempfile.mkdtemp(prefix="sunpatrol-sim-")
        self.path = os.path.join(self._dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(self.path)
        self.sock.setblocking(False)

    def receive(self) -> list[tuple[int | None, dict[str, str]]]:
        out = []
        ucred = struct.calcsize("3i")
        while True:
            try:
                data, ancdata, _flags, _addr = self.sock.recvmsg(65536, socket.CMSG_SPACE(ucred))
            except (BlockingIOError, InterruptedError):
                return out
            pid = None
            for level, kind, cdata in ancdata:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = struct.unpack("3i", cdata[:ucred])[0]
            fields = {}
            for line in data.decode("utf-8", "replace").splitlines():
                key, sep, value = line.partition("=")
                if sep:
                    fields[key] = value
            out.append((pid, fields))

    def close(self) -> None:
        self.sock.close()
        try:
            os.unlink(self.path)
            os.rmdir(self._dir)
        except OSError:
            pass


class Launcher:
    def __init__(self, config: LaunchConfig):
        self.config = config
        self.children: list[Child] = []
        self.stop_requested: int | None = None
        self.epoch_unix_s = 0.0
        self.status: dict = {}
        self.recorder_ready = False
        self.out = config.out_dir
        self._notify: NotifyListener | None = None
        self.timeline: dict[str, float] = {"launch": time.time()}
        self.ports: dict = {}
        self.onboard_ready: set[str] = set()   # services that sent READY=1 (sd_notify)
        self.supervisor = Supervisor(self, self.chaos_plan())

    def chaos_plan(self) -> list:
        c = self.config
        if c.chaos_seed is None:
            return []
        ids = [u.id for u in c.scenario.uavs]
        names = {"onboard": [f"onboard-{i}" for i in ids], "vehicle": [f"vehicle-{i}" for i in ids],
                 "targets": ["targets"], "recorder": ["recorder"]}
        return chaos_schedule(c.chaos_seed, names, c.scenario.duration_s,
                              rate_per_100_s=c.chaos_rate_per_100_s, kinds=c.chaos_kinds,
                              roles=c.chaos_roles)

    # ------------------------------------------------------------ setup

    @property
    def n_processes(self) -> int:
        return 2 + 2 * len(self.config.scenario.uavs)

    def sim_now_s(self) -> float:
        return (time.time() - self.epoch_unix_s) * self.config.speedup

    def _prepare(self) -> dict:
        c = self.config
        load_peer_config(c.zenoh_config_file)      # before anything is written
        prepare_out_dir(self.out)
        # scenario.json first: from now on the directory is a run directory (autonomy.rundir).
        write_json_atomic(self.out / SCENARIO_FILE, scenario_to_dict(c.scenario))
        sitl, logs = self.out / SITL_DIR, self.out / LOGS_DIR
        sitl.mkdir(exist_ok=True)
        logs.mkdir(exist_ok=True)
        if c.tlog:
            (self.out / TLOGS_DIR).mkdir(exist_ok=True)
        scenario_yaml = sitl / "scenario.yaml"
        scenario_yaml.write_text(yaml.safe_dump(scenario_to_dict(c.scenario), sort_keys=False),
                                 encoding="utf-8")
        hub_port = free_port()
        hub = f"tcp/127.0.0.1:{hub_port}"
        hub_cfg = write_zenoh_config(c.zenoh_config_file, sitl / "zenoh-hub.json5", [hub], [])
        peer_cfg = write_zenoh_config(c.zenoh_config_file, sitl / "zenoh-peer.json5",
                                      ["tcp/127.0.0.1:0"], [hub])
        key = None
        if c.signing:
            from autonomy.mavlink_signing import create_key
            key = create_key(sitl / SIGNING_KEY_FILE, overwrite=True).path.resolve()
        return {"scenario": scenario_yaml, "hub_cfg": hub_cfg, "peer_cfg": peer_cfg,
                "hub_port": hub_port, "gcs_port": free_port(socket.SOCK_DGRAM),
                "signing_key": key}

    def _spawn(self, name: str, role: str, argv: list[str], env_extra: dict | None = None,
               uav_id: int | None = None) -> Child:
        log_path = self.out / LOGS_DIR / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env_extra or {})}
        popen = _popen(name, argv, env, log_path, append=False)
        child = Child(name, argv, popen, log_path, role, uav_id=uav_id, env=env)
        self.children.append(child)
        return child

    def respawn(self, child: Child, argv: list[str]) -> None:
        """The same child again (a restart): a new process, its log appended to, not replaced
        (the crashed process's last lines are what tells why it crashed)."""
        child.popen = _popen(child.name, argv, child.env or dict(os.environ), child.log_path,
                             append=True)
        child.argv = argv
        child.returncode = None
        child.signalled = child.chaos_kill = child.stopped = False
        child.ended_wall_s = child.ended_sim_s = None
        child.restarts += 1

    def _onboard_yaml(self, files: dict, uav_id: int) -> Path:
        c = self.config
        doc = {
            "scenario": "scenario.yaml",
            "zenoh": {"config": files["peer_cfg"].name, "fleet": c.fleet},
            "state_dir": str((self.out / SITL_DIR / f"state-{uav_id}").resolve()),
            # One directory for the fleet: the first service builds each planning grid, the
            # others map its file (autonomy.onboard.grid_cache).
            "grid_cache_dir": str((self.out / SITL_DIR / "grid-cache").resolve()),
            "seed": c.scenario.seed,
        }
        if files["signing_key"] is not None:
            doc["mavlink"] = {"signing_key_file": str(files["signing_key"])}
        for key, value in c.onboard_settings.items():
            if isinstance(value, dict) and isinstance(doc.get(key), dict):
                doc[key] = {**doc[key], **value}
            else:
                doc[key] = value
        path = self.out / SITL_DIR / f"onboard-{uav_id}.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
        return path

    def _start_all(self, files: dict) -> None:
        c = self.config
        py = [sys.executable, "-m", "fleet.cli"]
        delay = c.start_delay_s if c.start_delay_s is not None else (
            START_DELAY_BASE_S + START_DELAY_PER_PROCESS_S * self.n_processes)
        self.epoch_unix_s = time.time() + delay
        clock = ["--epoch", repr(self.epoch_unix_s), "--speedup", repr(c.speedup)]
        T = repr(c.scenario.duration_s)
        self._notify = NotifyListener()
        record = [*py, "record", "--scenario", str(files["scenario"]), "--out", str(self.out),
                  "--gcs", f"udpin:127.0.0.1:{files['gcs_port']}",
                  "--zenoh-config", str(files["hub_cfg"]), "--fleet", c.fleet,
                  "--seed", str(c.scenario.seed), "--dt", repr(c.record_dt_s), *clock]
        if not c.plots:
            record.append("--no-plots")
        self._spawn("recorder", "recorder", record, {"NOTIFY_SOCKET": self._notify.path})
        self._spawn("targets", "targets", [
            *py, "targets", "--scenario", str(files["scenario"]),
            "--zenoh-config", str(files["peer_cfg"]), "--fleet", c.fleet, *clock,
            "--rate", repr(c.target_rate_hz), "--duration", T])
        onboard = list(c.onboard_command) if c.onboard_command else [*py, "onboard"]
        self.ports = {"zenoh_hub": files["hub_port"], "gcs_udp": files["gcs_port"],
                      "vehicle_udp": {}}
        for uav in c.scenario.uavs:
            port = free_port(socket.SOCK_DGRAM)
            self.ports["vehicle_udp"][str(uav.id)] = port
            vehicle = [*py, "vehicle", "--id", str(uav.id), "--scenario", str(files["scenario"]),
                       "--mavlink", f"udpin:127.0.0.1:{port}",
                       "--gcs", f"udpout:127.0.0.1:{files['gcs_port']}",
                       "--dt", repr(c.vehicle_dt_s), "--duration", T, *clock]
            for rate in RECORDER_RATES:
                vehicle += ["--rate", rate]
            if c.tlog:
                vehicle += ["--tlog", str(self.out / TLOGS_DIR / f"uav-{uav.id}.tlog")]
            if files["signing_key"] is not None:
                # One timestamp file per vehicle: they share the key, not the file.
                vehicle += ["--signing-key", str(files["signing_key"]), "--signing-timestamp",
                            str(self.out / SITL_DIR / f"vehicle-{uav.id}.signing-timestamp")]
            self._spawn(f"vehicle-{uav.id}", "vehicle", vehicle, uav_id=uav.id)
            self._spawn(f"onboard-{uav.id}", "onboard", [
                *onboard, "--config", str(self._onboard_yaml(files, uav.id)),
                "--uav-id", str(uav.id), "--mavlink", f"udpout:127.0.0.1:{port}", *clock],
                {"NOTIFY_SOCKET": self._notify.path}, uav_id=uav.id)
        # What ran where, for whoever debugs or attaches a ground station to this run.
        write_json_atomic(self.out / SITL_DIR / "run.json", {
            "epoch_unix_s": self.epoch_unix_s, "speedup": c.speedup, "fleet": c.fleet,
            "ports": self.ports,
            "processes": [{"name": ch.name, "pid": ch.pid, "argv": ch.argv}
                          for ch in self.children]})

    # ------------------------------------------------------------ supervision

    def _reap(self) -> list[Child]:
        """Children that ended since the last call (their CPU time from wait4)."""
        ended = []
        for child in self.children:
            if child.returncode is not None:
                continue
            try:
                pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            except ChildProcessError:
                pid, status, usage = child.pid, 0, None
            if pid == 0:
                continue
            child.returncode = os.waitstatus_to_exitcode(status)
            child.popen.returncode = child.returncode
            child.ended_wall_s = time.time()
            child.ended_sim_s = self.sim_now_s()
            if usage is not None:
                # Summed over a restarted child's processes; the peak is the largest of them.
                child.cpu_s += usage.ru_utime + usage.ru_stime
                child.max_rss_kb = max(child.max_rss_kb, usage.ru_maxrss)
            ended.append(child)
        return ended

    def _check(self, ended: list[Child]) -> None:
        T = self.config.scenario.duration_s
        for child in ended:
            rc = child.returncode
            if child.signalled and rc in (0, -signal.SIGTERM, 128 + signal.SIGTERM):
                continue
            t = self.sim_now_s()
            finished_in_time = child.role in ("vehicle", "targets") and t >= T - 1.0
            if child.role == "recorder" and rc == 0 and (self.out / REPORT_FILE).exists():
                continue
            # An onboard service may end its own mission early and cleanly (exit 0: e.g. it
            # yields to an operator's or failsafe's mode change); the vehicle flies on under
            # the autopilot and the recording goes on. Emulators and recorder run to T.
            if rc == 0 and (finished_in_time or child.role == "onboard"):
                continue
            # A crash (non-zero exit, unclean signal) is restarted as its systemd unit would
            # be; anything else (exit 0 or SIGTERM before its time) stays a failed run.
            if self.supervisor.handle_crash(child):
                continue
            last = _last_line(child.log_path)
            when = f"at t={t:.1f} s" if t >= 0 else "before the start"
            how = f"was killed by {_signal_name(-rc)}" if rc < 0 else f"exited with code {rc}"
            raise LaunchFailed(f"{child.name} {how} {when}"
                               f"{': ' + last if last else ''} (log: {child.log_path})")

    def _poll_notify(self) -> None:
        if self._notify is None:
            return
        recorder = next((c for c in self.children if c.role == "recorder"), None)
        onboard = {c.pid: c.name for c in self.children if c.role == "onboard"}
        for pid, fields in self._notify.receive():
            if pid in onboard and fields.get("READY") == "1":
                self.onboard_ready.add(onboard[pid])
                self.supervisor.on_ready(onboard[pid])
            if recorder is not None and pid == recorder.pid:
                if fields.get("READY") == "1":
                    self.recorder_ready = True
                if "STATUS" in fields:
                    try:
                        self.status = json.loads(fields["STATUS"])
                    except ValueError:
                        pass    # a status we cannot read only costs a progress update

    def stop_children(self, roles: tuple[str, ...]) -> None:
        targets = [c for c in self.children if c.role in roles and c.returncode is None]
        for child in targets:
            child.signalled = True
            _killpg(child.pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_WALL_S
        while time.monotonic() < deadline and any(c.returncode is None for c in targets):
            self._reap()
            time.sleep(0.02)
        for child in targets:
            if child.returncode is None:
                _killpg(child.pid, signal.SIGKILL)
        while any(c.returncode is None for c in targets):
            self._reap()
            time.sleep(0.01)
        for child in targets:
            _killpg(child.pid, signal.SIGKILL)   # anything its children left behind

    def stop_all(self) -> None:
        # A SIGSTOPped child would not see its SIGTERM until the grace period ran out.
        self.supervisor.continue_stopped()
        # Producers first, the recorder last so that it flushes what they sent.
        self.stop_children(("onboard",))
        self.stop_children(("vehicle", "targets"))
        self.stop_children(("recorder",))

    def orphans(self) -> list[str]:
        """Children whose process group still has a live (not zombie) member; killed."""
        left = []
        groups = _live_process_groups()
        for child in self.children:
            if child.pid in groups:
                left.append(child.name)
                _killpg(child.pid, signal.SIGKILL)
        return left

    def run(self, progress: FleetProgress | None) -> int:
        c = self.config
        T = c.scenario.duration_s
        files = self._prepare()
        self._start_all(files)
        self.supervisor.started(time.time())
        finish_deadline: float | None = None
        recorder = self.children[0]
        while True:
            if self.stop_requested is not None:
                raise KeyboardInterrupt
            self._poll_notify()
            ended = self._reap()
            self._check(ended)
            if self.supervisor.tick() and finish_deadline is not None:
                # The recorder was restarted after T: it gets its time to finish again.
                finish_deadline = time.monotonic() + FINISH_TIMEOUT_WALL_S
            if progress is not None and self.status:
                progress.update({**self.status, "services_ready": len(self.onboard_ready),
                                 "services": len(c.scenario.uavs)})
            if recorder.returncode == 0 and (self.out / REPORT_FILE).exists():
                self.timeline["recorder_done"] = time.time()
                return 0
            now = self.sim_now_s()
            if now >= T and finish_deadline is None:
                self.timeline["mission_end"] = time.time()
                finish_deadline = time.monotonic() + FINISH_TIMEOUT_WALL_S
            if finish_deadline is not None and time.monotonic() > finish_deadline:
                raise LaunchFailed(f"the recorder did not finish within "
                                   f"{FINISH_TIMEOUT_WALL_S:.0f} s after the end of the mission "
                                   f"(log: {recorder.log_path})")
            time.sleep(0.05)

    def close(self) -> None:
        if self._notify is not None:
            self._notify.close()
            self._notify = None

    # ------------------------------------------------------------ after the run

    def wall_timeline(self) -> dict[str, float]:
        """Wall seconds from launch: to sim time 0, to T, to the recorder's end, to all stopped."""
        t0 = self.timeline["launch"]
        out = {"epoch": round(self.epoch_unix_s - t0, 3)}
        for key in ("mission_end", "recorder_done", "stopped"):
            if key in self.timeline:
                out[key] = round(self.timeline[key] - t0, 3)
        return out

    def process_table(self) -> list[dict]:
        rows = []
        for child in self.children:
            rows.append({"name": child.name, "role": child.role, "pid": child.pid,
                         "returncode": child.returncode, "cpu_s": round(child.cpu_s, 3),
                         "sent_ready": (child.name in self.onboard_ready
                                        if child.role == "onboard" else None),
                         "ended_sim_s": None if child.ended_sim_s is None
                         else round(child.ended_sim_s, 2), "stopped_by_launcher": child.signalled,
                         "max_rss_mb": round(child.max_rss_kb / 1024.0, 1),
                         "restarts": child.restarts,
                         "vehicle_max_lag_s": _max_lag(child.log_path)
                         if child.role == "vehicle" else None})
        return rows


_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the launcher dies, even by SIGKILL (Linux
    prctl; children run in their own sessions, so nothing else would tell them)."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass    # not Linux: the children still stop at T by themselves


def _popen(name: str, argv: list[str], env: dict, log_path: Path, *,
           append: bool) -> subprocess.Popen:
    log = open(log_path, "ab" if append else "wb")
    try:
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                preexec_fn=_die_with_parent)
    except OSError as exc:
        raise LaunchFailed(f"cannot start {name}: {exc.strerror}") from exc
    finally:
        log.close()


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _live_process_groups() -> set[int]:
    """Process-group ids with at least one running member. Zombies do not count: a killed
    grandchild waits for whoever adopted it to reap it, which is not ours to do."""
    groups = set()
    try:
        entries = os.listdir("/proc")
    except OSError:
        return groups
    for name in entries:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as fh:
                fields = fh.read().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != b"Z":
            groups.add(int(fields[2]))
    return groups


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:200] if lines else ""


_LAG_RE = re.compile(r"max lag (\d+(?:\.\d+)?) s")


def _max_lag(path: Path) -> float | None:
    try:
        found = _LAG_RE.findall(path.read_text(errors="replace"))
    except OSError:
        return None
    return float(found[-1]) if found else None


def setpoint_gaps(out_dir: Path, scenario: Scenario) -> dict:
    """From the vehicles' .tlogs: gaps between setpoints the vehicles received while the
    mission ran (sim seconds), p99 and max per UAV."""
    import numpy as np

    from fleet.mavlink_gcs import setpoint_times_from_tlog

    per_uav = {}
    for uav in scenario.uavs:
        path = out_dir / TLOGS_DIR / f"uav-{uav.id}.tlog"
        if not path.exists():
            continue
        times = np.array(setpoint_times_from_tlog(path))
        gaps = np.diff(times) if len(times) > 1 else np.zeros(0)
        per_uav[str(uav.id)] = {
            "setpoints": int(len(times)),
            "gap_p50_s": float(np.percentile(gaps, 50)) if len(gaps) else None,
            "gap_p99_s": float(np.percentile(gaps, 99)) if len(gaps) else None,
            "gap_max_s": float(gaps.max()) if len(gaps) else None,
        }
    return per_uav


def main(config: LaunchConfig) -> int:
    stream = config.progress_stream if config.progress_stream is not None else sys.stderr
    launcher = Launcher(config)
    progress = FleetProgress(config.scenario, stream) if config.show_progress else None

    def on_signal(signum, _frame) -> None:
        launcher.stop_requested = signum

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if launcher.supervisor.chaos:
        # Printed before anything runs: the seed alone reproduces it.
        print(f"chaos (seed {config.chaos_seed}): {len(launcher.supervisor.chaos)} faults",
              file=stream, flush=True)
        for action in launcher.supervisor.chaos:
            print(f"  {action.describe()}", file=stream, flush=True)
    began = time.monotonic()
    reason: str | None = None
    code = 0
    try:
        try:
            launcher.run(progress)
        except LaunchFailed as exc:
            reason, code = exc.reason, EXIT_FAILED
        except KeyboardInterrupt:
            reason, code = "interrupted", EXIT_INTERRUPTED
        finally:
            launcher.stop_all()
            launcher.timeline["stopped"] = time.time()
            if progress is not None:
                progress.close()
        left = launcher.orphans()
        if left and reason is None:
            reason, code = f"processes left behind and killed: {', '.join(left)}", EXIT_FAILED
    finally:
        launcher.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    wall_s = time.monotonic() - began
    report_path = config.out_dir / REPORT_FILE
    processes = launcher.process_table()
    report = None
    if report_path.exists():
        report = json.loads(report_path.read_text())
        sitl = report.setdefault("sitl", {})
        sitl["processes"] = processes
        sitl["speedup"] = config.speedup
        sitl["launcher_wall_s"] = wall_s
        sitl["wall_timeline_s"] = launcher.wall_timeline()
        sitl["scenario_file"] = config.scenario_file
        if config.tlog:
            sitl["setpoint_gaps"] = setpoint_gaps(config.out_dir, config.scenario)
        supervision = launcher.supervisor.report()
        supervision["visits"] = committed_vs_reported(config.out_dir, config.scenario, report)
        report["supervision"] = supervision
        append_supervision_events(config.out_dir, launcher.supervisor.events)
        write_json_atomic(report_path, report)
        if reason is None and sitl.get("safety"):
            reason, code = "safety rule broken: " + "; ".join(sitl["safety"]), EXIT_FAILED
    if reason is None and launcher.supervisor.failures:
        # Restarted, the run went on and its report is kept; but a crash nobody asked for is
        # still a failure to look at, and so is a child given up on.
        reason, code = launcher.supervisor.failures[0], EXIT_FAILED
    print(result_table(config.scenario, report, processes, wall_s), file=sys.stdout)
    print(f"run directory: {config.out_dir}", file=sys.stdout, flush=True)
    if reason is not None:
        print(f"sunpatrol sim: {reason}", file=sys.stderr, flush=True)
    return code
