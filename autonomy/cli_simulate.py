"""`sunpatrol simulate`: not built yet (issue #3)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Run a mission in-process (no sockets, as fast as the CPU allows) and write a run directory with report and plots."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs="*", metavar="SCENARIO")


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #3)")
