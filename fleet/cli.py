"""`sunpatrol` command line: the one place that parses arguments.

Each subcommand lives in its own small module exposing `HELP`, `add_arguments(parser)` and
`run(args) -> int`; `run` turns the parsed arguments into a typed config and calls the
module's `main(config)`. Modules are imported lazily so `sunpatrol --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

from autonomy.errors import UserError

# name -> module; the order is the order `sunpatrol --help` lists them in.
COMMANDS: dict[str, str] = {
    "sim": "fleet.cli_sim",
    "record": "fleet.cli_record",
    "router": "fleet.cli_router",
    "simulate": "autonomy.cli_simulate",
    "evaluate": "autonomy.cli_evaluate",
    "check": "autonomy.cli_check",
    "generate": "autonomy.cli_generate",
    "import-geojson": "autonomy.cli_import",
    "vehicle": "sim_bridge.cli_vehicle",
    "targets": "sim_bridge.cli_targets",
    "onboard": "autonomy.cli_onboard",
    "bench": "autonomy.cli_bench",
    "keygen": "autonomy.cli_keygen",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sunpatrol",
        description="Autonomy stack for fleets of solar-powered UAVs that periodically survey "
                    "moving ground targets in a city (Huang & Savkin 2020).")
    parser.add_argument("--debug", action="store_true",
                        help="show Python tracebacks for internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"sunpatrol {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"sunpatrol {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # stdout closed early (`sunpatrol check --json | head`): nothing left to tell anyone.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:  # noqa: BLE001 - last line of defence: one line, not a traceback
        if args.debug or os.environ.get("SUNPATROL_DEBUG"):
            raise
        print(f"sunpatrol {args.command}: internal error: {type(exc).__name__}: {exc} "
              f"(this is a bug; rerun with --debug for the traceback)", file=sys.stderr)
        return 70


if __name__ == "__main__":
    sys.exit(main())
