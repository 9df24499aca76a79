"""`sunpatrol sim`: not built yet (issue #6)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Run a whole SITL fleet on one machine: target emulator, one vehicle emulator and one onboard service per UAV, recorder, report."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs="*", metavar="[SCENARIO]")


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #6)")
