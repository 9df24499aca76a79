"""The process around the service (docs/onboard.md, "systemd"): the mission clock, signals,
sd_notify (READY=1, STATUS=, STOPPING=1) and the watchdog that is fed only while both the
control loop and the planner thread make progress. `run_process` is the process
`sunpatrol onboard` runs (service.main calls it with the Service).
"""

from __future__ import annotations

import contextlib
import faulthandler
import signal
import sys
import threading
import time
from typing import Callable, Iterator, Protocol

from autonomy.clock import SimClock
from autonomy.onboard.config import OnboardConfig
from autonomy.onboard.log import EventLog
from autonomy.onboard.notify import Notifier, Watchdog

INTERNAL_ERROR_EXIT = 70        # EX_SOFTWARE: systemd's Restart=on-failure restarts us


class Runnable(Protocol):
    def run(self) -> int: ...


class Lifecycle:
    """What systemd hears from the service. Thread-safe (the Watchdog locks its beats)."""

    def __init__(self, notifier: Notifier, wall_s: Callable[[], float]) -> None:
        self.notifier = notifier
        self.watchdog = Watchdog(notifier, wall_s)
        self._ready = False

    def ready_once(self, status: str) -> bool:
        """READY=1 the first time (True then): a reconnect is not a new start."""
        if self._ready:
            return False
        self._ready = True
        self.notifier.ready(status)
        return True

    def status(self, text: str) -> None:
        self.notifier.status(text)

    def stopping(self, text: str) -> None:
        self.notifier.stopping(text)

    def waiting(self) -> None:
        """A turn of a wait outside the mission: no planner runs, so it is not awaited."""
        self.watchdog.beat("control")
        self.watchdog.beat("planner")
        self.watchdog.feed_if_alive()

    def control_turn(self) -> None:
        """A turn of the mission's control loop: fed only if the planner beats too."""
        self.watchdog.beat("control")
        self.watchdog.feed_if_alive()

    def planner_turn(self) -> None:
        self.watchdog.beat("planner")


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGTERM / SIGINT only set `stop`: the loops leave at their next turn."""
    previous = {s: signal.signal(s, lambda *_: stop.set())
                for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def run_process(config: OnboardConfig, make_service: Callable[..., "Runnable"]) -> int:
    """The process `sunpatrol onboard` is: set up, build the service, run it, clean up.
    `make_service` is the Service class (service.py builds on this module, not the reverse)."""
    # The planner thread is CPU-bound Python: hand the GIL over more often than every 5 ms,
    # so the control loop's setpoints and telemetry do not wait behind a plan.
    sys.setswitchinterval(0.001)
    # `kill -USR1 PID` dumps every thread's stack to stderr: how to see where a hung service is.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    log = EventLog(config.log_level, uav=config.uav_id)
    epoch = config.epoch_unix_s if config.epoch_unix_s is not None else time.time()
    clock = SimClock(epoch, config.speedup)
    stop = threading.Event()
    notifier = Notifier()
    try:
        with stop_on_signals(stop):
            service = make_service(config, now_s=clock.now_s, log=log, notifier=notifier,
                                   stop=stop, epoch_unix_s=epoch)
            return service.run()
    finally:
        notifier.close()
