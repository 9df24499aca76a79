"""`sunpatrol onboard`: not built yet (issue #5)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Run the onboard autonomy service of one UAV: MAVLink to its autopilot, fleet state over zenoh."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs=argparse.REMAINDER)


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #5)")
