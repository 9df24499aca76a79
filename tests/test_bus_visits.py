"""fleet.visits: the visit ledger is idempotent and order-independent (hypothesis)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.coverage import Visit, merge_visits, revisit_time
from fleet.claims import resolve_claims
from fleet.schema import Claim, VisitEvent
from fleet.visits import VisitLedger

DURATION_S = 500.0

events = st.lists(st.builds(
    lambda u, t, a, d: VisitEvent(u, t, a, min(a + d, DURATION_S)),
    st.integers(1, 3), st.integers(0, 3),
    st.floats(0, DURATION_S, allow_nan=False), st.floats(0, 60, allow_nan=False)),
    max_size=30)
gaps = st.sampled_from([0.0, 0.5, 2.0])


def reference(evs: list[VisitEvent], target_id: int, gap: float) -> list[Visit]:
    return merge_visits([Visit(e.start_s, e.end_s) for e in evs if e.target_id == target_id], gap)


@settings(max_examples=200, deadline=None)
@given(events, gaps, st.randoms(use_true_random=False), st.data())
def test_duplicates_late_and_reordered_reports_give_the_same_record(evs, gap, rnd, data):
    clean = VisitLedger(gap).with_events(evs)
    # The same reports, shuffled, with some delivered several times (retransmits, late
    # joiners' history replies, a restarted service re-announcing its records).
    noisy = list(evs) + data.draw(st.lists(st.sampled_from(evs), max_size=20)) if evs else []
    rnd.shuffle(noisy)
    got = VisitLedger(gap).with_events(noisy)
    assert got == clean
    for target_id in range(4):
        assert list(got.visits(target_id)) == reference(evs, target_id, gap)
        assert got.revisit_time_s(target_id, DURATION_S) == revisit_time(
            [Visit(e.start_s, e.end_s) for e in evs if e.target_id == target_id], DURATION_S, gap)


@settings(max_examples=100, deadline=None)
@given(events, events, gaps)
def test_merging_two_ledgers_is_the_ledger_of_all_reports(a, b, gap):
    la, lb = VisitLedger(gap).with_events(a), VisitLedger(gap).with_events(b)
    both = VisitLedger(gap).with_events(a + b)
    assert la.merged_with(lb) == both == lb.merged_with(la)
    assert la.merged_with(la) == la


@settings(max_examples=100, deadline=None)
@given(events, st.integers(1, 4))
def test_logs_for_late_joiners_rebuild_the_ledger(evs, chunk):
    ledger = VisitLedger(0.5).with_events(evs)
    rebuilt = VisitLedger(0.5)
    for log in ledger.logs(reporter_uav_id=1, t_s=DURATION_S, chunk=chunk):
        assert len(log.intervals_s) <= chunk
        rebuilt = rebuilt.with_log(log)
    assert rebuilt == ledger


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 400), st.lists(st.floats(0, 50), min_size=1, max_size=10))
def test_growing_reports_of_one_visit_count_once(start_s, growth):
    ends = sorted(start_s + g for g in growth)
    ledger = VisitLedger().with_events(VisitEvent(1, 0, start_s, e) for e in reversed(ends))
    assert ledger.visits(0) == (Visit(start_s, ends[-1]),)
    assert ledger.last_visit_end_s(0) == ends[-1]


def test_an_adding_nothing_report_returns_the_same_ledger():
    ledger = VisitLedger().with_event(VisitEvent(1, 0, 10.0, 20.0))
    assert ledger.with_event(VisitEvent(2, 0, 12.0, 18.0)) is ledger
    assert ledger.with_event(VisitEvent(2, 0, 12.0, 21.0)) is not ledger
    assert VisitLedger().last_visit_end_s(0) is None
    assert VisitLedger().revisit_time_s(0, DURATION_S) == DURATION_S


# ------------------------------------------------------------------ claim conflicts

claim_lists = st.lists(st.builds(
    Claim, uav_id=st.integers(1, 6), t_s=st.just(0.0),
    target_id=st.one_of(st.none(), st.integers(0, 3)),
    intercept_t_s=st.floats(0, 100)).map(
        lambda c: c if c.target_id is not None else Claim(c.uav_id, c.t_s, None, None)),
    max_size=12, unique_by=lambda c: c.uav_id)


@settings(max_examples=200, deadline=None)
@given(claim_lists, st.frozensets(st.integers(1, 6)), st.randoms(use_true_random=False))
def test_claim_resolution_is_one_holder_per_target_earliest_intercept_wins(claims, alive, rnd):
    result = resolve_claims(claims, alive)
    shuffled = list(claims)
    rnd.shuffle(shuffled)
    assert resolve_claims(shuffled, alive) == result
    live = [c for c in claims if c.uav_id in alive and c.target_id is not None]
    assert sorted(result.winners) == sorted({c.target_id for c in live})
    for target_id, winner in result.winners.items():
        rivals = [c for c in live if c.target_id == target_id]
        assert (winner.intercept_t_s, winner.uav_id) == min(
            (c.intercept_t_s, c.uav_id) for c in rivals)
    assert len(result.losers) + len(result.winners) == len(live)
    assert all(not result.lost(c.uav_id) for c in result.winners.values())
