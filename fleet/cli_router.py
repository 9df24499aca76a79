"""`sunpatrol router`: the fleet's zenoh router (fleet/router.py; docs/deploy.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from autonomy.errors import UserError

HELP = "Run the fleet's zenoh router (zenoh's router mode; systemd Type=notify)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, metavar="FILE",
                        help="zenoh json5 file in router mode (e.g. deploy/zenoh/router.json5)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="listen endpoint, replacing the file's; repeatable")
    parser.add_argument("--log-level", default="info",
                        choices=("debug", "info", "warning", "error"),
                        help="threshold of the logfmt lines on stderr (default info)")


def run(args: argparse.Namespace) -> int:
    from fleet.router import RouterConfig, main
    if args.listen is not None and not all(e.strip() for e in args.listen):
        raise UserError("--listen must not be empty")
    return main(RouterConfig(args.config, tuple(args.listen) if args.listen else None,
                             args.log_level))
