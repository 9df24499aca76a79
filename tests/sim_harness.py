"""`sunpatrol sim` with a stand-in onboard service, for the launcher tests:
    sim_harness.py SCENARIO OUT SPEEDUP STANDIN_SCRIPT [--tlog] [--chaos SEED]
                   [--fast-restarts SEC,INTERVAL,BURST]
Everything but the onboard command (and, with --fast-restarts, the restart policy of every
role: RestartSec, StartLimitIntervalSec, StartLimitBurst) is the product's
(fleet.cli_sim.sim_config, fleet.launcher)."""

from __future__ import annotations

import sys
from pathlib import Path

from fleet.cli_sim import sim_config
from fleet.launcher import main
from fleet.supervisor import POLICIES, RestartPolicy

if __name__ == "__main__":
    scenario, out, speedup, standin = sys.argv[1:5]
    rest = sys.argv[5:]
    extra = {}
    if "--chaos" in rest:
        extra["chaos_seed"] = int(rest[rest.index("--chaos") + 1])
    if "--fast-restarts" in rest:
        sec, interval, burst = rest[rest.index("--fast-restarts") + 1].split(",")
        extra["restart_policies"] = {
            role: RestartPolicy(p.restart, float(sec), float(interval), int(burst), p.unit)
            for role, p in POLICIES.items()}
    config = sim_config(scenario, out=Path(out), speedup=float(speedup),
                        tlog="--tlog" in rest, onboard_command=(sys.executable, standin),
                        **extra)
    sys.exit(main(config))
