"""A restarted recorder (`sunpatrol record --resume`, what `sunpatrol sim` restarts a crashed
recorder with): keep every whole row the run directory already holds and go on after it.

The recorder writes the run directory as it goes (rows flushed at least every 0.5 s wall), and
a SIGKILL can leave each CSV ending in a torn line, the track files a few rows apart (each file
is flushed on its own). On resume:

- every track file is read back to its last whole row on the grid t_k = k dt; all are cut to
  the rows every file has (n), so that row k means the same instant in all of them; the rows
  one file had beyond n are not dropped but seed the new process's series, so they are
  written again with the same values;
- visits.csv is emptied and rebuilt: it is a function of the tracks, and replaying coverage
  over the n kept rows gives back the stretches that had ended (and the ones still open go on);
- events.csv is cut to its last whole line;
- the rows from the last one kept to the first telemetry of the new process (what nobody
  recorded while the recorder was down) are filled: UAV positions and headings interpolated
  from the last kept row to the first new sample, the rest held; targets extrapolated from
  their last two kept rows until a new state arrives. report.json `sitl.recorder_resumes`
  says which stretch was filled;
- the UAVs' visit reports that went by while it was down are merged back from their ledgers
  (a zenoh query at start, the late joiner's sync of docs/fleet.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autonomy.rundir import (EVENTS_FILE, TARGET_COLUMNS, UAV_COLUMNS, VISITS_FILE,
                             target_track_path, uav_track_path)
from autonomy.scenario import Scenario


@dataclass
class ResumeState:
    rows: int                              # whole rows every track file has (n)
    uav_rows: list[np.ndarray]             # per UAV (scenario order): every whole row read
    target_rows: list[np.ndarray]          # per target
    cut_bytes: int                         # torn bytes removed


def _whole_rows(path: Path, n_cols: int, dt_s: float) -> tuple[np.ndarray, list[int]]:
    """The file's whole grid rows (as floats) and the byte offset after each of them (the
    header's end first)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return np.zeros((0, n_cols)), [0]
    offsets, rows = [], []
    end = data.find(b"\n")
    if end < 0:
        return np.zeros((0, n_cols)), [0]
    offsets.append(end + 1)
    pos = end + 1
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            break       # a torn last line: it was being written when the process died
        cells = data[pos:end].split(b",")
        try:
            row = [float(c) for c in cells]
        except ValueError:
            break
        if len(row) != n_cols or abs(row[0] - len(rows) * dt_s) > 1e-4:
            break
        rows.append(row)
        pos = end + 1
        offsets.append(pos)
    return np.array(rows, dtype=float).reshape(-1, n_cols), offsets


def _cut(path: Path, size: int) -> int:
    try:
        old = path.stat().st_size
    except FileNotFoundError:
        return 0
    if old > size:
        os.truncate(path, size)
    return max(0, old - size)


def prepare_resume(out_dir: Path, scenario: Scenario, dt_s: float) -> ResumeState:
    """Read the run directory back and cut its files to what the resumed writer appends to."""
    out_dir = Path(out_dir)
    files = ([(uav_track_path(out_dir, u.id), len(UAV_COLUMNS)) for u in scenario.uavs]
             + [(target_track_path(out_dir, t.id), len(TARGET_COLUMNS))
                for t in scenario.targets])
    read = [_whole_rows(path, n_cols, dt_s) for path, n_cols in files]
    n = min((len(rows) for rows, _ in read), default=0)
    cut = 0
    for (path, _), (_, offsets) in zip(files, read):
        if path.exists():
            cut += _cut(path, offsets[n])
    # visits.csv is rebuilt by replaying coverage over the kept rows: keep its header only.
    visits = out_dir / VISITS_FILE
    if visits.exists():
        data = visits.read_bytes()
        cut += _cut(visits, data.find(b"\n") + 1)
    events = out_dir / EVENTS_FILE
    if events.exists():
        data = events.read_bytes()
        cut += _cut(events, data.rfind(b"\n") + 1)
    n_u = len(scenario.uavs)
    return ResumeState(n, [rows for rows, _ in read[:n_u]], [rows for rows, _ in read[n_u:]],
                       cut)
