"""`sunpatrol onboard`: the onboard autonomy service of one UAV (docs/onboard.md)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from autonomy.errors import UserError

HELP = ("Run the onboard autonomy service of one UAV: MAVLink to its autopilot, fleet state "
        "over zenoh.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, metavar="FILE",
                        help="service config YAML (e.g. config/onboard.yaml)")
    parser.add_argument("--uav-id", required=True, type=int, metavar="N",
                        help="this UAV's id in the scenario (and on the fleet bus)")
    parser.add_argument("--mavlink", required=True, metavar="URL",
                        help="link to the autopilot as pymavlink writes it: udpin:HOST:PORT, "
                             "udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE",
                        help="zenoh json5 configuration, replacing the config file's")
    parser.add_argument("--fleet", metavar="NAME", help="fleet name, replacing the config's")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="zenoh listen endpoint, replacing the zenoh file's; repeatable")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="zenoh connect endpoint, replacing the zenoh file's; repeatable")
    parser.add_argument("--epoch", type=float, metavar="T",
                        help="Unix time at which mission time is 0, shared by the run "
                             "(default: now)")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="K",
                        help="sim seconds per wall second, shared by the run (default 1: a "
                             "real vehicle)")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.speedup) and 0.0 < args.speedup <= 1000.0):
        raise UserError(f"--speedup must be in (0, 1000], got {args.speedup}")
    if args.epoch is not None and not (math.isfinite(args.epoch) and args.epoch >= 0.0):
        raise UserError(f"--epoch must be a Unix time, got {args.epoch}")
    if args.uav_id < 0:
        raise UserError(f"--uav-id must be >= 0, got {args.uav_id}")
    from autonomy.onboard.config import load_config
    from autonomy.onboard.mavlink_link import check_url
    from autonomy.onboard.service import main

    check_url(args.mavlink)
    config = load_config(args.config, uav_id=args.uav_id, mavlink_url=args.mavlink,
                         zenoh_config_file=args.zenoh_config, epoch_unix_s=args.epoch,
                         speedup=args.speedup, fleet=args.fleet,
                         listen=tuple(args.listen) if args.listen else None,
                         connect=tuple(args.connect) if args.connect else None)
    return main(config)
