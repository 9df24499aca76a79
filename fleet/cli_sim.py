"""`sunpatrol sim [SCENARIO]`: a whole SITL fleet on this machine (fleet/launcher.py)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from autonomy.errors import UserError

HELP = ("Run a whole SITL fleet on one machine: target emulator, one vehicle emulator and one "
        "onboard service per UAV, recorder, report.")

EMBEDDED_SCENARIO = "reference-2uav.yaml"   # package data in fleet/data
EMBEDDED_ZENOH = "sitl-peer.json5"
MAX_SPEEDUP = 200.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", metavar="SCENARIO",
                        help="scenario YAML (default: the embedded 2-UAV reference scenario, "
                             "config/scenarios/reference-2uav.yaml)")
    parser.add_argument("--speedup", type=float, default=20.0, metavar="K",
                        help="sim seconds per wall second for every process (default 20)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="run directory (default: runs/sim-<scenario name>)")
    parser.add_argument("--seed", type=int, default=None,
                        help="planner seed (default: the scenario's)")
    parser.add_argument("--tlog", action="store_true",
                        help="write a .tlog of each vehicle's autopilot link into DIR/tlogs "
                             "(and report setpoint gaps from them)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                        help="base zenoh peer configuration; its endpoints are replaced by "
                             "free loopback ports (default: the embedded SITL peer config)")
    parser.add_argument("--start-delay", type=float, default=None, metavar="S",
                        help="wall seconds from launch to sim time 0, for every process to "
                             "start (default: 2 s + 0.45 s per process)")
    parser.add_argument("--fleet", default="sitl", metavar="NAME",
                        help="fleet name on the bus (default 'sitl')")
    parser.add_argument("--signing", action="store_true",
                        help="MAVLink 2 signing between every vehicle and its service, with a "
                             "key generated in DIR/sitl (mode 0600)")
    parser.add_argument("--chaos", type=int, default=None, metavar="SEED",
                        help="inject faults (SIGKILL, SIGSTOP + SIGCONT) into random children "
                             "at random moments, from a schedule fixed by SEED (printed at "
                             "launch); crashed children are restarted as their systemd units "
                             "would be")
    parser.add_argument("--chaos-rate", type=float, default=1.0, metavar="N",
                        help="faults per 100 sim s with --chaos (default 1: 5 in 500 s)")
    parser.add_argument("--chaos-kinds", default="kill,stop", metavar="K,...",
                        help="fault kinds with --chaos: kill, stop (default both)")
    parser.add_argument("--chaos-targets", default="onboard,vehicle,targets,recorder",
                        metavar="ROLE,...", help="which children --chaos may hit (default all "
                                                 "four roles)")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.speedup) and 0.0 < args.speedup <= MAX_SPEEDUP):
        raise UserError(f"--speedup must be in (0, {MAX_SPEEDUP:g}], got {args.speedup}")
    if args.start_delay is not None and not (math.isfinite(args.start_delay)
                                             and 0.0 <= args.start_delay <= 600.0):
        raise UserError(f"--start-delay must be in [0, 600] s, got {args.start_delay}")
    if args.seed is not None and not 0 <= args.seed < 2**63:
        raise UserError(f"--seed must be in [0, 2^63), got {args.seed}")
    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise UserError(f"--zenoh-config {args.zenoh_config}: file not found")
    chaos = _chaos_options(args)
    from fleet.keys import check_fleet_name

    try:
        check_fleet_name(args.fleet)
    except ValueError as exc:
        raise UserError(f"--fleet: {exc}") from None
    return main(sim_config(args.scenario, out=args.out, speedup=args.speedup, seed=args.seed,
                           tlog=args.tlog, plots=not args.no_plots,
                           zenoh_config=args.zenoh_config, start_delay_s=args.start_delay,
                           fleet=args.fleet, signing=args.signing, **chaos))


def _chaos_options(args: argparse.Namespace) -> dict:
    from fleet.supervisor import CHAOS_KINDS, CHAOS_ROLES

    if args.chaos is None:
        return {}
    if not 0 <= args.chaos < 2**63:
        raise UserError(f"--chaos must be in [0, 2^63), got {args.chaos}")
    if not (math.isfinite(args.chaos_rate) and 0.0 <= args.chaos_rate <= 20.0):
        raise UserError(f"--chaos-rate must be in [0, 20] faults per 100 s, got {args.chaos_rate}")
    kinds = tuple(k.strip() for k in args.chaos_kinds.split(",") if k.strip())
    roles = tuple(r.strip() for r in args.chaos_targets.split(",") if r.strip())
    for name, values, allowed in (("--chaos-kinds", kinds, CHAOS_KINDS),
                                  ("--chaos-targets", roles, CHAOS_ROLES)):
        bad = [v for v in values if v not in allowed]
        if bad or not values:
            raise UserError(f"{name}: expected some of {', '.join(allowed)}, got "
                            f"{', '.join(bad) or 'nothing'}")
    return {"chaos_seed": args.chaos, "chaos_rate_per_100_s": args.chaos_rate,
            "chaos_kinds": kinds, "chaos_roles": roles}


def embedded_file(name: str) -> Path:
    """A file of fleet/data as a real path (package data, so it is there in a wheel install)."""
    from importlib.resources import files

    path = Path(str(files("fleet.data").joinpath(name)))
    if not path.is_file():
        raise UserError(f"embedded file {name} is missing from the installed package "
                        f"(reinstall sunpatrol)")
    return path


def sim_config(scenario: str | Path | None, *, out: Path | None = None, speedup: float = 20.0,
               seed: int | None = None, tlog: bool = False, plots: bool = True,
               zenoh_config: Path | None = None, start_delay_s: float | None = None,
               fleet: str = "sitl", **extra):
    import dataclasses

    from autonomy.scenario_load import load_scenario
    from fleet.launcher import LaunchConfig

    path = Path(scenario) if scenario is not None else embedded_file(EMBEDDED_SCENARIO)
    loaded = load_scenario(path)
    if seed is not None:
        loaded = dataclasses.replace(loaded, seed=seed)
    return LaunchConfig(
        scenario=loaded,
        scenario_file=str(scenario) if scenario is not None else f"<embedded {EMBEDDED_SCENARIO}>",
        out_dir=out if out is not None else Path("runs") / f"sim-{loaded.name}",
        zenoh_config_file=zenoh_config or embedded_file(EMBEDDED_ZENOH),
        speedup=speedup, tlog=tlog, plots=plots, start_delay_s=start_delay_s, fleet=fleet,
        **extra)


def main(config) -> int:
    from fleet.launcher import main as launch

    return launch(config)
