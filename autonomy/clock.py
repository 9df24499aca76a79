"""The simulation clock that every process of a SITL run shares.

Sim time t (seconds since the run's start) = (wall time - epoch) * speed-up. All processes of a
run are given the same epoch (a Unix time, usually a little in the future so they all start
together) and speed-up, so their clocks agree without talking to each other. With speed-up 1
and epoch = boot time it is plain wall time, as on a real vehicle.

The wall-clock source is injected (`wall_s`, `sleep_s`) so that tests and benchmarks can drive
it; nothing else in sim_bridge reads the system clock. It lives in the core (no I/O of its
own) because the emulator, the target emulator, the recorder and the onboard service all keep
time by it, and none of those apps may import another; `sim_bridge.clock` re-exports it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

from autonomy.errors import UserError


@dataclass(frozen=True)
class SimClock:
    epoch_unix_s: float
    speedup: float = 1.0
    wall_s: Callable[[], float] = field(default=time.time, compare=False, repr=False)
    sleep_s: Callable[[float], None] = field(default=time.sleep, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speedup) and self.speedup > 0.0):
            raise UserError(f"speed-up must be a positive number, got {self.speedup!r}")
        if not math.isfinite(self.epoch_unix_s):
            raise UserError(f"epoch must be a finite Unix time, got {self.epoch_unix_s!r}")

    def now_s(self) -> float:
        """Sim seconds since the epoch (negative before it)."""
        return (self.wall_s() - self.epoch_unix_s) * self.speedup

    def wall_at(self, sim_s: float) -> float:
        return self.epoch_unix_s + sim_s / self.speedup

    def sleep_until(self, sim_s: float, max_wall_s: float = 0.05) -> None:
        """Sleep until sim time `sim_s`, at most `max_wall_s` of wall time (so I/O is polled)."""
        wait = min(max_wall_s, self.wall_at(sim_s) - self.wall_s())
        if wait > 0.0:
            self.sleep_s(wait)

    def unix_time_s(self, sim_s: float) -> float:
        """The Unix time that sim time `sim_s` stands for (SYSTEM_TIME.time_unix_usec):
        the epoch plus the elapsed *sim* seconds."""
        return self.epoch_unix_s + sim_s
