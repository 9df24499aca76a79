"""FleetBus over real zenoh sessions on 127.0.0.1 (multicast scouting off): delivery, late
joiners, counted rejection of bad payloads, configuration errors."""

from __future__ import annotations

import json
import socket
import time
from collections import Counter

import pytest
import zenoh

from autonomy.coverage import Visit
from busnet import REPO, SITL_CONFIG, Peer, endpoint, fleet_name, free_port, wait_for
from fleet import codec, keys
from fleet.bus import (BusConfig, BusConfigError, FleetBus, Handlers, ObserverRole,
                       TargetEmulatorRole, UavRole)
from fleet.codec import RejectReason
from fleet.schema import Claim, TargetState, TrajectoryPoint, UavMode, UavState, VisitEvent


def raw_session(port: int) -> zenoh.Session:
    """A plain zenoh session (not a FleetBus) that can put any bytes on any key."""
    config = zenoh.Config.from_file(str(SITL_CONFIG))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    return zenoh.open(config)


def wait_subscribed(session: zenoh.Session, key: str) -> None:
    """Until a subscriber for `key` is known to `session` (declarations travel too)."""
    publisher = session.declare_publisher(key)
    try:
        wait_for(lambda: publisher.matching_status.matching, 5.0)
    finally:
        publisher.undeclare()


def uav_state(uav_id: int, t_s: float) -> UavState:
    return UavState(uav_id, t_s, 1.0, 2.0, 65.0, 0.3, 10.0, 2.0e5, 55.0, UavMode.MISSION, False)


def test_bad_payloads_are_counted_by_reason_and_never_break_the_subscriber():
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    now = lambda: time.time() - epoch  # noqa: E731
    states: list[UavState] = []
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, ObserverRole(), now_s=now,
                  handlers=Handlers(on_uav_state=states.append)) as bus:
        raw = raw_session(port)
        try:
            wait_subscribed(raw, keys.uav_state(fleet, 3))
            good = codec.encode(uav_state(3, now()))
            wire = json.loads(good)
            sent = [
                (keys.uav_state(fleet, 3), b"\x00\xff garbage", RejectReason.MALFORMED),
                (keys.uav_state(fleet, 3), b"{}", RejectReason.MALFORMED),
                (keys.uav_state(fleet, 3), good.replace(b'"east_m":1.0', b'"east_m":NaN'),
                 RejectReason.MALFORMED),
                (keys.uav_state(fleet, 3), json.dumps(wire | {"v": 99}).encode(),
                 RejectReason.UNKNOWN_VERSION),
                (keys.uav_state(fleet, 3), json.dumps(wire | {"type": "x"}).encode(),
                 RejectReason.UNKNOWN_TYPE),
                (keys.uav_state(fleet, 3), json.dumps(wire | {"battery_percent": -5}).encode(),
                 RejectReason.INVALID),
                (keys.uav_state(fleet, 3), b" " * (codec.MAX_PAYLOAD_BYTES + 1),
                 RejectReason.OVERSIZED),
                (keys.uav_state(fleet, 4), good, RejectReason.SPOOFED),
                (keys.claim(fleet, 3), good, RejectReason.KIND_MISMATCH),
                (f"sunpatrol/{fleet}/uav/3/telemetry", good, RejectReason.BAD_KEY),
                (keys.uav_state(fleet, 3), codec.encode(uav_state(3, now() - 60.0)),
                 RejectReason.STALE),
                (keys.uav_state(fleet, 3), codec.encode(uav_state(3, now() + 60.0)),
                 RejectReason.FUTURE),
                (keys.visit(fleet, 3, 1), codec.encode(VisitEvent(3, 1, 0.0, now() + 60.0)),
                 RejectReason.FUTURE),
            ]
            for key, data, _ in sent:
                # BLOCK: the big one must not make zenoh drop the next ones on the way out.
                raw.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
            expected = Counter(reason for _, _, reason in sent)
            try:
                wait_for(lambda: bus.rejection_counter.total >= sum(expected.values()), 5.0)
            except AssertionError:
                raise AssertionError(f"counted {bus.rejections()}, sent {expected}") from None
            # ...and the subscriber still takes good samples afterwards.
            raw.put(keys.uav_state(fleet, 3), codec.encode(uav_state(3, now())))
            wait_for(lambda: len(states) == 1, 5.0)
            counts = bus.rejections()
            assert {r: n for r, n in counts.items() if n} == dict(expected)
            assert "uav 3 on uav 4" in bus.rejection_counter.last_detail(RejectReason.SPOOFED)
            assert bus.ledger.target_ids == ()
        finally:
            raw.close()


def test_a_raising_application_callback_is_counted_and_the_bus_carries_on():
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    now = lambda: time.time() - epoch  # noqa: E731
    seen: list[float] = []

    def fragile(state: UavState) -> None:
        seen.append(state.t_s)
        if len(seen) == 1:
            raise RuntimeError("application bug")

    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, ObserverRole(), now_s=now, handlers=Handlers(on_uav_state=fragile)) \
            as bus:
        raw = raw_session(port)
        try:
            wait_subscribed(raw, keys.uav_state(fleet, 5))
            for _ in range(2):
                raw.put(keys.uav_state(fleet, 5), codec.encode(uav_state(5, now())))
                time.sleep(0.05)
            wait_for(lambda: len(seen) == 2, 5.0)
            assert bus.rejections()[RejectReason.HANDLER_ERROR] == 1
            assert bus.uav_states()[5].t_s == seen[-1]
        finally:
            raw.close()


def test_live_delivery_and_late_joiner_gets_state_claims_and_relayed_visits():
    """UAV 5 (listening) and UAV 6 (connecting to 5) fly; 6 reports visits and exits. A late
    joiner then gets 5's current state and claim, and 6's visits from 5's record."""
    # Mission time is ~100 s at the start, so the visits below lie in the past.
    fleet, port, epoch = fleet_name(), free_port(), time.time() - 100.0
    uav5 = Peer(fleet, 5, epoch, listen=port, visits=("1:2.0:4.0",))
    uav6 = None
    try:
        uav5.wait_ready()
        uav6 = Peer(fleet, 6, epoch, connect=port, visits=("1:10.0:12.5", "2:3.0:4.0"),
                    exit_after_s=1.5)
        uav6.wait_ready()
        assert uav6.proc.wait(timeout=15) == 0
        # uav5 prints a LEDGER line per change; it must have taken in 6's two targets.
        uav5.wait_line(lambda line: line == "LEDGER 2 3", 5.0)
        config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(), connect=(endpoint(port),))
        with FleetBus(config, ObserverRole(), now_s=lambda: time.time() - epoch) as bus:
            wait_for(lambda: 5 in bus.alive_uavs(), 5.0)
            assert bus.alive_uavs() == {5}
            # Seeing 5's token appear, the bus asks 5 for what it knows: no sync() needed.
            wait_for(lambda: bus.ledger.visits(2) == (Visit(3.0, 4.0),), 3.0)
            assert bus.ledger.visits(1) == (Visit(2.0, 4.0), Visit(10.0, 12.5))
            assert bus.claims()[5].target_id == 5
            # An explicit sync gets the same again and changes nothing: history is idempotent.
            ledger = bus.ledger
            assert bus.sync(timeout_s=1.0) >= 4   # state, claim, two visit logs
            assert bus.uav_states()[5].uav_id == 5
            assert bus.ledger == ledger
            assert sum(bus.rejections().values()) == 0
    finally:
        uav5.stop()
        if uav6 is not None:
            uav6.stop()


def test_target_emulator_serves_latest_target_state_to_late_joiners():
    fleet, port = fleet_name(), free_port()
    clock = [100.0]
    traj = (TrajectoryPoint(100.0, 0.0, 0.0), TrajectoryPoint(150.0, 50.0, 0.0))
    with FleetBus(BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=()),
                  TargetEmulatorRole(), now_s=lambda: clock[0]) as bus:
        for t in (99.0, 100.0):
            bus.publish_target_state(TargetState(7, t, 0.0, 0.0, 1.0, 0.0, traj))
        with pytest.raises(ValueError):
            bus.publish_state(uav_state(1, 100.0))
        raw = raw_session(port)
        try:
            wait_for(lambda: raw.info.peers_zid(), 5.0)
            replies = [r.ok for r in raw.get(keys.target_space(fleet), timeout=2.0) if r.ok]
        finally:
            raw.close()
    assert [str(s.key_expr) for s in replies] == [keys.target_state(fleet, 7)]
    got = codec.admit(fleet, str(replies[0].key_expr), replies[0].payload.to_bytes(), 100.0)
    assert got.t_s == 100.0 and got.trajectory == traj


def test_uav_may_publish_only_as_itself_and_one_bus_per_process(tmp_path):
    config = BusConfig(SITL_CONFIG, fleet=fleet_name(), listen=(endpoint(free_port()),),
                       connect=())
    with FleetBus(config, UavRole(2), now_s=lambda: 0.0) as bus:
        bus.publish_state(uav_state(2, 0.0))
        bus.publish_claim(Claim(2, 0.0, None, None))
        with pytest.raises(ValueError):
            bus.publish_state(uav_state(3, 0.0))
        with pytest.raises(ValueError):
            bus.publish_visit(VisitEvent(3, 1, 0.0, 0.0))
        with pytest.raises(ValueError):
            bus.publish_state(uav_state(2, float("nan")))
        with pytest.raises(RuntimeError, match="already open"):
            with FleetBus(config, ObserverRole(), now_s=lambda: 0.0):
                pass
        # Own samples come back through the same checks as anyone else's.
        wait_for(lambda: 2 in bus.uav_states(), 5.0)
    with FleetBus(config, ObserverRole(), now_s=lambda: 0.0):
        pass   # the slot is free again after close


def test_bad_zenoh_config_files_give_a_clear_error(tmp_path):
    missing = BusConfig(tmp_path / "nope.json5")
    with pytest.raises(BusConfigError, match="not found"):
        FleetBus(missing, ObserverRole(), now_s=lambda: 0.0).__enter__()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', transport: { link: { tx: { lease: 'soon' } } } }")
    with pytest.raises(BusConfigError, match="not a valid zenoh configuration"):
        FleetBus(BusConfig(bad), ObserverRole(), now_s=lambda: 0.0).__enter__()
    garbage = tmp_path / "garbage.json5"
    garbage.write_text("{{{")
    with pytest.raises(BusConfigError):
        BusConfig(garbage).zenoh_config()
    with pytest.raises(ValueError):
        FleetBus(BusConfig(SITL_CONFIG, fleet="a/b"), ObserverRole(), now_s=lambda: 0.0)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = BusConfig(SITL_CONFIG, listen=(endpoint(taken.getsockname()[1]),), connect=())
        with pytest.raises(BusConfigError, match="Address already in use"):
            FleetBus(busy, ObserverRole(), now_s=lambda: 0.0).__enter__()
    with FleetBus(BusConfig(SITL_CONFIG, listen=(endpoint(free_port()),), connect=()),
                  ObserverRole(), now_s=lambda: 0.0):
        pass   # the failed opens above left the one-per-process slot free


@pytest.mark.parametrize("name", ["sitl-peer.json5", "multi-host-peer.json5",
                                  "router-client.json5", "router.json5"])
def test_shipped_zenoh_configs_load_with_multicast_off_and_a_flight_lease(name):
    config = BusConfig(REPO / "config" / "zenoh" / name).zenoh_config()
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(config.get_json("mode")) in ("peer", "client", "router")


def test_conflicting_claims_are_counted_and_resolved_among_live_uavs():
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    now = lambda: time.time() - epoch  # noqa: E731 - reads `epoch` late: the test moves it
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, UavRole(1), now_s=now) as bus:
        raw = raw_session(port)
        try:
            tokens = [raw.liveliness().declare_token(keys.alive_uav(fleet, u)) for u in (3, 4)]
            wait_for(lambda: bus.alive_uavs() == {1, 3, 4}, 5.0)
            wait_subscribed(raw, keys.claim(fleet, 3))
            t = now()
            bus.publish_claim(Claim(1, t, 7, t + 50.0))
            for uav in (4, 3):
                raw.put(keys.claim(fleet, uav), codec.encode(Claim(uav, t, 7, t + 20.0)),
                        congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: len(bus.claims()) == 3, 5.0)
            assert bus.claim_conflicts == 2
            resolution = bus.claim_resolution()
            assert resolution.holder(7) == 3          # same intercept as 4: lower id wins
            assert resolution.lost(1) and resolution.lost(4)
            # UAV 3 dies: its claim no longer holds the target.
            tokens[0].undeclare()
            wait_for(lambda: 3 not in bus.alive_uavs(), 5.0)
            assert bus.claim_resolution().holder(7) == 4
            # Claims not republished within max_age_s lapse even from live UAVs.
            epoch -= bus.config.freshness.max_age_s + 1.0
            assert bus.claim_resolution().winners == {}
        finally:
            raw.close()


def test_ids_beyond_the_configured_capacity_are_refused_not_stored():
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    now = lambda: time.time() - epoch  # noqa: E731
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=(),
                       max_uavs=2, max_targets=1)
    with FleetBus(config, ObserverRole(), now_s=now) as bus:
        raw = raw_session(port)
        try:
            wait_subscribed(raw, keys.uav_state(fleet, 1))
            block = zenoh.CongestionControl.BLOCK
            for uav in (1, 2, 3):
                raw.put(keys.uav_state(fleet, uav), codec.encode(uav_state(uav, now())),
                        congestion_control=block)
            for target in (1, 2):
                raw.put(keys.visit(fleet, 1, target), codec.encode(VisitEvent(1, target, 0, 1)),
                        congestion_control=block)
            tokens = [raw.liveliness().declare_token(keys.alive_uav(fleet, u)) for u in (1, 2, 3)]
            wait_for(lambda: bus.rejections()[RejectReason.OVER_CAPACITY] == 3, 5.0)
            assert set(bus.uav_states()) == {1, 2}
            assert bus.ledger.target_ids == (1,)
            assert len(bus.alive_uavs()) == 2
            # Known ids still update.
            raw.put(keys.uav_state(fleet, 1), codec.encode(uav_state(1, now() + 0.5)),
                    congestion_control=block)
            wait_for(lambda: bus.uav_states()[1].t_s > bus.uav_states()[2].t_s, 5.0)
            del tokens
        finally:
            raw.close()
