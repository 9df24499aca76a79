"""Fleet-bus figures for docs/performance.md (run by hand, not collected by pytest):

    /tmp/venv/bin/python tests/bench_bus.py [--trials 5] [--seconds 10] [--uavs 10]

Prints codec cost per message, state delivery latency between two processes on loopback, and
presence-loss detection times after kill -9 and SIGSTOP (lease of config/zenoh/sitl-peer.json5).
"""

from __future__ import annotations

import argparse
import signal
import statistics
import time
import timeit

import numpy as np

# Run as a script, Python puts this folder first on the path, so the test helpers import.
from busnet import SITL_CONFIG, Peer, endpoint, fleet_name, free_port, wait_for  # noqa: E402
from fleet import codec  # noqa: E402
from fleet.bus import BusConfig, FleetBus, Handlers, ObserverRole  # noqa: E402
from fleet.schema import (TargetState, TrajectoryPoint, UavMode, UavState,  # noqa: E402
                          VisitEvent)


def bench_codec() -> None:
    state = UavState(3, 123.456, 1234.5, -876.25, 65.0, 1.2345, 10.21, 312345.6, 86.7,
                     UavMode.MISSION, True)
    target = TargetState(2, 100.0, 10.0, 20.0, 1.5, -0.5, tuple(
        TrajectoryPoint(100.0 + k, 10.0 + 1.5 * k, 20.0 - 0.5 * k) for k in range(200)))
    visit = VisitEvent(3, 2, 100.0, 112.5)
    for name, payload, n in (("uav_state", state, 20000), ("visit", visit, 20000),
                             ("target_state (200 pts)", target, 500)):
        data = codec.encode(payload)
        enc = timeit.timeit(lambda: codec.encode(payload), number=n) / n
        dec = timeit.timeit(lambda: codec.decode(data), number=n) / n
        print(f"codec {name}: {len(data)} B, encode {enc * 1e6:.1f} us, "
              f"decode+validate {dec * 1e6:.1f} us")


def bench_latency(seconds: float, uavs: int, rate_hz: float) -> None:
    fleet, port = fleet_name(), free_port()
    lags: list[float] = []
    # Epoch 0: the peers stamp t_s with their wall clock, so receive time - t_s is the latency.
    handlers = Handlers(on_uav_state=lambda s: lags.append(time.time() - s.t_s))
    config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
    with FleetBus(config, ObserverRole(), now_s=time.time, handlers=handlers) as bus:
        peers = [Peer(fleet, k, 0.0, connect=port, rate_hz=rate_hz) for k in range(1, uavs + 1)]
        try:
            for peer in peers:
                peer.wait_ready()
            wait_for(lambda: len(bus.alive_uavs()) == uavs, 20.0)
            time.sleep(1.0)
            lags.clear()
            time.sleep(seconds)
        finally:
            for peer in peers:
                peer.stop()
    ms = np.array(lags) * 1e3
    print(f"state delivery, {uavs} UAV processes -> 1 observer on loopback, {rate_hz:g} Hz each "
          f"x {seconds:.0f} s: n={len(ms)}, p50 {np.percentile(ms, 50):.2f} ms, "
          f"p99 {np.percentile(ms, 99):.2f} ms, max {ms.max():.2f} ms")


def bench_presence(trials: int) -> None:
    kill_s, stop_s = [], []
    for _ in range(trials):
        fleet, port = fleet_name(), free_port()
        config = BusConfig(SITL_CONFIG, fleet=fleet, listen=(endpoint(port),), connect=())
        with FleetBus(config, ObserverRole(), now_s=time.time) as bus:
            for sig, out in ((signal.SIGKILL, kill_s), (signal.SIGSTOP, stop_s)):
                peer = Peer(fleet, 1, 0.0, connect=port)
                try:
                    peer.wait_ready()
                    wait_for(lambda: bus.alive_uavs() == {1}, 10.0)
                    time.sleep(0.5)
                    peer.signal(sig)
                    out.append(wait_for(lambda: not bus.alive_uavs(), 10.0, poll_s=0.005))
                finally:
                    peer.stop()
    for name, xs in (("kill -9", kill_s), ("SIGSTOP", stop_s)):
        print(f"presence loss after {name}, lease 3 s, {trials} trials: "
              f"median {statistics.median(xs):.3f} s, min {min(xs):.3f} s, "
              f"max {max(xs):.3f} s")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--uavs", type=int, default=10)
    args = p.parse_args()
    bench_codec()
    bench_latency(args.seconds, 1, 20.0)
    bench_latency(args.seconds, args.uavs, 5.0)
    bench_presence(args.trials)


if __name__ == "__main__":
    main()
