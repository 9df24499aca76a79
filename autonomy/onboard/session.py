"""The MAVLink session with the autopilot: own heartbeat, connect, the setup's command
sequence, and the typed reports turned into the vehicle's reported state.

Runs on the control loop's thread, which owns the link. The rest of the service reaches it
through three hooks (idle, reports, airborne), so the session never imports the fleet or the
store, and a test can drive it against a real emulator process alone.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from autonomy.mavlink_url import is_serial
from autonomy.onboard.config import OnboardConfig
from autonomy.onboard.log import EventLog
from autonomy.onboard.mavlink_link import (AttitudeReport, AutopilotHeartbeat, BatteryReport,
                                           FlightMode, Inbound, LandedReport, MavlinkLink,
                                           PositionReport, Result, StatusText, Stream,
                                           SunlitReport)
from autonomy.onboard.notify import Notifier
from autonomy.onboard.state import AIRBORNE_M, Reported, VehicleStatus

TAKEOFF_REACHED_FRACTION = 0.95  # of the mission altitude
WAIT_FIRST_REPORT_S = 3.0       # wall s before the first `waiting_for_autopilot` line
WAIT_MAX_REPORT_S = 60.0        # ... whose intervals double up to this
OVERRIDE_GRACE_S = 2.5          # vehicle seconds out of GUIDED (> a heartbeat period) = override


class Stop(Exception):
    """Leave the current phase: stop requested."""


class LinkLost(Exception):
    """No autopilot heartbeat for link_timeout_s."""


def _nothing(t_s: float) -> None:
    """A hook that does nothing (the fuzz driver and the session's own test need none)."""


@dataclass(frozen=True)
class SessionHooks:
    """What the rest of the service does while the session runs, each called with sim time."""

    idle: Callable[[float], None] = _nothing       # each turn of a wait (state, watchdog)
    reports: Callable[[float], None] = _nothing    # a batch brought a new position (coverage)
    airborne: Callable[[float], None] = _nothing   # the takeoff reached the mission altitude


def mode_name(mode: int) -> str:
    try:
        return FlightMode(mode).name
    except ValueError:
        return str(mode)


def link_signing(config: OnboardConfig, directory: Path):
    """MAVLink signing for the autopilot link (None when off); its timestamp is kept in the
    state directory so a restart never reuses one."""
    if config.mavlink.signing_key_file is None:
        return None
    from autonomy.mavlink_signing import LinkSigning, SigningClock, load_key
    key = load_key(config.mavlink.signing_key_file)
    clock = SigningClock(time.time, directory / f"mavlink-signing-uav-{config.uav_id}.timestamp")
    return LinkSigning(key, clock, link_id=0)


def open_link(config: OnboardConfig, directory: Path) -> MavlinkLink:
    return MavlinkLink(config.mavlink_url, config.scenario.origin,
                       companion_compid=config.mavlink.companion_compid,
                       companion_sysid=config.mavlink.companion_sysid,
                       autopilot_sysid=config.mavlink.autopilot_sysid,
                       signing=link_signing(config, directory))


class Session:
    def __init__(self, config: OnboardConfig, link: MavlinkLink, *,
                 now_s: Callable[[], float], wall_s: Callable[[], float], log: EventLog,
                 notifier: Notifier, stop: threading.Event,
                 hooks: SessionHooks = SessionHooks()) -> None:
        self.config = config
        self.link = link
        self.now_s = now_s
        self.wall_s = wall_s
        self.log = log
        self.notifier = notifier
        self.stop = stop
        self.hooks = hooks
        # Vehicle seconds of autopilot silence that make a lost link, never less than the
        # wall-time floor: at a SITL speed-up of K, a loaded machine's scheduling hiccup of
        # 0.2 s of wall time is 0.2 K s of vehicle time, and not a lost link.
        self.link_timeout_s = max(config.mavlink.link_timeout_s,
                                  config.mavlink.link_timeout_wall_s * config.speedup)
        self.heartbeat: AutopilotHeartbeat | None = None
        self.last_heartbeat_s = -math.inf
        self.position: PositionReport | None = None
        self.attitude: AttitudeReport | None = None
        # Read by the planner thread: replaced whole, never changed in place.
        self.reported: Reported | None = None
        self.battery_pct: float | None = None
        self.on_ground: bool | None = None
        self.sunlit_report: bool | None = None
        self.mode_name = "init"          # the phase the fleet is told (fleet.schema.UavMode)
        self._coverage_due = False
        self._last_hb_sent_s = -math.inf
        self._out_of_guided_since: float | None = None

    def status(self) -> VehicleStatus:
        return VehicleStatus(self.reported, self.mode_name, self.battery_pct,
                             self.sunlit_report)

    def check_stop(self) -> None:
        if self.stop.is_set():
            raise Stop()

    # ------------------------------------------------------------------ input
    def handle(self, msg: Inbound) -> None:
        t = self.now_s()
        if isinstance(msg, AutopilotHeartbeat):
            if self.heartbeat is None:
                self.log.info("autopilot_found", sysid=msg.sysid, compid=msg.compid)
            self.heartbeat = msg
            self.last_heartbeat_s = t
        elif isinstance(msg, PositionReport):
            self.position = msg
            self.update_reported(t)
            self._coverage_due = True
        elif isinstance(msg, AttitudeReport):
            self.attitude = msg
        elif isinstance(msg, BatteryReport):
            if msg.remaining_pct is not None:
                self.battery_pct = msg.remaining_pct
        elif isinstance(msg, LandedReport):
            self.on_ground = msg.on_ground
        elif isinstance(msg, SunlitReport):
            self.sunlit_report = msg.sunlit
        elif isinstance(msg, StatusText):
            self.log.info("autopilot_text", severity=msg.severity, text=msg.text)

    def update_reported(self, t: float) -> None:
        p, a = self.position, self.attitude
        if p is None:
            return
        heading = a.heading_rad if a is not None else 0.0
        speed = p.vel_east_m_s * math.cos(heading) + p.vel_north_m_s * math.sin(heading)
        self.reported = Reported(t, p.east_m, p.north_m, p.up_m, heading, speed,
                                 a.yaw_rate_rad_s if a is not None else 0.0)

    def pump(self) -> None:
        for msg in self.link.poll():
            self.handle(msg)
        t = self.now_s()
        if self._coverage_due:
            # Once per batch, from the newest report: a loop that fell behind gets a backlog of
            # reports at once (200 in one poll, measured with 10 services at x5), and judging
            # each old one (targets, LoS: ~5 ms) made it fall further behind.
            self._coverage_due = False
            self.hooks.reports(t)
        if self.heartbeat is not None and t - self.last_heartbeat_s > self.link_timeout_s:
            raise LinkLost()

    # ------------------------------------------------------------------ output
    def heartbeat_due(self, t_s: float, active: bool) -> None:
        # 1 Hz of vehicle time: the autopilot's FS_GCS_TIMEOUT counts vehicle time.
        if t_s - self._last_hb_sent_s >= 1.0 / self.config.mavlink.heartbeat_hz \
                or t_s < self._last_hb_sent_s:
            self.link.send_heartbeat(active)
            self._last_hb_sent_s = t_s

    def _cmd_kw(self) -> dict:
        m = self.config.mavlink
        return dict(timeout_s=m.command_timeout_s, retries=m.command_retries,
                    on_message=self.handle, on_wait=self._heartbeat_while_waiting)

    def _heartbeat_while_waiting(self) -> None:
        # The autopilot's GCS failsafe counts our heartbeat silence during a command too.
        self.heartbeat_due(self.now_s(), active=self.mode_name == "mission")

    def end_action(self, mode: FlightMode) -> Result:
        """Command the end of the mission (TIMEOUT without a link); replies are not
        handled: the mission is over."""
        if self.heartbeat is None:
            return Result.TIMEOUT
        return self.link.set_mode(mode, **{**self._cmd_kw(), "on_message": None})

    def lost(self) -> float:
        """Forget the autopilot (a lost link); returns how long it has been silent."""
        silent_s = self.now_s() - self.last_heartbeat_s
        self.mode_name = "link_lost"
        self.heartbeat = None
        return silent_s

    # ------------------------------------------------------------------ phases
    def _wait(self, condition: Callable[[], bool], timeout_s: float, what: str) -> bool:
        """Poll the link (sending heartbeats) until condition() or `timeout_s` of sim time."""
        start = self.now_s()
        while not condition():
            self.check_stop()
            self.pump()
            t = self.now_s()
            self.heartbeat_due(t, active=False)
            self.hooks.idle(t)
            if t - start > timeout_s:
                self.log.warning("timeout", waiting_for=what, after_s=t - start)
                return False
            time.sleep(0.005)
        return True

    def _waiting_reason(self, received: int, sent: int) -> str:
        url = self.config.mavlink_url
        pinned = self.config.mavlink.autopilot_sysid
        which = f"autopilot (sysid {pinned})" if pinned is not None else "autopilot"
        if received:
            return f"{received} MAVLink frames received, but no HEARTBEAT from an {which}"
        if url.startswith("udpin"):
            return f"listening on {url.partition(':')[2]}: nothing received"
        return f"sent {sent} frames to {url.partition(':')[2]}: no answer"

    def connect(self) -> None:
        self.mode_name = "init"
        url = self.config.mavlink_url
        self.notifier.status(f"waiting for the autopilot heartbeat on {url}")
        self.log.info("connecting", url=url)
        began = last_reopen = self.wall_s()
        received, sent = self.link.received, self.link.sent
        period = WAIT_FIRST_REPORT_S
        next_report = began + period
        self.heartbeat = None
        while self.heartbeat is None or self.now_s() - self.last_heartbeat_s > \
                self.link_timeout_s:
            self.check_stop()
            if self.wall_s() >= next_report:
                # Said at growing intervals, so the journal shows why there is no READY=1
                # (or no resume) without flooding it during a long wait.
                waited = self.wall_s() - began
                reason = self._waiting_reason(self.link.received - received,
                                              self.link.sent - sent)
                self.log.warning("waiting_for_autopilot", url=url, waited_s=round(waited, 1),
                                 reason=reason)
                self.notifier.status(f"waiting for the autopilot heartbeat on {url} for "
                                     f"{waited:.0f} s: {reason}")
                period = min(2.0 * period, WAIT_MAX_REPORT_S)
                next_report = self.wall_s() + period
            for msg in self.link.poll():
                self.handle(msg)
            t = self.now_s()
            self.heartbeat_due(t, active=False)
            self.hooks.idle(t)
            if (self.wall_s() - last_reopen > self.config.mavlink.reconnect_period_s
                    and not self.config.mavlink_url.startswith("udpin")
                    and not is_serial(self.config.mavlink_url)):
                # (A serial line has no source port to re-announce; reopening it would only
                # drop bytes in flight.)
                # A reopened udpout socket has a new source port, and the autopilot answers
                # only the port it last heard from: tell it at once, not up to a heartbeat
                # period later (at 1x that, plus its own 1 Hz heartbeat, outlasted a 1 s
                # reopen period, and 0 of 10 services ever connected).
                if self.link.reopen():
                    self.link.send_heartbeat(False)
                    self._last_hb_sent_s = self.now_s()
                last_reopen = self.wall_s()
            time.sleep(0.01)

    def setup(self) -> bool:
        """Streams, GUIDED, arm, takeoff. True when flying in GUIDED at mission altitude."""
        kw = self._cmd_kw()
        m = self.config.mavlink
        for stream, hz in ((Stream.GLOBAL_POSITION_INT, m.telemetry_hz),
                           (Stream.ATTITUDE, m.telemetry_hz), (Stream.SYS_STATUS, 1.0),
                           (Stream.EXTENDED_SYS_STATE, 1.0), (Stream.BATTERY_STATUS, 1.0)):
            result = self.link.set_message_interval(stream, hz, **kw)
            if result is not Result.ACCEPTED:
                self.log.warning("stream_request", stream=stream.name, result=result.name,
                                 retries=self.link.last_retries)
            if result is Result.TIMEOUT:
                return False     # a lossy link ate every try: the whole setup again, later
        if not self._wait(lambda: self.reported is not None and self.attitude is not None,
                          10.0, "position"):
            return False
        self.update_reported(self.now_s())
        # The autopilot's landed state (EXTENDED_SYS_STATE) when it has sent one: a real
        # barometer's relative altitude wanders by a metre on the ground.
        self._wait(lambda: self.on_ground is not None, 2.0, "landed state")
        airborne = (not self.on_ground) if self.on_ground is not None \
            else self.reported.up_m > AIRBORNE_M
        result = self.link.set_mode(FlightMode.GUIDED, **kw)
        self.log.info("command", name="guided", result=result.name,
                      retries=self.link.last_retries)
        if result is not Result.ACCEPTED:
            return False
        if airborne:
            self.log.info("resume_in_flight", up_m=self.reported.up_m)
            return True
        self.mode_name = "takeoff"
        result = self.link.arm(**kw)
        self.log.info("command", name="arm", result=result.name, retries=self.link.last_retries)
        if result is not Result.ACCEPTED:
            return False
        z = self.config.altitude_m
        result = self.link.takeoff(z, **kw)
        self.log.info("command", name="takeoff", result=result.name, altitude_m=z,
                      retries=self.link.last_retries)
        # A resend whose first try was accepted but its ACK lost is refused ("already
        # flying"): the vehicle climbing is the acknowledgement that counts.
        if result is not Result.ACCEPTED and not self._climbing():
            return False
        ok = self._wait(lambda: self.reported is not None
                        and self.reported.up_m >= TAKEOFF_REACHED_FRACTION * z,
                        self.config.mission.takeoff_timeout_s, "takeoff altitude")
        if ok:
            self.hooks.airborne(self.now_s())
            self.log.info("airborne", up_m=self.reported.up_m)
        return ok

    def _climbing(self) -> bool:
        self.pump()
        return self.reported is not None and self.reported.up_m > AIRBORNE_M

    def start_mission(self) -> None:
        self.mode_name = "mission"
        self._out_of_guided_since = None

    def overridden(self, t: float) -> bool:
        """Someone else (a pilot's switch, a ground station, the autopilot's battery
        failsafe) took the vehicle out of GUIDED: the mission is over, by their command."""
        hb = self.heartbeat
        if hb is None or hb.mode == FlightMode.GUIDED:
            self._out_of_guided_since = None
            return False
        if self._out_of_guided_since is None:
            self._out_of_guided_since = t
        if t - self._out_of_guided_since < OVERRIDE_GRACE_S:
            return False
        self.log.warning("operator_override", t_s=t, mode=mode_name(hb.mode))
        return True
