"""`sunpatrol import-geojson`: not built yet (issue #2)."""

from __future__ import annotations

import argparse

from autonomy.errors import UserError

HELP = "Turn a GeoJSON / OpenStreetMap export into scenario buildings in local metres."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs="*", metavar="FILE")


def run(args: argparse.Namespace) -> int:
    raise UserError("this command is not available yet (planned in issue #2)")
