"""`sunpatrol check`: not built yet (issue #2)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Validate a scenario and report per UAV the eq. 15 energy margin, shadow coverage and building counts."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs="*", metavar="SCENARIO")


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #2)")
