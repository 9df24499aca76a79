"""Helpers for the onboard-service tests: real processes (`sunpatrol vehicle`, `targets`,
`onboard`) on free loopback ports, their stderr as parsed logfmt events, and the emulator's
.tlog read back with pymavlink."""

from __future__ import annotations

import os
import queue
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import yaml
from pymavlink import mavutil

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "config" / "scenarios" / "reference-2uav.yaml"
ZENOH = REPO / "config" / "zenoh" / "sitl-peer.json5"
SUNPATROL = [sys.executable, "-m", "fleet.cli"]
DUMP_DIR = os.environ.get("SUNPATROL_TEST_LOGS")   # keep each process's output there


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_logfmt(line: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for token in shlex.split(line):
        key, sep, value = token.partition("=")
        if sep:
            out[key] = value
    return out


class Proc:
    """A child process whose stderr lines are kept (and parsed as logfmt events)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None, name: str = ""):
        self.name = name
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**os.environ, **(env or {})}, cwd=REPO)
        self.lines: list[str] = []
        self.arrived: list[float] = []     # monotonic arrival time of each line
        self._new: queue.Queue[str] = queue.Queue()
        for stream in (self.proc.stdout, self.proc.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            line = line.rstrip("\n")
            self.arrived.append(time.monotonic())
            self.lines.append(line)
            self._new.put(line)
            if DUMP_DIR:
                with open(Path(DUMP_DIR) / f"{self.name}.log", "a") as f:
                    f.write(line + "\n")

    def mark(self) -> int:
        """A position in the output: `since=` of events/wait_event then sees later lines."""
        return len(self.lines)

    def events(self, name: str, since: int = 0) -> list[dict[str, str]]:
        """Parsed events; each also has `_at`, its arrival (monotonic s), and `_line`."""
        out = []
        lines = list(self.lines)
        for k in range(since, len(lines)):
            line = lines[k]
            if f"event={name} " in line + " ":
                try:
                    e = parse_logfmt(line)
                except ValueError:
                    continue
                e["_at"] = self.arrived[k]
                e["_line"] = k
                out.append(e)
        return out

    def wait_event(self, name: str, timeout_s: float,
                   where: Callable[[dict[str, str]], bool] = lambda e: True,
                   since: int = 0) -> dict[str, str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for e in self.events(name, since):
                if where(e):
                    return e
            if self.proc.poll() is not None and not self.events(name, since):
                time.sleep(0.2)
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no event {name!r} within {timeout_s} s; last "
                             f"lines:\n" + "\n".join(self.lines[-25:]))

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def wait(self, timeout_s: float) -> int:
        return self.proc.wait(timeout=timeout_s)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


@dataclass
class Run:
    """One SITL run's shared settings."""

    tmp: Path
    speedup: float
    epoch: float
    fleet: str
    zenoh_port: int

    @classmethod
    def new(cls, tmp: Path, speedup: float, start_in_s: float = 2.5) -> "Run":
        return cls(tmp, speedup, time.time() + start_in_s, "t" + uuid.uuid4().hex[:10],
                   free_tcp_port())

    def clock_args(self) -> list[str]:
        return ["--speedup", str(self.speedup), "--epoch", repr(self.epoch)]

    def sim_now_s(self) -> float:
        return (time.time() - self.epoch) * self.speedup

    def targets(self, zenoh_config: Path = ZENOH, connect_port: int | None = None) -> Proc:
        """Listening on the run's zenoh port, or (`connect_port`) connecting to a router."""
        where = (["--listen", "tcp/127.0.0.1:0", "--connect", f"tcp/127.0.0.1:{connect_port}"]
                 if connect_port is not None else
                 ["--listen", f"tcp/127.0.0.1:{self.zenoh_port}"])
        return Proc(SUNPATROL + ["targets", "--scenario", str(SCENARIO), "--zenoh-config",
                                 str(zenoh_config), "--fleet", self.fleet, *where,
                                 *self.clock_args()],
                    name="targets")

    def router(self, config: Path) -> Proc:
        """`sunpatrol router` listening on the run's zenoh port."""
        proc = Proc(SUNPATROL + ["router", "--config", str(config), "--listen",
                                 f"tcp/127.0.0.1:{self.zenoh_port}"], name="router")
        proc.wait_event("ready", 30.0)
        return proc

    def vehicle(self, uav_id: int, port: int, tlog: Path, gcs_port: int | None = None) -> Proc:
        gcs = ["--gcs", f"udpout:127.0.0.1:{gcs_port}"] if gcs_port else []
        return Proc(SUNPATROL + ["vehicle", "--id", str(uav_id), "--scenario", str(SCENARIO),
                                 "--mavlink", f"udpout:127.0.0.1:{port}", "--tlog", str(tlog),
                                 *gcs, *self.clock_args()], name=f"vehicle{uav_id}")

    def config(self, name: str, zenoh_config: Path = ZENOH, **mission) -> Path:
        path = self.tmp / name
        doc = {"scenario": str(SCENARIO), "zenoh": {"config": str(zenoh_config)},
               "mission": mission, "log_level": "info"}
        path.write_text(yaml.safe_dump(doc))
        return path

    def onboard(self, uav_id: int, port: int, config: Path, state_dir: Path,
                env: dict[str, str] | None = None, zenoh_port: int | None = None) -> Proc:
        """`zenoh_port`: where its zenoh session connects (default the run's first process;
        a PartitionProxy's port to put it behind a cuttable link)."""
        connect = zenoh_port if zenoh_port is not None else self.zenoh_port
        return Proc(SUNPATROL + ["onboard", "--config", str(config), "--uav-id", str(uav_id),
                                 "--mavlink", f"udpin:127.0.0.1:{port}", "--fleet", self.fleet,
                                 "--listen", "tcp/127.0.0.1:0", "--connect",
                                 f"tcp/127.0.0.1:{connect}", *self.clock_args()],
                    env={"STATE_DIRECTORY": str(state_dir), **(env or {})},
                    name=f"onboard{uav_id}")


@dataclass(frozen=True)
class TlogSample:
    t_s: float          # sim time
    kind: str
    msg: object


def read_tlog(path: Path, epoch: float, kinds: set[str]) -> list[TlogSample]:
    """Frames of the given types with their sim times (the emulator stamps sim Unix time =
    epoch + sim seconds)."""
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        m = log.recv_match(type=list(kinds))
        if m is None:
            break
        out.append(TlogSample(m._timestamp - epoch, m.get_type(), m))
    return out


def kill(proc: Proc) -> None:
    proc.signal(signal.SIGKILL)
    proc.proc.wait(timeout=10)


def track_xy(samples: list[TlogSample], origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, xy, up) from GLOBAL_POSITION_INT, converted with the emulator's own frame."""
    from sim_bridge.mavlink_codec import GeoFrame
    geo = GeoFrame(origin)
    pos = [s for s in samples if s.kind == "GLOBAL_POSITION_INT"]
    t = np.array([s.t_s for s in pos])
    xy = np.array([geo.to_local(s.msg.lat * 1e-7, s.msg.lon * 1e-7) for s in pos])
    up = np.array([s.msg.relative_alt * 1e-3 for s in pos])
    return t, xy, up


class Fleet:
    """The target emulator, one emulator and one onboard service per UAV, all processes of
    `run` (UDP MAVLink on free ports, zenoh on loopback). `gcs_port`: a ground-station link
    (udpout to that port) on some vehicles; `zenoh_port`: where some services connect (a
    PartitionProxy); `mavlink_port`: the port some vehicles send to instead of their service
    (a UdpRelay in front of it); `router`: a zenoh router config, started first on the run's
    port, which then every process connects to (unless `zenoh_port` says otherwise)."""

    def __init__(self, run: Run, config: Path, uavs: tuple[int, ...] = (0, 1), *,
                 zenoh_config: Path = ZENOH, gcs_port: dict[int, int] | None = None,
                 zenoh_port: dict[int, int] | None = None,
                 mavlink_port: dict[int, int] | None = None,
                 router: Path | None = None) -> None:
        self.run = run
        self.router = run.router(router) if router is not None else None
        self.config = config
        self.ports = {u: free_udp_port() for u in uavs}
        self.tlogs = {u: run.tmp / f"v{u}.tlog" for u in uavs}
        self.states = {u: run.tmp / f"state{u}" for u in uavs}
        self.zenoh_port = zenoh_port or {}
        self.targets = run.targets(zenoh_config,
                                   run.zenoh_port if router is not None else None)
        self.vehicles = {u: run.vehicle(u, (mavlink_port or {}).get(u, self.ports[u]),
                                        self.tlogs[u], (gcs_port or {}).get(u))
                         for u in uavs}
        self.services: dict[int, Proc] = {}
        for u in uavs:
            self.start(u)

    def start(self, uav_id: int) -> Proc:
        """(Re)start a UAV's service on its own state directory."""
        self.services[uav_id] = self.run.onboard(uav_id, self.ports[uav_id], self.config,
                                                 self.states[uav_id],
                                                 zenoh_port=self.zenoh_port.get(uav_id))
        return self.services[uav_id]

    def wait_flying(self, timeout_s: float = 150.0) -> None:
        for s in self.services.values():
            s.wait_event("mission", timeout_s)

    def stop(self) -> None:
        for s in self.services.values():
            s.signal(signal.SIGCONT)
            s.stop()
        for p in (*self.vehicles.values(), self.targets):
            p.stop()
        if self.router is not None:
            self.router.stop()
