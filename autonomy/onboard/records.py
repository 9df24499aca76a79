"""The service's use of its state directory (docs/onboard.md, "State directory"): mission
phases and visits appended to the MissionStore, and the alarm while the disk fails.

`store.py` is the file format and the write queue; this part is what the flight does about
a failing disk: never stop, tell the operator once (log + STATUS=), retry now and then, and
say when it is over. Called from the control loop's thread only.
"""

from __future__ import annotations

import math
from typing import Callable

from autonomy.onboard.log import EventLog
from autonomy.onboard.notify import Notifier
from autonomy.onboard.store import LoadedState, MissionStore

STORE_RETRY_WALL_S = 1.0        # a failing state directory is retried this often


class StateRecords:
    def __init__(self, store: MissionStore, *, log: EventLog, notifier: Notifier,
                 wall_s: Callable[[], float]) -> None:
        self.store = store
        self.log = log
        self.notifier = notifier
        self.wall_s = wall_s
        self.errors = 0
        self.alarm: str | None = None     # why the state directory fails, while it does
        self._last_retry_wall = -math.inf

    @property
    def loaded(self) -> LoadedState:
        return self.store.loaded

    @property
    def pending(self) -> int:
        return self.store.pending

    def begin_mission(self, epoch_unix_s: float) -> None:
        """Key the records by the mission clock's epoch; set aside another mission's."""
        earlier = self.store.loaded
        if not self.store.begin_mission(epoch_unix_s) and earlier.records:
            # Another mission's clock: its times would mark every target as seen "later".
            self.log.info("state_from_other_mission", path=str(self.store.path),
                          records=earlier.records, epoch_unix_s=earlier.epoch_unix_s)
        self.health()

    def phase(self, phase: str, t_s: float) -> None:
        self.store.append_phase(phase, t_s)
        self.health()

    def visit(self, target_id: int, start_s: float, end_s: float) -> None:
        # A full or failing disk must not stop the flight: the store queues what it could not
        # write, and the fleet still gets the visit.
        self.store.append_visit(target_id, start_s, end_s)
        self.health()

    def health(self) -> None:
        """Alarm on the first failed write (log + STATUS=), all-clear when the queue drained."""
        store = self.store
        if store.error is not None:
            self.errors = store.failures
            if self.alarm is None:
                self.alarm = store.error
                self.log.error("store_error", error=store.error, pending=store.pending,
                               count=store.failures)
                self.notifier.status(f"ALARM: state directory failing ({store.error}); "
                                     f"flying on, {store.pending} records held in memory")
        elif self.alarm is not None:
            self.alarm = None
            self.log.warning("store_recovered", written=store.appended, failures=store.failures,
                             dropped=store.dropped)
            self.notifier.status("state directory writable again")

    def watch(self) -> None:
        """Retry a failing state directory now and then, also when nothing new is recorded."""
        if not self.store.pending:
            return
        w = self.wall_s()
        if w - self._last_retry_wall >= STORE_RETRY_WALL_S:
            self._last_retry_wall = w
            self.store.retry()
            self.health()

    def close(self) -> None:
        self.store.close()
