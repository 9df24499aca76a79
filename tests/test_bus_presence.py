"""Presence by liveliness tokens, with real peer processes on loopback (kill -9, SIGSTOP)."""

from __future__ import annotations

import signal
import time


from busnet import SITL_CONFIG, Peer, endpoint, fleet_name, free_port, wait_for
from fleet.bus import BusConfig, FleetBus, Handlers, ObserverRole

LEASE_S = 3.0   # transport.link.tx.lease of config/zenoh/sitl-peer.json5
SLACK_S = 1.0   # the "within the lease + 1 s"


def test_dead_or_hung_uav_leaves_within_the_lease_and_a_resumed_one_rejoins():
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    events: list[tuple[float, int, bool]] = []
    handlers = Handlers(on_presence=lambda uav, alive: events.append(
        (time.monotonic(), uav, alive)))
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, ObserverRole(), now_s=lambda: time.time() - epoch,
                  handlers=handlers) as bus:
        killed = Peer(fleet, 1, epoch, connect=port)
        hung = Peer(fleet, 2, epoch, connect=port, visits=("6:0.0:0.5",))
        try:
            killed.wait_ready()
            hung.wait_ready()
            wait_for(lambda: bus.alive_uavs() == {1, 2}, 10.0)
            wait_for(lambda: set(bus.uav_states()) == {1, 2}, 5.0)

            t0 = time.monotonic()
            killed.signal(signal.SIGKILL)
            kill_detect_s = wait_for(lambda: 1 not in bus.alive_uavs(), LEASE_S + SLACK_S)

            t0 = time.monotonic()
            hung.signal(signal.SIGSTOP)
            stop_detect_s = wait_for(lambda: 2 not in bus.alive_uavs(), LEASE_S + SLACK_S + 0.5)
            # A hung process keeps its socket open: only the lease can tell, so not sooner
            # than about one lease minus one keep-alive period.
            assert stop_detect_s > LEASE_S * 0.5, stop_detect_s
            assert stop_detect_s <= LEASE_S + SLACK_S, stop_detect_s
            assert [e[1:] for e in events if e[0] >= t0] == [(2, False)]

            hung.signal(signal.SIGCONT)
            rejoin_s = wait_for(lambda: 2 in bus.alive_uavs(), 10.0)
            wait_for(lambda: bus.uav_states()[2].t_s > time.time() - epoch - 1.0, 5.0)
            assert bus.alive_uavs() == {2}
            # It re-announces its visit after resuming: still one visit on record.
            assert len(bus.ledger.visits(6)) == 1
            assert sum(bus.rejections().values()) == 0
            print(f"\npresence: kill -9 detected in {kill_detect_s:.3f} s, SIGSTOP in "
                  f"{stop_detect_s:.3f} s (lease {LEASE_S} s), SIGCONT rejoined in "
                  f"{rejoin_s:.3f} s")
        finally:
            killed.stop()
            hung.stop()


def test_a_stopped_service_leaves_at_once():
    fleet, port, epoch = fleet_name(), free_port(), time.time()
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, ObserverRole(), now_s=lambda: time.time() - epoch) as bus:
        peer = Peer(fleet, 4, epoch, connect=port)
        try:
            peer.wait_ready()
            wait_for(lambda: bus.alive_uavs() == {4}, 10.0)
            peer.signal(signal.SIGTERM)
            assert peer.proc.wait(timeout=10) == 0
            # Undeclared on the way out: well under the lease.
            assert wait_for(lambda: not bus.alive_uavs(), LEASE_S) < LEASE_S / 2
        finally:
            peer.stop()
