"""The SITL vehicle process: links, the fixed tick pipeline, telemetry, the optional .tlog.

Each physics tick (fixed `dt_s` of sim time, default 0.1 s):
command (autopilot guidance) -> motion + sun + battery (`autonomy.vehicle.step`, the same step
the in-process simulator uses) -> building / battery / failsafe events -> telemetry due.
Between ticks the loop sleeps on the shared SimClock while polling the links; when it falls
behind (high speed-up) it runs ticks back to back, polling the links every few ticks, and
reports the worst lag on exit.
"""

from __future__ import annotations

import math
import select
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import BinaryIO

import numpy as np
from pymavlink import mavutil

from autonomy.errors import UserError
from autonomy.mavlink_signing import LinkSigning, SigningClock, SigningKey
from autonomy.scenario import Scenario, UavSpec
from autonomy.vehicle import VehicleModel, VehicleState, step
from autonomy.world import World
from sim_bridge.autopilot import Autopilot
from sim_bridge.clock import SimClock
from sim_bridge.mavlink_codec import Decoder, Encoder, GeoFrame
from sim_bridge.messages import Outbound, Severity, StatusTextOut
from sim_bridge.mission import home_item
from sim_bridge.params import ParamStore, param_defs
from sim_bridge.urls import check_url, serial_device
from sim_bridge.telemetry import (
    Home, MsgId, Snapshot, TelemetrySchedule, battery_report, battery_voltage_v,
)

DEFAULT_DT_S = 0.1                  # sim seconds; cli_vehicle repeats it (keep equal)
POLL_EVERY_TICKS = 10          # while catching up, look at the links this often
MAX_DATAGRAMS_PER_POLL = 256   # bound on input handled per poll: a flood cannot stall physics
REJECT_REPORT_PERIOD_S = 10.0  # sim seconds between "rejected N frames" STATUSTEXTs
MAX_SLEEP_WALL_S = 0.05      # longest single wait, so SIGTERM and a changed clock are seen soon
# Default RTL_ALT: this much above the city's tallest roof, so that a failsafe's straight
# flight home clears every building (ArduCopter's 15 m default assumes open country).
RTL_CLEARANCE_M = 10.0
MAX_RTL_ALT_M = 3000.0           # RTL_ALT's upper limit (300000 cm)


@dataclass(frozen=True)
class EmulatorConfig:
    uav_id: int                            # which of the scenario's UAVs this vehicle is
    sysid: int                             # its MAVLink system id (CLI default: uav_id + 1)
    scenario: Scenario
    mavlink_url: str
    gcs_url: str | None = None
    speedup: float = 1.0
    epoch_unix_s: float | None = None      # None: now (sim time 0 at start)
    tlog_path: Path | None = None
    dt_s: float = DEFAULT_DT_S
    rates_hz: dict[MsgId, float] = field(default_factory=dict)
    duration_s: float | None = None        # stop at this sim time (None: run until signalled)
    signing_key: SigningKey | None = None  # MAVLink 2 signing on every link (None: off)
    signing_timestamp_file: Path | None = None   # None: KEYFILE.timestamp
    stats_file: object = field(default=sys.stderr, compare=False, repr=False)


def uav_spec(scenario: Scenario, uav_id: int) -> UavSpec:
    for uav in scenario.uavs:
        if uav.id == uav_id:
            return uav
    ids = ", ".join(str(u.id) for u in scenario.uavs) or "none"
    raise UserError(f"scenario {scenario.name!r} has no UAV with id {uav_id} (ids: {ids})")


def vehicle_model(uav: UavSpec) -> VehicleModel:
    return VehicleModel(max_speed_m_s=uav.max_speed_m_s, max_yaw_rate_rad_s=uav.max_yaw_rate_rad_s,
                        battery_capacity_j=uav.battery_capacity_j, power=uav.power,
                        solar=uav.solar)


def _check_udp_port_free(url: str) -> None:
    """mavutil binds UDP listeners with SO_REUSEADDR, which on Linux lets a second vehicle
    share a port silently; a probe bind without it turns that into a clear error."""
    _, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, int(port)))
    except OSError as exc:
        raise UserError(f"cannot listen on {url!r}: {exc.strerror} (another vehicle or ground "
                        f"station on that port?)") from exc
    finally:
        probe.close()


def signing_timestamp_path(key_path: Path) -> Path:
    return key_path.with_name(key_path.name + ".timestamp")


class Link:
    """Byte transport for one MAVLink endpoint. pymavlink's mavutil supplies the sockets (so the
    URLs mean exactly what they mean to MAVProxy); all framing is left to the codec."""

    def __init__(self, url: str, sysid: int):
        check_url(url)
        self.url = url
        self.datagram = url.startswith("udp")
        self.serial = serial_device(url)          # (device, baud) or None
        if self.serial is None:
            host = url.partition(":")[2].rpartition(":")[0]
            try:
                socket.getaddrinfo(host, None)
            except OSError as exc:
                # mavutil would swallow this on every send and the vehicle would talk to no one.
                raise UserError(f"cannot resolve the host of MAVLink link {url!r}: {exc}") \
                    from exc
        if url.startswith(("udpin:", "udp:")):
            _check_udp_port_free(url)
        device, baud = self.serial if self.serial is not None else (url, 115200)
        try:
            self.conn = mavutil.mavlink_connection(device, baud=baud, source_system=sysid,
                                                   source_component=1)
        except (OSError, ValueError) as exc:
            raise UserError(f"cannot open MAVLink link {url!r}: {exc}") from exc
        self.bytes_in = 0
        self.bytes_out = 0
        self.dead = False           # a tcp: link whose peer closed (not reconnected)

    def fileno(self) -> int:
        return self.conn.fd

    def read(self) -> list[bytes]:
        if self.serial is not None:
            return self._read_serial()
        if not self.datagram:
            return self._read_stream()
        out = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data = self.conn.recv()
            except OSError:
                break
            if not data:
                break
            self.bytes_in += len(data)
            out.append(bytes(data))
        return out

    def _read_serial(self) -> list[bytes]:
        # pyserial opened with timeout=0: read() returns what is waiting, b"" when nothing.
        out: list[bytes] = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data = self.conn.port.read(4096)
            except (OSError, ValueError):
                break                   # a device gone away: the link goes quiet
            if not data:
                break
            self.bytes_in += len(data)
            out.append(bytes(data))
        return out

    def _read_stream(self) -> list[bytes]:
        # mavutil's TCP readers neither drop a closed connection (tcpin) nor stay quiet about
        # it (tcp): read the socket here so EOF frees tcpin for the next client and a closed
        # tcp link goes quiet, instead of select() waking the loop forever.
        conn = self.conn
        out: list[bytes] = []
        server = self.url.startswith("tcpin:")
        if conn.port is None:
            if not server:
                return out
            data = conn.recv(4096)          # accepts a waiting client, if any
            if data:
                out.append(bytes(data.encode("latin-1") if isinstance(data, str) else data))
            if conn.port is None:
                return out
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data = conn.port.recv(65536)
            except BlockingIOError:
                break
            except OSError:
                data = b""
            if not data:
                conn.port.close()
                conn.port = None
                if server:
                    conn.fd = conn.listen.fileno()
                else:
                    self.dead = True
                break
            self.bytes_in += len(data)
            out.append(data)
        return out

    def write(self, frame: bytes) -> None:
        if self.dead or (not self.datagram and self.serial is None and self.conn.port is None):
            return
        self.bytes_out += len(frame)
        try:
            self.conn.write(frame)
        except OSError:
            pass    # a peer going away must not stop the vehicle

    def close(self) -> None:
        conn = self.conn
        if not self.datagram and self.serial is None and conn.port is None:
            # mavutil's close() assumes a live connection; a tcpin link still has its listener.
            listen = getattr(conn, "listen", None)
            if listen is not None:
                listen.close()
            return
        try:
            conn.close()
        except OSError:
            pass


class TlogWriter:
    """MAVProxy's .tlog: each frame preceded by its time as big-endian uint64 microseconds.
    The times are sim Unix times (SimClock.unix_time_s), so a log replays on the run's clock."""

    def __init__(self, path: Path):
        try:
            self.file: BinaryIO = open(path, "wb")
        except OSError as exc:
            raise UserError(f"cannot write tlog {str(path)!r}: {exc.strerror}") from exc
        self._stamp = struct.Struct(">Q")

    def write(self, unix_s: float, frame: bytes) -> None:
        self.file.write(self._stamp.pack(max(0, int(unix_s * 1e6))) + frame)

    def close(self) -> None:
        self.file.close()


class Emulator:
    def __init__(self, config: EmulatorConfig, clock: SimClock, world: World | None = None):
        self.config = config
        self.clock = clock
        scenario = config.scenario
        if not (math.isfinite(config.dt_s) and 0.001 <= config.dt_s <= 1.0):
            raise UserError(f"physics dt must be in [0.001, 1] s, got {config.dt_s}")
        self.uav = uav_spec(scenario, config.uav_id)
        if not 1 <= config.sysid <= 255:
            raise UserError(f"MAVLink system id must be 1-255, got {config.sysid}")
        self.world = world or World.from_scenario(scenario)
        self.geo = GeoFrame(scenario.origin)
        tallest_m = max((b.height_m for b in scenario.buildings), default=0.0)
        self.params = ParamStore(param_defs(
            self.uav, config.sysid,
            rtl_alt_cm=math.ceil(min(tallest_m + RTL_CLEARANCE_M, MAX_RTL_ALT_M) * 100.0)))
        self.schedule = TelemetrySchedule(config.rates_hz)
        start = self.uav.start
        self.home = Home(start.east_m, start.north_m, 0.0)
        home_lat, home_lon = self.geo.to_latlon(self.home.east_m, self.home.north_m)
        self.autopilot = Autopilot(
            config.sysid, self.params, self.schedule, self.home, start, vehicle_model(self.uav),
            config.dt_s, clock.speedup,
            home_item(scenario.origin.alt_m + self.home.up_m, int(round(home_lat * 1e7)),
                      int(round(home_lon * 1e7))))
        self.links: list[Link] = []
        self.encoders: list[Encoder] = []
        self.decoders: list[Decoder] = []
        self.tlog: TlogWriter | None = None
        self.signing_clock: SigningClock | None = None
        self.boot_s = 0.0
        self.state: VehicleState | None = None
        self.consumed_j = 0.0
        self.consumed_mah = 0.0
        self.ticks = 0
        self.max_lag_s = 0.0
        self.running = True
        self._last_reject_report_s = -math.inf
        self._reported_rejects = 0
        self._snapshot: Snapshot | None = None
        self._max_building_h = float(self.world.heights_m.max()) if len(
            self.world.buildings) else -1.0
        self._point = np.zeros((1, 3))

    # --- setup ------------------------------------------------------------------------------
    def open(self) -> None:
        urls = [self.config.mavlink_url] + ([self.config.gcs_url] if self.config.gcs_url else [])
        for url in urls:
            check_url(url)
        key = self.config.signing_key
        if key is not None:
            ts_file = self.config.signing_timestamp_file or signing_timestamp_path(key.path)
            self.signing_clock = SigningClock(time.time, ts_file)
        for i, url in enumerate(urls):
            link = Link(url, self.config.sysid)
            self.links.append(link)
            # One clock for every link (timestamps grow across all of them); the link id
            # tells the streams apart at a receiver that hears both.
            signing = LinkSigning(key, self.signing_clock, link_id=i) if key else None
            self.encoders.append(Encoder(self.geo, self.config.sysid, signing=signing))
            self.decoders.append(Decoder(self.geo, self.config.sysid, datagram=link.datagram,
                                         verifier=signing.verifier() if signing else None))
        if self.config.tlog_path is not None:
            self.tlog = TlogWriter(self.config.tlog_path)

    def close(self) -> None:
        for link in self.links:
            link.close()
        if self.tlog is not None:
            self.tlog.close()
        if self.signing_clock is not None:
            self.signing_clock.persist()

    def boot(self, t_s: float) -> None:
        start = self.uav.start
        self.boot_s = t_s
        self.state = VehicleState(t_s=t_s, east_m=start.east_m, north_m=start.north_m, up_m=0.0,
                                  heading_rad=start.heading_rad, energy_j=self.uav.start_energy_j)
        self.state = self._sense(self.state)

    def _sense(self, state: VehicleState) -> VehicleState:
        """Sun state at the current position (step() sets it after each move)."""
        sunlit = self.world.sunlit_at(state.east_m, state.north_m, state.up_m, state.t_s)
        solar = self.uav.solar.power_w(self.world.sun_elevation_rad(state.t_s), sunlit)
        return replace(state, sunlit=sunlit, solar_w=solar)

    # --- the pipeline -----------------------------------------------------------------------
    def in_building(self, state: VehicleState) -> bool:
        if state.up_m > self._max_building_h:
            return False
        p = self._point
        p[0, 0], p[0, 1], p[0, 2] = state.east_m, state.north_m, state.up_m
        return bool(self.world.inside_building(p)[0])

    def tick(self) -> None:
        ap = self.autopilot
        prev = self.state
        command, events = ap.control(prev)
        state = step(prev, command, self.config.dt_s, ap.model(), self.world)
        self.state = state
        self.ticks += 1
        self._snapshot = None
        inside = self.in_building(state)
        events += ap.after_step(prev, state, inside)
        if state.power_w > 0.0:
            drawn_j = state.power_w * self.config.dt_s
            volts = battery_voltage_v(state.energy_j, ap.model().battery_capacity_j,
                                      self.params["BATT_VOLT_NOM"])
            self.consumed_j += drawn_j
            self.consumed_mah += drawn_j / volts / 3.6          # 1 mAh = 3.6 C
        if events:
            self.broadcast(events)
        self._report_rejections()
        due = self.schedule.due(state.t_s)
        if due:
            snap = self.snapshot()
            for enc, link in zip(self.encoders, self.links):
                primary = enc is self.encoders[0]
                for msg in due:
                    for frame in enc.stream(msg, snap):
                        link.write(frame)
                        if primary and self.tlog is not None:
                            self.tlog.write(snap.unix_time_s, frame)

    def snapshot(self) -> Snapshot:
        if self._snapshot is None:
            ap = self.autopilot
            st = self.state
            p = self.params
            model = ap.model()
            battery = battery_report(st.energy_j, model.battery_capacity_j, st.power_w,
                                     st.solar_w, self.consumed_j, self.consumed_mah,
                                     p["BATT_VOLT_NOM"], p["BATT_LOW_PCT"])
            self._snapshot = Snapshot(st.t_s, st.t_s - self.boot_s,
                                      self.clock.unix_time_s(st.t_s), st, ap.mode, ap.armed,
                                      ap.landed_state(st), ap.system_status(), self.home,
                                      battery, ap.in_building, ap.counters.building_entries,
                                      self.rejected_frames, ap.mission_status())
        return self._snapshot

    @property
    def rejected_frames(self) -> int:
        return sum(d.rejected for d in self.decoders)

    def _report_rejections(self) -> None:
        total = self.rejected_frames
        if total == self._reported_rejects:
            return
        if self.state.t_s - self._last_reject_report_s < REJECT_REPORT_PERIOD_S:
            return
        self._last_reject_report_s = self.state.t_s
        self._reported_rejects = total
        self.broadcast([StatusTextOut(Severity.WARNING, f"Rejected {total} bad MAVLink frames")])

    def broadcast(self, outs: list[Outbound]) -> None:
        for i in range(len(self.links)):
            self.send(i, outs)

    def send(self, link_index: int, outs: list[Outbound]) -> None:
        snap = self.snapshot()
        enc, link = self.encoders[link_index], self.links[link_index]
        for out in outs:
            for frame in enc.reply(out, snap):
                link.write(frame)
                if link_index == 0 and self.tlog is not None:
                    self.tlog.write(snap.unix_time_s, frame)

    def poll(self, only: list[Link] | None = None) -> None:
        for i, link in enumerate(self.links):
            if only is None or link in only:
                for data in link.read():
                    self.receive(i, data)

    def receive(self, link_index: int, data: bytes) -> None:
        dec = self.decoders[link_index]
        for msg in dec.decode(data):
            inside = self.autopilot.in_building
            outs = self.autopilot.handle(msg, self.state, inside)
            if outs:
                self._snapshot = None
                self.send(link_index, outs)
        if link_index == 0 and self.tlog is not None:
            for frame in dec.take_accepted_frames():
                self.tlog.write(self.clock.unix_time_s(self.state.t_s), frame)
        else:
            dec.take_accepted_frames()

    # --- the loop ---------------------------------------------------------------------------
    def run(self) -> None:
        clock = self.clock
        dt = self.config.dt_s
        while clock.now_s() < 0.0 and self.running:
            clock.sleep_until(0.0, max_wall_s=0.2)
        self.boot(max(0.0, clock.now_s()))
        end_s = self.config.duration_s
        ready: list[Link] | None = None          # None: look at every link
        while self.running:
            now = clock.now_s()
            if ready is None or ready:
                self.poll(ready)
            n = 0
            while self.running and self.state.t_s + dt <= now + 1e-9:
                self.tick()
                n += 1
                if n % POLL_EVERY_TICKS == 0:
                    self.poll()
                    now = clock.now_s()
                if end_s is not None and self.state.t_s >= end_s - 1e-9:
                    self.running = False
            self.max_lag_s = max(self.max_lag_s, now - self.state.t_s - dt)
            if not self.running:
                break
            wait = clock.wall_at(self.state.t_s + dt) - clock.wall_s()
            ready = None
            if wait > 0.0:
                try:
                    fds = [link for link in self.links if not link.dead]
                    ready = select.select(fds, [], [], min(wait, MAX_SLEEP_WALL_S))[0]
                except (OSError, ValueError):
                    clock.sleep_s(min(wait, MAX_SLEEP_WALL_S))

    def stats_line(self) -> str:
        c = self.autopilot.counters
        reasons: dict[str, int] = {}
        for d in self.decoders:
            for k, v in d.rejections.items():
                reasons[k] = reasons.get(k, 0) + v
        why = ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items())) or "none"
        frames_out = sum(e.frames_sent for e in self.encoders)
        accepted = sum(d.accepted for d in self.decoders)
        t = self.state.t_s if self.state else 0.0
        signing = ""
        if self.signing_clock is not None:
            streams = max((d.verifier.stream_count for d in self.decoders), default=0)
            signing = (f", signing on ({streams} streams, "
                       f"{self.signing_clock.persist_errors} timestamp write errors)")
        return (f"vehicle {self.config.sysid}: sim {t:.1f} s, {self.ticks} ticks, "
                f"{frames_out} frames out, {accepted} accepted in, "
                f"{self.rejected_frames} rejected ({why}), "
                f"{c.setpoints_ignored} setpoints ignored outside GUIDED, "
                f"{c.setpoints_rejected} setpoints rejected, "
                f"{c.building_entries} building entries, max lag {max(0.0, self.max_lag_s):.2f} s"
                f"{signing}")


def main(config: EmulatorConfig, clock: SimClock | None = None) -> int:
    if clock is None:
        epoch = config.epoch_unix_s if config.epoch_unix_s is not None else time.time()
        clock = SimClock(epoch, config.speedup)
    emulator = Emulator(config, clock)
    emulator.open()
    links = ", ".join(link.url for link in emulator.links)
    print(f"vehicle {config.sysid} (UAV {config.uav_id} of {config.scenario.name!r}) on {links}, "
          f"speed-up {clock.speedup:g}x, epoch {clock.epoch_unix_s:.3f}", file=config.stats_file,
          flush=True)

    def stop(_signum, _frame) -> None:
        emulator.running = False

    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        emulator.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        emulator.close()
        print(emulator.stats_line(), file=config.stats_file, flush=True)
    return 0
