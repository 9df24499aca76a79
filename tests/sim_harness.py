"""`sunpatrol sim` with a stand-in onboard service, for the launcher tests:
    sim_harness.py SCENARIO OUT SPEEDUP STANDIN_SCRIPT [--tlog]
Everything but the onboard command is the product's (fleet.cli_sim.sim_config, fleet.launcher)."""

from __future__ import annotations

import sys
from pathlib import Path

from fleet.cli_sim import sim_config
from fleet.launcher import main

if __name__ == "__main__":
    scenario, out, speedup, standin = sys.argv[1:5]
    config = sim_config(scenario, out=Path(out), speedup=float(speedup),
                        tlog="--tlog" in sys.argv[5:],
                        onboard_command=(sys.executable, standin))
    sys.exit(main(config))
