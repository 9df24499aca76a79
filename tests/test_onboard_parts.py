"""The onboard service's parts, each against the real thing on its other side
(docs/onboard.md, "Parts"): the session against a `sunpatrol vehicle` process, the fleet
participant against zenoh peers on loopback (multicast scouting off), the control guard
against the test city's buildings, the planner worker with a real Navigator."""

from __future__ import annotations

from dataclasses import replace

import json
import math
import threading
import time

import numpy as np
import pytest

from autonomy.navigator import Mode, Navigator, NavigatorConfig, PeerView, TargetView
from autonomy.onboard import controller
from autonomy.onboard.config import OnboardConfig, ZenohSettings, load_config
from autonomy.onboard.guard import ControlGuard
from autonomy.onboard.log import EventLog, Level
from autonomy.onboard.mavlink_link import FlightMode, Result
from autonomy.onboard.notify import Notifier
from autonomy.onboard.participant import FleetParticipant
from autonomy.onboard.planner_worker import PlannerWorker
from autonomy.onboard.service import vehicle_model
from autonomy.onboard.session import Session, SessionHooks, open_link
from autonomy.onboard.state import Guidance, GuidanceSlot, Reported, VehicleStatus
from autonomy.trajectory import Trajectory
from autonomy.vehicle import UnicycleCommand
from autonomy.world import World
from busnet import SITL_CONFIG, Peer, endpoint, fleet_name, free_port, wait_for
from onboard_helpers import Run, free_udp_port
from vehicle_helpers import IN_SUN, make_city

QUIET = EventLog(Level.ERROR)


def city_config() -> OnboardConfig:
    return OnboardConfig(IN_SUN, make_city(), "udpin:127.0.0.1:0", ZenohSettings(SITL_CONFIG))


# ------------------------------------------------------------------ session

def test_session_connects_takes_off_and_ends_against_a_real_vehicle(tmp_path):
    run = Run.new(tmp_path, speedup=8.0)
    port = free_udp_port()
    config = load_config(run.config("onboard.yaml"), uav_id=1,
                         mavlink_url=f"udpin:127.0.0.1:{port}", speedup=run.speedup,
                         epoch_unix_s=run.epoch)
    vehicle = run.vehicle(1, port, tmp_path / "v1.tlog")
    link = open_link(config, tmp_path)
    idle, reports, airborne = [], [], []
    session = Session(config, link, now_s=run.sim_now_s, wall_s=time.monotonic, log=QUIET,
                      notifier=Notifier(environ={}), stop=threading.Event(),
                      hooks=SessionHooks(idle=idle.append, reports=reports.append,
                                         airborne=airborne.append))
    try:
        session.connect()
        assert session.heartbeat is not None and session.mode_name == "init"
        assert session.setup()
        assert len(airborne) == 1 and session.mode_name == "takeoff"
        rep = session.reported
        assert rep.up_m >= 0.95 * config.altitude_m
        start = config.scenario.uavs[1].start
        assert math.hypot(rep.east_m - start.east_m, rep.north_m - start.north_m) < 5.0
        assert idle and reports and session.battery_pct is not None
        assert session.on_ground is False and session.heartbeat.mode == FlightMode.GUIDED
        session.start_mission()
        assert not session.overridden(run.sim_now_s())
        status = session.status()
        assert status.reported is session.reported and status.mode_name == "mission"
        assert session.end_action(FlightMode.LOITER) is Result.ACCEPTED
        # The vehicle leaves GUIDED: after the grace time that reads as an override.
        deadline = time.monotonic() + 10.0
        overridden = False
        while not overridden and time.monotonic() < deadline:
            session.pump()
            overridden = session.overridden(run.sim_now_s())
            time.sleep(0.01)
        assert overridden
    finally:
        link.close()
        vehicle.stop()


# ------------------------------------------------------------------ participant

def test_participant_publishes_state_claims_and_visits_to_real_zenoh_peers():
    """Its own FleetBus (one per process), a bus_peer.py process as UAV 3 and a plain zenoh
    session that publishes a target and listens to everything."""
    import zenoh
    from fleet import codec, keys
    from fleet.bus import BusConfig, FleetBus, Handlers, UavRole
    from fleet.schema import Claim, TargetState, TrajectoryPoint, UavState, VisitEvent
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    now = lambda: time.time() - epoch  # noqa: E731
    config = city_config()
    scenario = config.scenario
    spec = scenario.uavs[0]
    recorded: list[tuple[int, float, float]] = []
    participant = FleetParticipant(config, World.from_scenario(scenario), vehicle_model(spec),
                                   spec.footprint_radius_m, log=QUIET, now_s=now,
                                   record_visit=lambda *v: recorded.append(v))
    heard: list[object] = []
    bus_config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=(),
                           visit_merge_gap_s=0.3)
    with FleetBus(bus_config, UavRole(IN_SUN), now_s=now,
                  handlers=Handlers(on_presence=participant.on_presence)) as bus:
        participant.attach(bus)
        peer = Peer(fleet, 3, epoch, connect=port)
        zconfig = zenoh.Config.from_file(str(SITL_CONFIG))
        zconfig.insert_json5("listen/endpoints", "[]")
        zconfig.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
        raw = zenoh.open(zconfig)
        try:
            peer.wait_ready()
            sub = raw.declare_subscriber(
                keys.uav_space(fleet, IN_SUN),
                lambda sample: heard.append(codec.decode(bytes(sample.payload.to_bytes()))))
            t0 = now()
            target = TargetState(0, t0, 600.0, 200.0, 0.0, 0.0,
                                 (TrajectoryPoint(t0 - 1.0, 600.0, 200.0),
                                  TrajectoryPoint(t0 + 100.0, 600.0, 200.0)))
            wait_for(lambda: (raw.put(keys.target_state(fleet, 0), codec.encode(target))
                              or participant.targets(now())) and participant.peers(now())
                     and participant.live_claims().get(3) == 3, 15.0, poll_s=0.2)
            [tv] = participant.targets(now())
            assert (tv.target_id, tv.east_m, tv.north_m) == (0, 600.0, 200.0)
            [pv] = participant.peers(now())
            assert pv.uav_id == 3 and pv.claim == 3

            t = now()
            over = Reported(t, 600.0, 210.0, 65.0, 0.0, 4.0, 0.0)
            guidance = Guidance(t, None, UnicycleCommand(), Mode.PURSUE, 0, 0, t + 12.0)
            flying = VehicleStatus(over, "mission", 80.0, True)
            # Again until heard: the subscriber's declaration reaches the bus asynchronously.
            wait_for(lambda: participant.publish_state(now(), flying, guidance, force=True)
                     or (any(isinstance(m, UavState) for m in heard)
                         and any(isinstance(m, Claim) for m in heard)), 10.0, poll_s=0.2)
            state = next(m for m in heard if isinstance(m, UavState))
            claim = next(m for m in heard if isinstance(m, Claim))
            assert state.battery_percent == 80.0 and state.mode.value == "mission"
            assert claim.target_id == 0 and claim.intercept_t_s == pytest.approx(t + 12.0)
            # Off the mission the claim is dropped, and that goes out at once.
            participant.publish_state(now(), VehicleStatus(over, "hold", 80.0, True),
                                      guidance)
            wait_for(lambda: any(isinstance(m, Claim) and m.target_id is None for m in heard),
                     10.0)

            participant.coverage(t, over)
            participant.coverage(t + 0.5, over)
            participant.coverage(t + 1.0, Reported(t + 1.0, 100.0, 100.0, 65.0, 0.0, 4.0, 0.0))
            assert recorded[0] == (0, t, t) and recorded[-1] == (0, t, t + 0.5)
            assert participant.visits_recorded == 1
            wait_for(lambda: any(isinstance(m, VisitEvent) and m.end_s == t + 0.5
                                 for m in heard), 10.0)
            assert participant.last_visit_ends()[0] == pytest.approx(t + 0.5)
            sub.undeclare()
        finally:
            raw.close()
            peer.stop()
        participant.detach()


# ------------------------------------------------------------------ control guard

def test_guard_sends_a_free_setpoint_as_is_and_slows_or_stops_one_into_a_building():
    config = city_config()
    scenario = config.scenario
    model = vehicle_model(scenario.uavs[0])
    world = World.from_scenario(scenario)
    slot = GuidanceSlot()
    sent: list[controller.Setpoint] = []
    guard = ControlGuard(config, world, model, slot, sent.append, QUIET)
    full = UnicycleCommand(model.max_speed_m_s, 0.0)
    slot.hold(Guidance(0.0, None, full, Mode.DECIDE, None, None, None))
    guard.control(1.0, None)
    assert sent == []                                   # no report: nothing to fly from
    # Far from any building, heading east at altitude: flown as the tracker says.
    guard.control(1.0, Reported(1.0, 100.0, 100.0, 65.0, 0.0, 0.0, 0.0))
    assert sent[-1].command == full and guard.guard_stops == guard.guard_slowdowns == 0
    # 10 m west of the 120 m tower, heading at it: not at full speed.
    guard.control(1.1, Reported(1.1, 390.0, 450.0, 65.0, 0.0, 0.0, 0.0))
    assert sent[-1].command.speed_m_s < model.max_speed_m_s
    assert guard.guard_stops + guard.guard_slowdowns == 1
    assert guard.command == sent[-1].command
    assert guard.setpoints == 2 and guard.max_setpoint_gap_s == pytest.approx(0.1)
    # A pending guidance takes over at its own time, not before.
    turn = UnicycleCommand(1.0, model.max_yaw_rate_rad_s)
    slot.offer(Guidance(5.0, None, turn, Mode.PURSUE, 0, 0, 9.0))
    guard.control(4.9, Reported(4.9, 100.0, 100.0, 65.0, 0.0, 0.0, 0.0))
    assert sent[-1].command == full
    guard.control(5.0, Reported(5.0, 100.0, 100.0, 65.0, 0.0, 0.0, 0.0))
    assert sent[-1].command.yaw_rate_rad_s == pytest.approx(model.max_yaw_rate_rad_s)


# ------------------------------------------------------------------ planner worker

class StillFleet:
    """The planner's FleetSource with a fixed fleet: one target, no peers, no visits yet."""

    def __init__(self, target: TargetView) -> None:
        self.target = target

    def attached(self) -> bool:
        return True

    def last_visit_ends(self) -> dict[int, float]:
        return {}

    def open_visit_ids(self) -> set[int]:
        return set()

    def live_claims(self) -> dict[int, int | None]:
        return {}

    def peers(self, t_s: float) -> tuple[PeerView, ...]:
        return ()

    def targets(self, t_s: float) -> list[TargetView]:
        return [self.target]


@pytest.mark.parametrize("plan_ahead", [True, False])
def test_planner_worker_decides_and_hands_guidance_over_at_its_planned_time(plan_ahead):
    config = city_config()
    scenario = config.scenario
    scenario = replace(scenario, planner=replace(scenario.planner, plan_ahead=plan_ahead))
    config = replace(config, scenario=scenario)
    spec = scenario.uavs[0]
    model = vehicle_model(spec)
    world = World.from_scenario(scenario)
    navigator = Navigator(spec.id, world, model, spec.footprint_radius_m, scenario.planner,
                          np.random.default_rng([0, spec.id]),
                          config=NavigatorConfig(deviation_tolerance_m=30.0))
    trajectory = Trajectory(0, np.array([0.0, 1000.0]), np.array([600.0, 600.0]),
                            np.array([200.0, 200.0]))
    clock = {"t": 10.0}
    rep = Reported(10.0, spec.start.east_m, spec.start.north_m, 65.0, 0.0, 0.0, 0.0)
    slot = GuidanceSlot()
    beats: list[float] = []
    stop = threading.Event()
    worker = PlannerWorker(config, navigator, vehicle=lambda: (rep, UnicycleCommand()),
                           fleet=StillFleet(TargetView(0, 600.0, 200.0, trajectory)),
                           slot=slot, now_s=lambda: clock["t"], wall_s=time.monotonic,
                           log=QUIET, stop=stop, beat=lambda: beats.append(time.monotonic()))
    worker.plan_once()
    hold, chosen = slot.current, slot.pending
    assert chosen.from_s >= 10.0 + config.control.planning_lead_min_s
    assert chosen.nn == 0 and chosen.claim == 0 and chosen.plan is not None
    if plan_ahead:
        # A decision never stops the vehicle: what it flew goes on until the plan takes over.
        assert hold is None
    else:
        # The paper's timing: hover at once, the chosen plan from the planned-for time on.
        assert hold.from_s == 10.0 and hold.command == UnicycleCommand() and hold.claim is None
        assert slot.take(chosen.from_s - 0.01) is hold
    assert slot.take(chosen.from_s) is chosen and slot.pending is None
    assert worker.updates == 1
    # As a thread: planning while started, the watchdog beaten, gone when stopped.
    worker.start()
    wait_for(lambda: worker.updates >= 3, 30.0)
    worker.pause()
    stop.set()
    worker.join(timeout_s=10.0)
    assert not worker._thread.is_alive() and beats
