"""`sunpatrol generate`: not built yet (issue #2)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Generate a procedural city scenario (street grid, buildings, targets driving along the streets)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs=argparse.REMAINDER)


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #2)")
