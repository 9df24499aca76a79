"""`sunpatrol vehicle`: not built yet (issue #4)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Run one emulated ArduCopter-like autopilot (MAVLink 2, GUIDED) with unicycle motion, solar harvest and battery."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs=argparse.REMAINDER)


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #4)")
