"""A network partition between two UAVs and its healing, on loopback through a TCP relay
that stops forwarding (so only zenoh's lease can tell): presence drops on both sides, and
after healing the views converge with no visit counted twice."""

from __future__ import annotations

import time

from autonomy.coverage import Visit
from busnet import PartitionProxy, Peer, endpoint, fleet_name, free_port, wait_for
from fleet.bus import BusConfig, FleetBus, UavRole
from fleet.schema import VisitEvent

LEASE_S = 3.0
CONVERGE_GOAL_S = 5.0     # issue 7: views converge within 5 s of healing

# Gossip off: UAV 2 must reach UAV 1 only through the relay, never learn its real port.
NO_GOSSIP_PEER = """{
  mode: "peer",
  listen: { endpoints: [], exit_on_failure: true },
  connect: { endpoints: [], timeout_ms: -1, exit_on_failure: false,
             retry: { period_init_ms: 250, period_max_ms: 500, period_increase_factor: 2 } },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  transport: { link: { tx: { lease: 3000, keep_alive: 4 } } },
}"""


def test_partition_heals_into_one_view_without_double_counting(tmp_path):
    config_file = tmp_path / "peer.json5"
    config_file.write_text(NO_GOSSIP_PEER)
    fleet, port = fleet_name(), free_port()
    epoch = time.time() - 100.0   # mission time ~100 s: the visits below are in the past
    config = BusConfig(config_file, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, UavRole(1), now_s=lambda: time.time() - epoch) as bus:
        proxy = PartitionProxy(port)
        uav2 = Peer(fleet, 2, epoch, connect=proxy.port, visits=("3:1.0:2.0",),
                    config=config_file)
        try:
            uav2.wait_ready()
            wait_for(lambda: bus.alive_uavs() == {1, 2}, 10.0)
            wait_for(lambda: bus.ledger.visits(3) == (Visit(1.0, 2.0),), 5.0)
            bus.publish_visit(VisitEvent(1, 4, 10.0, 11.0))
            uav2.wait_line(lambda line: line == "LEDGER 2 2", 5.0)

            proxy.cut()
            lost_s = wait_for(lambda: bus.alive_uavs() == {1}, LEASE_S + 1.5)
            # Visits made on this side during the partition...
            bus.publish_visit(VisitEvent(1, 4, 60.0, 61.0))
            bus.publish_visit(VisitEvent(1, 5, 62.0, 63.0))
            time.sleep(1.0)
            proxy.heal()
            healed = time.monotonic()
            rejoin_s = wait_for(lambda: 2 in bus.alive_uavs(), CONVERGE_GOAL_S)
            # ...reach the other side after healing: 3 targets, 4 intervals in its record.
            uav2.wait_line(lambda line: line == "LEDGER 3 4", CONVERGE_GOAL_S)
            converge_s = time.monotonic() - healed
            assert converge_s <= CONVERGE_GOAL_S
            # The other side re-announced its visit: still exactly one on record here.
            wait_for(lambda: bus.uav_states()[2].t_s > time.time() - epoch - 1.0, 5.0)
            assert bus.ledger.visits(3) == (Visit(1.0, 2.0),)
            assert bus.ledger.visits(4) == (Visit(10.0, 11.0), Visit(60.0, 61.0))
            assert sum(bus.rejections().values()) == 0
            print(f"\npartition: loss seen after {lost_s:.2f} s (lease {LEASE_S} s); after "
                  f"healing, rejoined in {rejoin_s:.2f} s, other side converged in "
                  f"{converge_s:.2f} s")
        finally:
            uav2.stop()
            proxy.close()
