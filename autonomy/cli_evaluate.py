"""`sunpatrol evaluate`: not built yet (issue #3)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Run scenarios x seeds x policies in-process and print a table of max revisit and plan time."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs="*", metavar="SCENARIO...")


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #3)")
