"""`sunpatrol record`: the fleet recorder on its own (the `sunpatrol sim` launcher starts it;
a ground station can run it against a real fleet). Writes a run directory (docs/outputs.md)
from the vehicles' GCS MAVLink links and the fleet bus."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from autonomy.errors import UserError

HELP = ("Record a fleet (vehicles' GCS MAVLink links + the zenoh fleet bus) into a run "
        "directory with report and plots.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario YAML")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="run directory to write")
    parser.add_argument("--gcs", required=True, metavar="udpin:HOST:PORT",
                        help="UDP address every vehicle's GCS link sends telemetry to")
    parser.add_argument("--zenoh-config", required=True, type=Path, metavar="FILE",
                        help="zenoh json5 configuration")
    parser.add_argument("--fleet", default="default", metavar="NAME", help="fleet name")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="zenoh listen endpoint (replaces the file's); repeatable")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="zenoh connect endpoint (replaces the file's); repeatable")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="K",
                        help="sim seconds per wall second, shared by the run (default 1)")
    parser.add_argument("--epoch", type=float, metavar="T",
                        help="Unix time at which sim time is 0, shared by the run "
                             "(default: now)")
    parser.add_argument("--seed", type=int, help="seed to record as the run's (default: the "
                                                 "scenario's)")
    parser.add_argument("--dt", type=float, default=0.25, metavar="S",
                        help="track row period in sim seconds (default 0.25)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--resume", action="store_true",
                        help="DIR holds this run's partial recording (a restart): keep its "
                             "rows and go on after them instead of starting over")


def parse_udpin(url: str) -> tuple[str, int]:
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme != "udpin" or not host or not port.isdigit() or not 0 < int(port) <= 65535:
        raise UserError(f"--gcs {url!r}: expected udpin:HOST:PORT")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.speedup) and 0.0 < args.speedup <= 10000.0):
        raise UserError(f"--speedup must be in (0, 10000], got {args.speedup}")
    if args.epoch is not None and not (math.isfinite(args.epoch) and args.epoch >= 0.0):
        raise UserError(f"--epoch must be a Unix time, got {args.epoch}")
    if not (math.isfinite(args.dt) and 0.0 < args.dt <= 1.0):
        raise UserError(f"--dt must be in (0, 1] s, got {args.dt}")
    if not args.zenoh_config.is_file():
        raise UserError(f"--zenoh-config {args.zenoh_config}: file not found")
    host, port = parse_udpin(args.gcs)
    import dataclasses

    from autonomy.mission import check_time_step
    from autonomy.scenario_load import load_scenario
    from fleet.bus import BusConfig
    from fleet.keys import check_fleet_name
    from fleet.recorder import RecorderConfig, main

    try:
        check_fleet_name(args.fleet)
    except ValueError as exc:
        raise UserError(f"--fleet: {exc}") from None
    scenario = load_scenario(args.scenario)
    try:
        check_time_step(scenario.duration_s, args.dt)
    except ValueError as exc:
        raise UserError(f"--dt: {exc}") from None
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    bus = BusConfig(args.zenoh_config, fleet=args.fleet,
                    listen=tuple(args.listen) if args.listen else None,
                    connect=tuple(args.connect) if args.connect else None)
    return main(RecorderConfig(
        scenario=scenario, out_dir=args.out, gcs_host=host, gcs_port=port, bus=bus,
        epoch_unix_s=args.epoch if args.epoch is not None else time.time(),
        speedup=args.speedup, dt_s=args.dt, scenario_file=str(args.scenario),
        plots=not args.no_plots, resume=args.resume))
