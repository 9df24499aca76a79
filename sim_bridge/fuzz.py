"""MAVLink fuzz driver for both endpoints, in process (no sockets): the emulator's input path
(sim_bridge.mavlink_codec.Decoder -> Autopilot.handle -> the physics tick) and the onboard
service's autopilot-link input path (MavlinkLink.decode -> Session.handle, the service's
reported state -> the controller's setpoint).

    python -m sim_bridge.fuzz --frames 1000000 [--endpoint emulator|service|both] [--seed S]

Frames: random bytes, valid frames cut short, bad CRC, bad length byte, unknown message ids,
and valid-CRC frames of the messages each side handles (plus any other message of the
dialect) with hostile field values (NaN, +-Inf, +-FLT_MAX, integer limits, out-of-range enums,
random bytes in strings). After every frame the endpoint's state is checked: every number
finite, speeds and rates within the limits in force, no target or setpoint with a NaN. Prints
frames, crashes (exceptions out of the input path), violations, the growth of the maximum RSS
after a warm-up, and the max / p99 time per frame (decode + handling + replies; the emulator's
physics tick, every 20 frames, is not counted in it). Exit 1 if anything crashed or violated.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import resource
import struct
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autonomy.scenario import (Area, Building, GeoOrigin, Pose, Scenario, SunSpec, SunState,
                               TargetSpec, UavSpec, Waypoint)

FLT_MAX = 3.4028234663852886e38
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, FLT_MAX, -FLT_MAX, 0.0, -0.0, 1e-45, 1e9,
                  -1e9, 1.0, -1.0)
EMULATOR_SYSID = 1
SERVICE_COMPID = 191
LIMIT_EPS = 1e-6

# The messages each side acts on (the rest of the dialect is drawn from too).
EMULATOR_INPUT = ("HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_MODE",
                  "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "PARAM_SET",
                  "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "MISSION_REQUEST_LIST", "TIMESYNC")
SERVICE_INPUT = ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "BATTERY_STATUS",
                 "EXTENDED_SYS_STATE", "NAMED_VALUE_FLOAT", "COMMAND_ACK", "STATUSTEXT")
EMULATOR_COMMANDS = (400, 176, 22, 21, 20, 512, 520, 511, 510, 0, 65535)
# Names that reach the handlers' branches (a random 16 bytes never names a parameter).
NAMES = (b"UNI_VMAX", b"UNI_WMAX", b"UNI_CLIMB", b"UNI_POS_P", b"UNI_YAW_P", b"UNI_ALT_P",
         b"WP_RADIUS_M", b"BATT_CAP_WH", b"BATT_VOLT_NOM", b"BATT_LOW_PCT", b"BATT_FS_LOW_ACT",
         b"GUID_TIMEOUT", b"FS_GCS_ENABLE", b"FS_GCS_TIMEOUT", b"FS_GCS_WALL_S",
         b"SYSID_THISMAV", b"SUNLIT", b"SOLAR_W")
KINDS = ("random bytes", "truncated", "bad CRC", "bad length", "unknown id", "fields",
         "fields", "fields", "fields", "concatenated")


def fuzz_scenario() -> Scenario:
    """A small city: one building to fly into, one UAV, sun from the south."""
    return Scenario(
        "fuzz", GeoOrigin(40.7395, -73.9895, 10.0), Area(0.0, 1000.0, 0.0, 1000.0), 65.0,
        500.0, 1, SunSpec(fixed=SunState(math.radians(180.0), math.radians(45.0))),
        (Building("b", ((400.0, 400.0), (500.0, 400.0), (500.0, 500.0), (400.0, 500.0)), 80.0),),
        (UavSpec(0, Pose(100.0, 100.0, 0.0)),),
        (TargetSpec(0, (Waypoint(0.0, 600.0, 200.0),)),))


# ------------------------------------------------------------------ frames

def _crc(frame_wo_magic: bytes, crc_extra: int) -> int:
    crc = mavlink.x25crc(frame_wo_magic)
    crc.accumulate(bytes((crc_extra,)))
    return crc.crc


def build_frame(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int,
                crc_extra: int | None = None) -> bytes:
    """A MAVLink 2 frame with a correct CRC (for a known id) around any payload."""
    if crc_extra is None:
        crc_extra = mavlink.mavlink_map[msg_id].crc_extra if msg_id in mavlink.mavlink_map else 0
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid,
                         msg_id & 0xFFFF, msg_id >> 16)
    return header + payload + struct.pack("<H", _crc(header[1:] + payload, crc_extra))


class FrameFactory:
    """Hostile frames for one endpoint, from one seeded `random.Random`."""

    def __init__(self, rng: random.Random, inputs: tuple[str, ...], sysid: int, compid: int,
                 target_sysid: int) -> None:
        self.rng = rng
        self.sysid = sysid
        self.compid = compid
        self.target_sysid = target_sysid
        by_name = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}
        self.inputs = [by_name[name] for name in inputs]
        self.others = list(mavlink.mavlink_map.values())
        self.seq = 0
        self._good = self._fields(self.inputs[0])

    def next(self) -> tuple[str, bytes]:
        kind = self.rng.choice(KINDS)
        return kind, self.make(kind)

    def make(self, kind: str) -> bytes:
        rng = self.rng
        if kind == "random bytes":
            data = rng.randbytes(rng.randrange(1, 300))
            return (b"\xfd" + data) if rng.random() < 0.5 else data
        if kind == "concatenated":
            return b"".join(self.make(rng.choice(KINDS[:6])) for _ in range(rng.randrange(2, 5)))
        good = self._fields(self._pick())
        if kind == "truncated":
            return good[:rng.randrange(1, len(good))]
        if kind == "bad CRC":
            f = bytearray(good)
            f[rng.randrange(1, len(f))] ^= 1 << rng.randrange(8)
            return bytes(f)
        if kind == "bad length":
            f = bytearray(good)
            f[1] = rng.randrange(256)
            return bytes(f)
        if kind == "unknown id":
            msg_id = rng.randrange(1 << 24)
            while msg_id in mavlink.mavlink_map:
                msg_id = rng.randrange(1 << 24)
            return build_frame(msg_id, rng.randbytes(rng.randrange(0, 256)), self.sysid,
                               self.compid, self._seq(), crc_extra=rng.randrange(256))
        return good

    def _seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def _pick(self):
        return self.rng.choice(self.inputs) if self.rng.random() < 0.85 \
            else self.rng.choice(self.others)

    def _fields(self, cls) -> bytes:
        """Valid CRC, hostile values; the payload sometimes shorter (MAVLink 2 truncation)
        or longer than the message's."""
        rng = self.rng
        fmt = cls.unpacker.format
        codes = _format_codes(fmt)
        values = [self._value(code, name) for code, name in zip(codes, _wire_names(cls, codes))]
        payload = struct.pack(fmt, *values)
        r = rng.random()
        if r < 0.15:
            payload = payload[:rng.randrange(0, len(payload) + 1)]
        elif r < 0.2:
            payload = payload + rng.randbytes(rng.randrange(1, 20))
        payload = payload[:255]
        sysid = self.sysid if rng.random() < 0.9 else rng.randrange(256)
        compid = self.compid if rng.random() < 0.9 else rng.randrange(256)
        return build_frame(cls.id, payload, sysid, compid, self._seq())

    def _value(self, code: str, name: str):
        rng = self.rng
        if name == "target_system":
            return rng.choice((self.target_sysid, self.target_sysid, 0, rng.randrange(256)))
        if name == "target_component":
            return rng.choice((1, 1, 0, rng.randrange(256)))
        if name == "command" and code == "H":
            return rng.choice(EMULATOR_COMMANDS + (rng.randrange(65536),))
        if code in "fd":
            r = rng.random()
            if r < 0.5:
                return rng.choice(HOSTILE_FLOATS)
            return rng.uniform(-1.0, 1.0) * 10.0 ** rng.randrange(-3, 8)
        if code.endswith("s"):
            size = int(code[:-1])
            if name in ("param_id", "name") and rng.random() < 0.6:
                return rng.choice(NAMES)[:size]
            return rng.randbytes(size)
        bits, signed = _INT_CODES[code]
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
        r = rng.random()
        if r < 0.3:
            return rng.choice((lo, hi, 0, 1, -1 if signed else 2))
        if r < 0.6:
            return rng.randrange(0, min(hi, 30) + 1)            # small: enum-ish values
        return rng.randrange(lo, hi + 1)


_INT_CODES = {"b": (8, True), "B": (8, False), "h": (16, True), "H": (16, False),
              "i": (32, True), "I": (32, False), "q": (64, True), "Q": (64, False)}


def _format_codes(fmt: str) -> list[str]:
    """'<Qf3sB' -> ['Q', 'f', '3s', 'B']; a count before a non-'s' code repeats it."""
    out, num = [], ""
    for ch in fmt.lstrip("<>=!@"):
        if ch.isdigit():
            num += ch
            continue
        if ch == "s":
            out.append(f"{num or 1}s")
        else:
            out.extend([ch] * int(num or 1))
        num = ""
    return out


def _wire_names(cls, codes: list[str]) -> list[str]:
    """A field name per struct code, in wire order (arrays repeat their name)."""
    names = [name for name, n in zip(cls.ordered_fieldnames, cls.lengths) for _ in range(n)]
    return names if len(names) == len(codes) else [""] * len(codes)


# ------------------------------------------------------------------ endpoints

class ByteSink:
    """Where the emulator's replies go: counted, not sent (no sockets in the fuzz driver)."""

    def __init__(self) -> None:
        self.frames = 0
        self.dead = False
        self.datagram = True

    def write(self, frame: bytes) -> None:
        self.frames += 1


def _bad_numbers(obj, where: str) -> list[str]:
    out = []
    if obj is None:
        return out
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                out.append(f"{where}.{f.name} = {v}")
    return out


class EmulatorEndpoint:
    """The emulator's input path with its real Decoder, Autopilot and physics tick."""

    name = "emulator"
    inputs = EMULATOR_INPUT

    def __init__(self, tick_every: int = 20) -> None:
        from autonomy.clock import SimClock
        from sim_bridge.emulator import EmulatorConfig, Emulator
        from sim_bridge.mavlink_codec import Decoder, Encoder
        config = EmulatorConfig(uav_id=0, sysid=EMULATOR_SYSID, scenario=fuzz_scenario(),
                                mavlink_url="udpin:127.0.0.1:0")
        self.emu = Emulator(config, SimClock(0.0, 1.0, wall_s=lambda: 0.0))
        self.emu.links.append(ByteSink())
        self.emu.encoders.append(Encoder(self.emu.geo, EMULATOR_SYSID))
        self.emu.decoders.append(Decoder(self.emu.geo, EMULATOR_SYSID))
        self.emu.boot(0.0)
        self.tick_every = tick_every
        self.n = 0
        self.limits = self._limits()
        self._takeoff()

    def _takeoff(self) -> None:
        """GUIDED, armed, climbing: so setpoints and commands reach every branch."""
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        for m in (mav.command_long_encode(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0),
                  mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
                  mav.command_long_encode(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 20.0)):
            self.emu.receive(0, m.pack(mav))
        for _ in range(50):
            self._tick()

    def _limits(self) -> tuple[float, float, float, float]:
        """The limits in force for the state of the last tick: a PARAM_SET between ticks
        acts from the next one (docs/emulator.md), so it is judged then."""
        p = self.emu.params
        return (p["UNI_VMAX"], p["UNI_WMAX"], p["UNI_CLIMB"],
                self.emu.autopilot.model().battery_capacity_j)

    def _tick(self) -> None:
        self.emu.tick()
        self.limits = self._limits()

    def factory(self, rng: random.Random) -> FrameFactory:
        return FrameFactory(rng, self.inputs, 255, 190, EMULATOR_SYSID)

    def feed(self, frame: bytes) -> None:
        self.emu.receive(0, frame)

    def step(self) -> None:
        """Between frames (not timed as frame handling): the physics tick every
        `tick_every` frames."""
        self.n += 1
        if self.n % self.tick_every == 0:
            self._tick()
            if self.emu.autopilot.mode != 4 and self.n % (self.tick_every * 50) == 0:
                self._takeoff()      # a fuzzed LAND/RTL/disarm would leave GUIDED for good

    def violations(self) -> list[str]:
        emu = self.emu
        st = emu.state
        out = _bad_numbers(st, "state") + _bad_numbers(emu.autopilot.target, "target")
        p = emu.params
        vmax, wmax, climb, cap_j = self.limits
        if abs(st.speed_m_s) > vmax + LIMIT_EPS:
            out.append(f"speed {st.speed_m_s} > UNI_VMAX {vmax}")
        if abs(st.yaw_rate_rad_s) > wmax + LIMIT_EPS:
            out.append(f"yaw rate {st.yaw_rate_rad_s} > UNI_WMAX {wmax}")
        if abs(st.climb_rate_m_s) > climb + LIMIT_EPS:
            out.append(f"climb {st.climb_rate_m_s} > UNI_CLIMB {climb}")
        if not 0.0 <= st.energy_j <= cap_j * (1.0 + 1e-9):
            out.append(f"energy {st.energy_j} outside [0, {cap_j}]")
        if not -LIMIT_EPS <= st.up_m <= 1000.0 + 10.0:
            out.append(f"altitude {st.up_m} outside [0, 1010]")
        for name in ("UNI_VMAX", "UNI_WMAX", "UNI_CLIMB", "BATT_CAP_WH", "GUID_TIMEOUT"):
            if not math.isfinite(p[name]):
                out.append(f"param {name} = {p[name]}")
        return out


class ServiceEndpoint:
    """The service's autopilot-link input path: MavlinkLink.decode, the service's own
    Session.handle (the reported state it keeps) and the controller's setpoint from it."""

    name = "service"
    inputs = SERVICE_INPUT

    def __init__(self) -> None:
        import threading
        from pathlib import Path

        from autonomy.onboard import controller
        from autonomy.onboard.config import OnboardConfig, ZenohSettings
        from autonomy.onboard.log import EventLog, Level
        from autonomy.onboard.mavlink_link import MavlinkLink
        from autonomy.onboard.notify import Notifier
        from autonomy.onboard.service import vehicle_model
        from autonomy.onboard.session import Session
        from autonomy.vehicle import UnicycleCommand
        scenario = fuzz_scenario()
        config = OnboardConfig(0, scenario, "udpin:127.0.0.1:0", ZenohSettings(Path("-")))
        self.link = MavlinkLink(config.mavlink_url, scenario.origin,
                                companion_compid=SERVICE_COMPID)
        self.link.autopilot_sysid = EMULATOR_SYSID
        # Warnings only: a fuzzed STATUSTEXT is logged at info, a million times.
        self.session = Session(config, self.link, now_s=lambda: self.t_s,
                               wall_s=lambda: self.t_s, log=EventLog(Level.WARNING),
                               notifier=Notifier(environ={}), stop=threading.Event())
        self.model = vehicle_model(scenario.uavs[0])
        self.settings = config.control
        self.controller = controller
        self.fallback = UnicycleCommand(self.model.max_speed_m_s, 0.1)
        self.altitude_m = config.altitude_m
        self.setpoint = None
        self.t_s = 0.0
        self.bad: list[str] = []

    def close(self) -> None:
        self.link.close()

    def factory(self, rng: random.Random) -> FrameFactory:
        return FrameFactory(rng, self.inputs, EMULATOR_SYSID, 1, 1)

    def feed(self, frame: bytes) -> None:
        self.t_s += 0.01
        for msg in self.link.decode(frame, True):
            self.session.handle(msg)
            self.bad += _bad_numbers(msg, type(msg).__name__)
        rep = self.session.reported
        self.bad += _bad_numbers(rep, "reported")
        if rep is not None:
            self.setpoint = self.controller.setpoint(self.t_s, rep.east_m, rep.north_m,
                                                     rep.up_m, rep.heading_rad, None,
                                                     self.fallback, self.altitude_m,
                                                     self.model, self.settings)

    def step(self) -> None:
        """The service has no tick: the setpoint is computed in feed()."""

    def violations(self) -> list[str]:
        out, self.bad = self.bad, []
        out += _bad_numbers(self.setpoint, "setpoint")
        sp, m = self.setpoint, self.model
        if sp is not None:
            if math.hypot(sp.vel_east_m_s, sp.vel_north_m_s) > m.max_speed_m_s + LIMIT_EPS:
                out.append(f"setpoint speed above V_max: {sp}")
            if abs(sp.yaw_rate_rad_s) > m.max_yaw_rate_rad_s + LIMIT_EPS:
                out.append(f"setpoint yaw rate above Omega_max: {sp}")
            if abs(sp.climb_m_s) > m.max_climb_rate_m_s + LIMIT_EPS:
                out.append(f"setpoint climb above limit: {sp}")
        p, a, pct = self.session.position, self.session.attitude, self.session.battery_pct
        if p is not None and (max(abs(p.east_m), abs(p.north_m)) > 1e7
                              or not -1e4 <= p.up_m <= 1e5):
            out.append(f"reported position out of the world: {p}")
        if a is not None and not -math.pi <= a.heading_rad <= math.pi:
            out.append(f"heading out of [-pi, pi]: {a}")
        if pct is not None and not 0.0 <= pct <= 100.0:
            out.append(f"battery {pct} % outside [0, 100]")
        return out


# ------------------------------------------------------------------ the run

@dataclass
class FuzzReport:
    endpoint: str
    frames: int = 0
    crashes: int = 0
    violations: int = 0
    examples: list[str] = field(default_factory=list)
    by_kind: dict[str, int] = field(default_factory=dict)
    rss_growth_kb: int = 0
    max_frame_us: float = 0.0
    p99_frame_us: float = 0.0
    median_frame_us: float = 0.0
    wall_s: float = 0.0
    rejected: int = 0

    def line(self) -> str:
        return (f"{self.endpoint}: {self.frames} frames, {self.crashes} crashes, "
                f"{self.violations} violations, {self.rejected} rejected/dropped, "
                f"max RSS growth {self.rss_growth_kb} kB after warm-up, per frame max "
                f"{self.max_frame_us:.0f} us, p99 {self.p99_frame_us:.0f} us, median "
                f"{self.median_frame_us:.0f} us, "
                f"{self.wall_s:.1f} s")


def _max_rss_kb() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def fuzz(endpoint, frames: int, seed: int, check_every: int = 1,
         progress: Callable[[int], None] | None = None) -> FuzzReport:
    rng = random.Random(seed)
    factory = endpoint.factory(rng)
    report = FuzzReport(endpoint.name)
    times = np.empty(frames, dtype=np.float32)
    times.fill(0.0)     # touch its pages now: np.zeros' lazy pages would count as growth
    warm = min(frames, max(1000, frames // 10))
    rss0 = _max_rss_kb()
    start = time.perf_counter()
    for i in range(frames):
        if i == warm:
            rss0 = _max_rss_kb()
        kind, frame = factory.next()
        report.by_kind[kind] = report.by_kind.get(kind, 0) + 1
        t0 = time.perf_counter()
        try:
            endpoint.feed(frame)
        except Exception as exc:  # noqa: BLE001 - what the driver is here to find
            report.crashes += 1
            if len(report.examples) < 10:
                report.examples.append(f"crash on {kind} {frame.hex()}: {type(exc).__name__}: "
                                       f"{exc}\n{traceback.format_exc(limit=4)}")
        times[i] = time.perf_counter() - t0
        try:
            endpoint.step()
        except Exception as exc:  # noqa: BLE001 - a state the frames left that breaks a tick
            report.crashes += 1
            if len(report.examples) < 10:
                report.examples.append(f"tick crash after {kind} {frame.hex()}: "
                                       f"{type(exc).__name__}: {exc}")
        if i % check_every == 0:
            bad = endpoint.violations()
            if bad:
                report.violations += 1
                if len(report.examples) < 10:
                    report.examples.append(f"after {kind} {frame.hex()}: {'; '.join(bad)}")
        if progress is not None and i % 100_000 == 0 and i:
            progress(i)
    report.frames = frames
    report.wall_s = time.perf_counter() - start
    report.rss_growth_kb = max(0, _max_rss_kb() - rss0)
    if frames:
        report.max_frame_us = float(times.max()) * 1e6
        report.p99_frame_us = float(np.percentile(times, 99)) * 1e6
        report.median_frame_us = float(np.median(times)) * 1e6
    if isinstance(endpoint, EmulatorEndpoint):
        report.rejected = endpoint.emu.decoders[0].rejected
    else:
        report.rejected = endpoint.link.bad_frames
    return report


def make_endpoint(name: str):
    return EmulatorEndpoint() if name == "emulator" else ServiceEndpoint()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.fuzz", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100_000, help="frames per endpoint")
    parser.add_argument("--endpoint", choices=("emulator", "service", "both"), default="both")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be >= 1")
    names = ("emulator", "service") if args.endpoint == "both" else (args.endpoint,)
    failed = False
    for name in names:
        endpoint = make_endpoint(name)
        try:
            report = fuzz(endpoint, args.frames, args.seed,
                          progress=lambda i: print(f"  {name}: {i} frames", file=sys.stderr,
                                                   flush=True))
        finally:
            if isinstance(endpoint, ServiceEndpoint):
                endpoint.close()
        print(report.line(), flush=True)
        print("  by kind: " + ", ".join(f"{k}: {v}" for k, v in sorted(report.by_kind.items())))
        for example in report.examples:
            print("  " + example)
        failed |= bool(report.crashes or report.violations)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
