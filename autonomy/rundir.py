"""The run directory: the one writer of a mission's recorded output (spec: docs/outputs.md).

It takes plain typed records (`UavSample`, `TargetSample`, `VisitRecord`) and a report that is
already JSON-ready, so the in-process simulator and the SITL fleet recorder both write the same
layout without knowing each other. Files are written so that an interrupted run still leaves a
readable directory: `scenario.json` goes first (atomically), the CSV files are appended row by
row and flushed regularly (a crash loses at most the unflushed tail, never the header or what
was already on disk), and `report.json` goes last, atomically via a temporary file and rename,
so its presence means the run finished.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterable

from autonomy.errors import UserError

UAV_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "heading_rad", "v_m_s", "omega_rad_s", "energy_j",
               "solar_w", "sunlit")
TARGET_COLUMNS = ("t_s", "x_m", "y_m")
VISIT_COLUMNS = ("t_s", "target", "uav", "end_s")
EVENT_COLUMNS = ("t_s", "uav", "kind", "target", "detail")

SCENARIO_FILE = "scenario.json"
REPORT_FILE = "report.json"
VISITS_FILE = "visits.csv"
EVENTS_FILE = "events.csv"
TRACKS_DIR = "tracks"
PLOTS_DIR = "plots"

# Rows buffered between flushes: a few kB per file, so a killed run loses well under a second.
_FLUSH_EVERY_ROWS = 200


@dataclass(frozen=True)
class UavSample:
    """One UAV track row. x/y are local east/north metres, z metres above ground; heading
    counter-clockwise from east; v and omega are the controls applied over the last step."""

    t_s: float
    x_m: float
    y_m: float
    z_m: float
    heading_rad: float
    v_m_s: float
    omega_rad_s: float
    energy_j: float
    solar_w: float
    sunlit: bool


@dataclass(frozen=True)
class TargetSample:
    t_s: float
    x_m: float
    y_m: float


@dataclass(frozen=True)
class VisitRecord:
    """One stretch of coverage of `target` by `uav`: covered at every sample from `t_s` to
    `end_s` (both inclusive, equal when it was seen at one sample only)."""

    t_s: float
    target: int
    uav: int
    end_s: float


@dataclass(frozen=True)
class EventRecord:
    """A decision of a UAV's navigator: `kind` is a short word (chose, replanned, surveyed,
    plan_failed, avoid_started, avoid_ended); `target` is None when there is none."""

    t_s: float
    uav: int
    kind: str
    target: int | None = None
    detail: str = ""


def uav_track_path(run_dir: Path, uav_id: int) -> Path:
    return run_dir / TRACKS_DIR / f"uav-{uav_id}.csv"


def target_track_path(run_dir: Path, target_id: int) -> Path:
    return run_dir / TRACKS_DIR / f"target-{target_id}.csv"


def _fmt(value: float | int | bool | str | None) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int):
        return str(value)
    # 6 decimals: micrometres and microseconds, far below anything the model resolves.
    return f"{value:.6f}".rstrip("0").rstrip(".") if math.isfinite(value) else str(value)


def write_json_atomic(path: Path, payload: Any) -> None:
    """Write JSON to `path` via a temporary file in the same directory and a rename, so a
    reader never sees a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(payload, fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates 0600; a run directory is meant to be shared and read by others.
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class _CsvAppender:
    def __init__(self, path: Path, columns: tuple[str, ...], append: bool = False):
        self.path = path
        # append: a resumed writer goes on after the rows (and header) already there.
        self._fh: IO[str] = open(path, "a" if append else "w", encoding="utf-8", newline="")
        # Minimal quoting: only free-text fields (event details) ever contain commas.
        self._writer = csv.writer(self._fh, lineterminator="\n")
        if not append:
            self._writer.writerow(columns)
        self._fh.flush()
        self._pending = 0

    def row(self, values: Iterable[float | int | bool | str | None]) -> None:
        self._writer.writerow([_fmt(v) for v in values])
        self._pending += 1
        if self._pending >= _FLUSH_EVERY_ROWS:
            self.flush()

    def flush(self) -> None:
        self._fh.flush()
        self._pending = 0

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()


class RunWriter:
    """Writes one run directory. Use as a context manager; `finish(report)` writes the report.

    `out_dir` may exist only if it is empty or an earlier run directory (it has a
    scenario.json): that run's report, tracks and plots are removed first so that nothing in
    the directory describes another run.
    """

    def __init__(self, out_dir: Path | str, scenario: dict[str, Any],
                 uav_ids: Iterable[int], target_ids: Iterable[int], resume: bool = False):
        """resume: the directory holds this run's files, cut to whole rows by the caller
        (fleet/recorder_resume.py); append to them instead of starting over."""
        self.out_dir = Path(out_dir)
        if not resume:
            prepare_run_dir(self.out_dir)
            write_json_atomic(self.out_dir / SCENARIO_FILE, scenario)
        (self.out_dir / TRACKS_DIR).mkdir(exist_ok=True)
        self._uav = {int(i): _CsvAppender(uav_track_path(self.out_dir, int(i)), UAV_COLUMNS,
                                          resume) for i in uav_ids}
        self._target = {int(j): _CsvAppender(target_track_path(self.out_dir, int(j)),
                                             TARGET_COLUMNS, resume) for j in target_ids}
        self._visits = _CsvAppender(self.out_dir / VISITS_FILE, VISIT_COLUMNS, resume)
        self._events = _CsvAppender(self.out_dir / EVENTS_FILE, EVENT_COLUMNS, resume)
        self.finished = False

    def uav_sample(self, uav_id: int, s: UavSample) -> None:
        self._uav[uav_id].row((s.t_s, s.x_m, s.y_m, s.z_m, s.heading_rad, s.v_m_s,
                               s.omega_rad_s, s.energy_j, s.solar_w, s.sunlit))

    def target_sample(self, target_id: int, s: TargetSample) -> None:
        self._target[target_id].row((s.t_s, s.x_m, s.y_m))

    def visit(self, v: VisitRecord) -> None:
        self._visits.row((v.t_s, v.target, v.uav, v.end_s))

    def event(self, e: EventRecord) -> None:
        self._events.row((e.t_s, e.uav, e.kind, e.target, e.detail))

    @property
    def plots_dir(self) -> Path:
        path = self.out_dir / PLOTS_DIR
        path.mkdir(exist_ok=True)
        return path

    def flush(self) -> None:
        for f in self._all():
            f.flush()

    def finish(self, report: dict[str, Any]) -> Path:
        """Close every CSV, then write report.json (last, atomically)."""
        self.close()
        path = self.out_dir / REPORT_FILE
        write_json_atomic(path, report)
        self.finished = True
        return path

    def close(self) -> None:
        for f in self._all():
            f.close()

    def _all(self) -> list[_CsvAppender]:
        return [*self._uav.values(), *self._target.values(), self._visits, self._events]

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def prepare_run_dir(out_dir: Path, stale_globs: tuple[str, ...] = ()) -> None:
    """An empty directory, or an earlier run directory whose files are cleared; `stale_globs`:
    more of a harness's own files (relative patterns) to clear, e.g. the SITL fleet's logs."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a directory")
    if out_dir.is_dir():
        entries = [p for p in out_dir.iterdir() if not p.name.startswith(".")]
        if entries and not (out_dir / SCENARIO_FILE).exists():
            raise UserError(f"{out_dir}: directory is not empty and is not a run directory; "
                            "choose a new --out")
        # Files of an earlier run would otherwise sit next to this run's and describe another
        # mission; only our own file patterns are removed.
        (out_dir / REPORT_FILE).unlink(missing_ok=True)
        patterns = (f"{TRACKS_DIR}/*.csv", f"{PLOTS_DIR}/*.png", *stale_globs)
        for stale in [p for pattern in patterns for p in out_dir.glob(pattern)]:
            stale.unlink()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out_dir}: cannot create the run directory: {exc.strerror}") from exc


# --- reading back (tests, evaluate, plots of a finished run) -----------------------------------

def read_csv(path: Path) -> dict[str, list[float]]:
    """A numeric run-directory CSV (tracks, visits) as columns of floats."""
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        cols: dict[str, list[float]] = {name: [] for name in header}
        for row in reader:
            for name, value in zip(header, row):
                cols[name].append(float(value))
    return cols


def read_events(run_dir: Path) -> list[EventRecord]:
    with open(Path(run_dir) / EVENTS_FILE, encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [EventRecord(float(r["t_s"]), int(r["uav"]), r["kind"],
                        int(r["target"]) if r["target"] else None, r["detail"]) for r in rows]


def read_visits(run_dir: Path) -> list[VisitRecord]:
    cols = read_csv(Path(run_dir) / VISITS_FILE)
    return [VisitRecord(t, int(j), int(i), e) for t, j, i, e in
            zip(cols["t_s"], cols["target"], cols["uav"], cols["end_s"])]
