"""The fleet's visit record: idempotent, order-independent merging of visit reports.

Each target's record is the union of every reported interval (`autonomy.coverage.merge_visits`),
so a report received twice, late, out of order, from several UAVs, or as a growing interval of a
visit still going on gives the same record as one clean report of each visit. The ledger is an
immutable value: `with_event` returns a new ledger, so a reader holding one never sees it change
under it (the bus swaps its reference under a lock).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

from autonomy.coverage import Visit, merge_visits, revisit_time
from fleet.schema import VisitEvent, VisitLog


@dataclass(frozen=True)
class VisitLedger:
    """Merged visit intervals per target. `merge_gap_s` joins intervals closer than that
    (the coverage sampler's period, as in `autonomy.coverage`)."""

    merge_gap_s: float = 0.0
    _by_target: tuple[tuple[int, tuple[Visit, ...]], ...] = field(default=(), repr=False)

    def _lookup(self) -> dict[int, tuple[Visit, ...]]:
        return dict(self._by_target)

    def _with(self, target_id: int, new: Iterable[Visit]) -> "VisitLedger":
        table = self._lookup()
        merged = tuple(merge_visits([*table.get(target_id, ()), *new], self.merge_gap_s))
        if merged == table.get(target_id, ()):
            return self
        table[target_id] = merged
        return VisitLedger(self.merge_gap_s, tuple(sorted(table.items())))

    def with_event(self, event: VisitEvent) -> "VisitLedger":
        """This ledger plus one report (the same ledger object if it adds nothing)."""
        return self._with(event.target_id, [Visit(event.start_s, event.end_s)])

    def with_log(self, log: VisitLog) -> "VisitLedger":
        return self._with(log.target_id, [Visit(a, b) for a, b in log.intervals_s])

    def with_events(self, events: Iterable[VisitEvent]) -> "VisitLedger":
        ledger = self
        for event in events:
            ledger = ledger.with_event(event)
        return ledger

    def merged_with(self, other: "VisitLedger") -> "VisitLedger":
        ledger = self
        for target_id, visits in other._by_target:
            ledger = ledger._with(target_id, visits)
        return ledger

    @property
    def target_ids(self) -> tuple[int, ...]:
        return tuple(t for t, _ in self._by_target)

    def visits(self, target_id: int) -> tuple[Visit, ...]:
        return self._lookup().get(target_id, ())

    def last_visit_end_s(self, target_id: int) -> float | None:
        """When the target was last covered (None: never) - the start of gamma's growth."""
        visits = self.visits(target_id)
        return max(v.end_s for v in visits) if visits else None

    def revisit_time_s(self, target_id: int, duration_s: float) -> float:
        """tau_j of eq. 12 over [0, duration_s] from the merged record."""
        return revisit_time(self.visits(target_id), duration_s, self.merge_gap_s)

    def logs(self, reporter_uav_id: int, t_s: float, chunk: int) -> list[VisitLog]:
        """This ledger as VisitLog messages of at most `chunk` intervals each (for late
        joiners: merging them into an empty ledger gives this ledger back)."""
        out = []
        for target_id, visits in self._by_target:
            for k in range(0, len(visits), chunk):
                part = tuple((v.start_s, v.end_s) for v in visits[k:k + chunk])
                out.append(VisitLog(reporter_uav_id, target_id, t_s, part))
        return out
