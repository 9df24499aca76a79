"""`sunpatrol check SCENARIO [--json]`: validate a scenario and report its feasibility.

Exit 0 feasible, 1 infeasible (eq. 15 fails for some UAV, or there is no UAV), 2 invalid input.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

HELP = ("Validate a scenario and report per UAV the eq. 15 energy margin, shadow coverage and "
        "building counts (exit 0 feasible, 1 infeasible, 2 invalid input).")


@dataclass(frozen=True)
class CheckConfig:
    scenario_path: Path
    as_json: bool = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    return main(CheckConfig(Path(args.scenario), args.json))


def main(config: CheckConfig) -> int:
    from autonomy.check import check_scenario, render_text
    from autonomy.scenario_load import load_scenario

    report = check_scenario(load_scenario(config.scenario_path))
    if config.as_json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print(render_text(report))
    return 0 if report.feasible else 1
