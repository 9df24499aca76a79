"""`sunpatrol bench`: not built yet (issue #3)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Print this machine's figures: LoS checks/s, planning time, mission speed."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs=argparse.REMAINDER)


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #3)")
