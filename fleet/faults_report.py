"""What `sunpatrol sim` adds to report.json about supervision and --chaos: whether every visit
the UAVs committed reached the report once, and the supervisor's events in events.csv."""

from __future__ import annotations

import os
from pathlib import Path

from autonomy.scenario import Scenario


def committed_vs_reported(out_dir: Path, scenario: Scenario, report: dict) -> dict:
    """The visits the UAVs committed (each service's persisted ledger in its state directory)
    against the report's (`sitl.reported_visit_intervals_s`, what reached the recorder over
    zenoh), per target, both merged as the recorder merges: a committed visit no report
    interval overlaps is lost; one that two report intervals overlap was split in two, i.e.
    counted twice (duplicated)."""
    from autonomy.coverage import Visit, merge_visits
    from autonomy.mission import MERGE_GAP_FACTOR
    from autonomy.onboard.store import read_records

    gap = MERGE_GAP_FACTOR * report.get("dt_s", 0.25)
    committed: dict[int, list] = {}
    skipped = 0
    for uav in scenario.uavs:
        directory = out_dir / "sitl" / f"state-{uav.id}"
        if not (directory / f"uav-{uav.id}.jsonl").exists():
            continue
        loaded = read_records(directory, uav.id)
        skipped += loaded.skipped
        for target_id, visits in loaded.visits.items():
            committed.setdefault(target_id, []).extend(visits)
    reported_in = report.get("sitl", {}).get("reported_visit_intervals_s") or {}
    n_committed = n_reported = lost = duplicated = 0
    lost_list = []
    for target in scenario.targets:
        mine = merge_visits(committed.get(target.id, []), gap)
        theirs = merge_visits([Visit(a, b) for a, b in reported_in.get(str(target.id), [])], gap)
        n_committed += len(mine)
        n_reported += len(theirs)
        for v in mine:
            # 1 ms: the report's intervals are rounded to 1 us, a visit can be one instant long.
            hits = sum(1 for r in theirs
                       if r.start_s <= v.end_s + 1e-3 and r.end_s >= v.start_s - 1e-3)
            if hits == 0:
                lost += 1
                lost_list.append([target.id, round(v.start_s, 2), round(v.end_s, 2)])
            elif hits > 1:
                duplicated += 1
    return {"visits_committed": n_committed, "visits_reported": n_reported, "lost": lost,
            "duplicated": duplicated, "lost_visits": lost_list, "corrupt_records": skipped}


def append_supervision_events(out_dir: Path, events: list) -> None:
    """The supervisor's events into events.csv, in time order with the recorder's (rewritten
    atomically: the report is already there, so the file must never be seen half-written)."""
    import csv

    if not events:
        return
    path = out_dir / "events.csv"
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError:
        return
    header, body = rows[0], rows[1:]
    for t, uav, kind, detail in events:
        body.append([f"{max(0.0, t):.6f}".rstrip("0").rstrip("."), str(uav), kind, "", detail])
    body.sort(key=lambda r: float(r[0]))
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(body)
    os.replace(tmp, path)
