"""The run-directory writer: layout, headers, atomic report, interrupted runs, stale files."""

from __future__ import annotations

import json
import os

import pytest

from autonomy.errors import UserError
from autonomy.rundir import (REPORT_FILE, SCENARIO_FILE, TARGET_COLUMNS, UAV_COLUMNS,
                             VISIT_COLUMNS, EventRecord, RunWriter, TargetSample, UavSample,
                             VisitRecord, read_csv, read_events, read_visits, target_track_path,
                             uav_track_path, write_json_atomic)


def _sample(t: float) -> UavSample:
    return UavSample(t, 1.5 * t, -2.0 * t, 65.0, 0.1 * t, 10.0, -0.25, 3.6e5 - t, 64.3, t < 2)


def _write_some(out, n: int = 5) -> RunWriter:
    w = RunWriter(out, {"name": "x", "duration_s": 10.0}, [3, 7], [1])
    for k in range(n):
        t = 0.5 * k
        w.uav_sample(3, _sample(t))
        w.uav_sample(7, _sample(t + 100))
        w.target_sample(1, TargetSample(t, 10.0 + t, 20.0))
    w.visit(VisitRecord(0.5, 1, 7, 1.0))
    w.event(EventRecord(0.0, 3, "chose", 1, "L=412 m, gamma=0.0"))
    w.event(EventRecord(1.0, 7, "plan_failed", None, 'no "plan"'))
    return w


def test_layout_headers_and_round_trip(tmp_path):
    out = tmp_path / "run"
    w = _write_some(out)
    report = {"max_revisit_s": 12.5, "targets": [], "uavs": []}
    w.finish(report)
    assert json.loads((out / SCENARIO_FILE).read_text())["name"] == "x"
    assert json.loads((out / REPORT_FILE).read_text()) == report
    u3 = read_csv(uav_track_path(out, 3))
    assert tuple(u3) == UAV_COLUMNS
    assert u3["t_s"] == [0.5 * k for k in range(5)]
    assert u3["x_m"][2] == pytest.approx(1.5)
    assert u3["sunlit"] == [1.0, 1.0, 1.0, 1.0, 0.0]
    u7 = read_csv(uav_track_path(out, 7))
    assert u7["t_s"][0] == 100.0
    assert tuple(read_csv(target_track_path(out, 1))) == TARGET_COLUMNS
    header = (out / "visits.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == VISIT_COLUMNS and header[:3] == ["t_s", "target", "uav"]
    assert read_visits(out) == [VisitRecord(0.5, 1, 7, 1.0)]
    assert read_events(out) == [EventRecord(0.0, 3, "chose", 1, "L=412 m, gamma=0.0"),
                                EventRecord(1.0, 7, "plan_failed", None, 'no "plan"')]
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_interrupted_run_leaves_readable_tracks_and_no_report(tmp_path):
    out = tmp_path / "run"
    # A recorder that dies mid-run: the context manager closes the files on the way out.
    with pytest.raises(KeyboardInterrupt):
        with _write_some(out, n=3):
            raise KeyboardInterrupt
    assert not (out / REPORT_FILE).exists()
    assert read_csv(uav_track_path(out, 3))["t_s"] == [0.0, 0.5, 1.0]
    assert len(read_visits(out)) == 1


def test_rerun_into_run_directory_removes_stale_files(tmp_path):
    out = tmp_path / "run"
    w = RunWriter(out, {"name": "old"}, [1, 2, 9], [4])
    (w.plots_dir / "panels.png").write_bytes(b"old")
    w.finish({"max_revisit_s": 1.0})
    w2 = RunWriter(out, {"name": "new"}, [1], [4])
    assert not (out / REPORT_FILE).exists()
    assert not uav_track_path(out, 9).exists() and not uav_track_path(out, 2).exists()
    assert not (out / "plots" / "panels.png").exists()
    w2.close()
    assert json.loads((out / SCENARIO_FILE).read_text())["name"] == "new"


def test_refuses_a_directory_that_is_not_a_run(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(UserError, match="not a run directory"):
        RunWriter(tmp_path, {}, [1], [1])
    assert (tmp_path / "precious.txt").read_text() == "keep me"
    file_path = tmp_path / "plain"
    file_path.write_text("")
    with pytest.raises(UserError, match="not a directory"):
        RunWriter(file_path, {}, [1], [1])


def test_atomic_json_keeps_old_file_when_payload_is_invalid(tmp_path):
    path = tmp_path / "report.json"
    write_json_atomic(path, {"ok": 1})
    with pytest.raises(ValueError):
        write_json_atomic(path, {"bad": float("nan")})     # JSON has no NaN
    assert json.loads(path.read_text()) == {"ok": 1}
    assert os.listdir(tmp_path) == ["report.json"]
    assert oct(path.stat().st_mode & 0o777) == oct(0o644)
