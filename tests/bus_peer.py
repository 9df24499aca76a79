"""A stand-in onboard service for fleet-bus tests: joins the bus as one UAV and publishes.

Run as a separate process (so presence can be tested with kill -9 / SIGSTOP):
    python tests/bus_peer.py --config F --fleet NAME --uav-id N --epoch T [--listen EP]
        [--connect EP] [--visit TARGET:START:END ...] [--exit-after S]
Prints `READY` once its session and token are up, then one `LEDGER <targets> <intervals>`
line whenever its visit record grows. Exits 0 on SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from fleet.bus import BusConfig, FleetBus, Handlers, UavRole
from fleet.schema import Claim, UavMode, UavState, VisitEvent
from fleet.visits import VisitLedger


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--fleet", required=True)
    p.add_argument("--uav-id", type=int, required=True)
    p.add_argument("--epoch", type=float, required=True, help="wall time of mission t=0")
    p.add_argument("--listen", action="append")
    p.add_argument("--connect", action="append")
    p.add_argument("--visit", action="append", default=[])
    p.add_argument("--rate-hz", type=float, default=5.0)
    p.add_argument("--exit-after", type=float)
    args = p.parse_args()

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    out_lock = threading.Lock()

    def say(line: str) -> None:
        with out_lock:
            print(line, flush=True)

    def now_s() -> float:
        return time.time() - args.epoch

    config = BusConfig(args.config, fleet=args.fleet,
                       listen=tuple(args.listen or ()),
                       connect=tuple(args.connect or ()))
    visits = [VisitEvent(args.uav_id, int(t), float(a), float(b))
              for t, a, b in (v.split(":") for v in args.visit)]
    def on_ledger(ledger: VisitLedger) -> None:
        say(f"LEDGER {len(ledger.target_ids)} "
            f"{sum(len(ledger.visits(t)) for t in ledger.target_ids)}")

    with FleetBus(config, UavRole(args.uav_id), now_s=now_s,
                  handlers=Handlers(on_ledger=on_ledger)) as bus:
        say("READY")
        started = time.monotonic()
        k = 0
        while not stop.is_set():
            t = now_s()
            bus.publish_state(UavState(args.uav_id, t, 10.0 * args.uav_id, 5.0, 65.0, 0.5,
                                       10.2, 3.0e5, 83.0, UavMode.MISSION, k % 2 == 0))
            bus.publish_claim(Claim(args.uav_id, t, args.uav_id, t + 30.0))
            for v in visits:
                bus.publish_visit(v)
            k += 1
            if args.exit_after is not None and time.monotonic() - started > args.exit_after:
                break
            stop.wait(1.0 / args.rate_hz)
    return 0


if __name__ == "__main__":
    sys.exit(main())
