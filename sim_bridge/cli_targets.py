"""`sunpatrol targets`: the ground-target emulator on the fleet bus (docs/fleet.md)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from autonomy.errors import UserError

HELP = ("Run the ground-target emulator: publishes target state and predicted trajectories "
        "on the fleet bus.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario YAML")
    parser.add_argument("--zenoh-config", required=True, type=Path, metavar="FILE",
                        help="zenoh json5 configuration (e.g. config/zenoh/sitl-peer.json5)")
    parser.add_argument("--fleet", default="default", metavar="NAME",
                        help="fleet name: the key-space segment the run's processes share "
                             "(default 'default')")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="zenoh listen endpoint, e.g. tcp/127.0.0.1:7447, replacing the "
                             "file's list; repeatable")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="zenoh connect endpoint, replacing the file's list; repeatable")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="K",
                        help="sim seconds per wall second, shared by the run (default 1)")
    parser.add_argument("--epoch", type=float, metavar="T",
                        help="Unix time at which sim time is 0, shared by the run "
                             "(default: now)")
    parser.add_argument("--rate", type=float, default=2.0, metavar="HZ",
                        help="publications per sim second of each target (default 2)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="exit when sim time reaches S (default: run until SIGTERM/SIGINT)")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.speedup) and 0.0 < args.speedup <= 10000.0):
        raise UserError(f"--speedup must be in (0, 10000], got {args.speedup}")
    if args.epoch is not None and not (math.isfinite(args.epoch) and args.epoch >= 0.0):
        raise UserError(f"--epoch must be a Unix time, got {args.epoch}")
    if not (math.isfinite(args.rate) and 0.0 < args.rate <= 100.0):
        raise UserError(f"--rate must be in (0, 100] Hz, got {args.rate}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UserError(f"--duration must be positive, got {args.duration}")
    if not args.zenoh_config.is_file():
        raise UserError(f"--zenoh-config {args.zenoh_config}: file not found")
    from autonomy.scenario_load import load_scenario
    from fleet.keys import check_fleet_name
    from sim_bridge.targets import TargetsConfig, main

    try:
        check_fleet_name(args.fleet)
    except ValueError as exc:
        raise UserError(f"--fleet: {exc}") from None
    config = TargetsConfig(
        scenario=load_scenario(args.scenario), zenoh_config_file=args.zenoh_config,
        fleet=args.fleet, listen=tuple(args.listen) if args.listen else None,
        connect=tuple(args.connect) if args.connect else None, speedup=args.speedup,
        epoch_unix_s=args.epoch, rate_hz=args.rate, duration_s=args.duration)
    return main(config)
