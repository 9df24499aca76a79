"""YAML scenario -> validated, fully resolved `Scenario` (and back, for a run's scenario.json).

The schema is documented field by field in docs/scenario.md; every bound enforced here is
listed there. Every problem becomes one `ScenarioError` naming the file, the field path
(`uavs[1].max_speed_m_s`) and what is wrong, so the CLI can print one line and exit 2.

Unit variants (`battery_capacity_wh` or `battery_capacity_j`, `heading_deg` or `heading_rad`,
`azimuth_deg` or `azimuth_rad`) exist so that people can write the convenient unit while
`scenario_to_dict` writes the internal one and the round trip stays exact to the bit.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml
from shapely.geometry import Point, Polygon
from shapely.validation import explain_validity

from autonomy.energy import PowerModel, SolarPanel
from autonomy.errors import ScenarioError
from autonomy.scenario import (
    Area, Building, GeoOrigin, PlannerSettings, Pose, Scenario, SunSpec, SunState, TargetSpec,
    UavSpec, Waypoint,
)

J_PER_WH = 3600.0

# Closed-world choices for the planner's string settings (docs/scenario.md lists them).
PLANNER_CHOICES: dict[str, tuple[str, ...]] = {
    "uncertainty": ("linear", "quadratic", "step"),
    "speed_policy": ("v_opt", "v_max"),
    "policy": ("nn_lambda", "nn_distance", "max_gamma", "random", "rollout",
            "rollout_planned"),
    "shadow_rule": ("no_margin", "energy_margin"),
    "target_knowledge": ("known", "position_only"),
}

# (lower, upper, lower_open, upper_open) per numeric planner field; fields another issue adds
# later without an entry here only need to be finite and of the right type.
PLANNER_BOUNDS: dict[str, tuple[float | None, float | None, bool, bool]] = {
    "step_s": (0.0, 600.0, True, False),
    "horizon_s": (0.0, 86400.0, True, False),
    "max_nodes": (1, 10_000_000, False, False),
    "deadline_s": (0.0, 3600.0, True, False),
    "goal_bias": (0.0, 1.0, False, False),
    "safety_radius_m": (0.0, 1000.0, False, False),
    "shadow_margin_m": (0.0, 1000.0, False, False),
    "sigma_s": (0.0, 86400.0, False, False),
    "d_safe_m": (0.0, 1000.0, False, False),
    "energy_reserve_j": (0.0, 1e9, False, False),
    "rollout_depth": (1, 4, False, False),
    "rollout_detour": (1.0, 10.0, False, False),
    "target_fix_period_s": (0.0, 86400.0, False, False),
    "reverse_penalty_m": (0.0, 1000.0, False, False),
}

MAX_AREA_COORD_M = 50_000.0     # |corner| bound: farther, the flat local frame is too coarse
MAX_DURATION_S = 7 * 86400.0
# Lower, shadows run for kilometres (h / tan(elevation)) and the panel harvests almost nothing.
MIN_SUN_ELEVATION_DEG = 1.0
MAX_SUN_UPDATES = 100_000       # each is a solar-position and a shadow computation
MAX_FILE_BYTES = 64 * 2**20     # 10^5 inline buildings fit; the whole file is held in memory

# --- limits across fields ------------------------------------------------------------------
# Each field's own bound says nothing about the products of fields that the code allocates
# (`planner: {step_s: 1e-9}` is in range, and a plan then asked numpy for 1.46 TiB). Each
# limit below protects one allocation, named with its rough cost at the limit; they are
# checked by `_check_limits` (every command loads scenarios here) and listed in
# docs/scenario.md, "Limits across fields". Bytes per item were measured on the shipped
# scenarios (tracemalloc peaks) or counted from the array shapes.

# Time steps of one plan: planner.horizon_s / planner.step_s, times planner.rollout_depth for
# the rollout policies (their look-ahead spans depth horizons). Alg. 1
# (autonomy.rrt.plan_intercepts) allocates np.arange(steps + 1) and, per target, its predicted
# positions at every step (~40 B per step and target, 8 B of it shared); position_only
# predictions (autonomy.predict) and the rollout look-ahead (autonomy.choice) ~16-24 B more.
# At the limit: ~40-80 MB per target and plan.
MAX_HORIZON_STEPS = 1_000_000
# Plan steps x targets (at least 1): every decision predicts every candidate target over the
# horizon, ~40-80 B per step and target (see above). At the limit: ~0.2-0.3 GB per decision.
MAX_HORIZON_TARGET_STEPS = 4_000_000
# Tree vertices x targets: the RRT tree of a decision is allocated at its full capacity,
# 2 x planner.max_nodes vertices when it serves several targets (autonomy.rrt
# SHARED_TREE_BUDGET), with one "pursuit started" flag per vertex and target (1 B, calloc'd).
# At the limit: ~0.2 GB of flags (the tree's own arrays, ~80 B per vertex, are bounded by
# max_nodes alone: ~1.6 GB of address space at its bound of 10^7, ~0.3 GB of it touched).
MAX_TREE_TARGET_FLAGS = 200_000_000
# Cells of one planning grid: area of D / DEFAULT_CELL_M^2 (autonomy.plan_grid, 1 m cells),
# built per sun state: ~37 B per cell at the peak of a build (measured: meshgrid, rasterised
# masks), 1 B per cell for each grid kept (up to 8 per motion check, 2 checks per planner).
# At the limit (16 km^2, e.g. 4 km x 4 km): ~0.6 GB while building, 16 MB per kept grid.
MAX_PLAN_GRID_CELLS = 16_000_000
# The mission's time grid: T / dt + 1 ticks, at dt = `MISSION_DT_S` (the default tick of
# `simulate` / `evaluate` and the recorder's row period; `--dt` below it is checked against
# the same limits by those commands): t_grid, 8 B per tick.
MISSION_DT_S = 0.25
MAX_MISSION_TICKS = 10_000_000
# Ticks x (UAVs + targets): the per-tick history of autonomy.mission.simulate (UAV states,
# 64 B per UAV and tick, plus ~40 B of copies in the summaries; target positions and
# coverage, ~20 B per target and tick, ~40 B while built) and of fleet.recorder (the same
# row arrays). At the limit: ~1 GB.
MAX_MISSION_SAMPLES = 10_000_000
# Ticks x UAVs x (UAVs - 1): the pairwise separation array of the mission summary
# (autonomy.mission._uav_summaries: (ticks, U, U, 2) differences and their norms, ~24 B per
# pair and tick). At the limit: ~0.5 GB.
MAX_MISSION_UAV_PAIR_SAMPLES = 20_000_000
# UAVs x targets: the coverage matrix of every tick (autonomy.mission.coverage_matrix:
# (U, N, 2) differences, distances and masks, ~25 B per pair) and the open-visit matrix.
# At the limit: ~25 MB per tick (each tick also tests LoS for the pairs in range).
MAX_COVERAGE_PAIRS = 1_000_000
# Waypoints of one target: its Trajectory arrays (24 B each) and Waypoint objects (~200 B),
# and the lower bound (autonomy.bound) rebuilds the polylines inside every sampled window.
# At the limit: ~25 MB per target.
MAX_WAYPOINTS_PER_TARGET = 100_000
# All targets' waypoints together (same costs): at the limit ~0.25 GB.
MAX_WAYPOINTS = 1_000_000
# Waypoints of one target inside one planner horizon (an open window of horizon_s): the
# target emulator of `sunpatrol sim` publishes them with the two window ends as one zenoh
# target state, which must fit the codec's 64 KiB payload (fleet.codec.MAX_PAYLOAD_BYTES:
# at most ~57.7 B per point with the longest numbers, so 900 + 2 points: ~52 KB).
MAX_WAYPOINTS_PER_HORIZON = 900
# Buildings: the World keeps each as a shapely polygon (prepared), prism edge arrays and the
# grown obstacle union, ~1.7 KB per small building (measured: 66 MB for 40 000); `check` and
# the LoS index build cost ~1.2 ms each. At the limit: ~0.2 GB, ~2 min to check.
MAX_BUILDINGS = 100_000
# Footprint and hole vertices of all buildings: 72 B per edge in each PrismSet (buildings,
# obstacles, each cached shadow set: up to 64) plus shapely's coordinates. At the limit:
# ~0.1 GB per prism set.
MAX_BUILDING_VERTICES = 1_000_000


# --- YAML with the errors people actually make ---------------------------------------------

class _StrictLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # libyaml: ~5x faster
    """safe_load that rejects duplicate keys (silently keeping the last one hides typos) and
    reads YAML 1.2 floats such as `1e3`, which YAML 1.1 would leave as strings."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    loader.flatten_mapping(node)
    out: dict = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if not isinstance(key, (str, int, float, bool)) and key is not None:
            raise yaml.constructor.ConstructorError(
                None, None, "mapping keys must be plain scalars", key_node.start_mark)
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+][0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _one_line(text: str, limit: int = 300) -> str:
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[:limit] + "..."


def read_yaml(path: str | os.PathLike) -> Any:
    """Parse a YAML file; every failure is a one-line `ScenarioError` naming the file."""
    name = str(path)
    try:
        info = os.stat(path)
        if stat.S_ISDIR(info.st_mode):
            raise IsADirectoryError
        if not stat.S_ISREG(info.st_mode):
            # Opening a FIFO with no writer blocks for ever; a device may never end.
            raise ScenarioError("not a regular file (a FIFO, device or socket)", file=name)
        if info.st_size > MAX_FILE_BYTES:
            raise ScenarioError(f"{info.st_size} bytes: larger than any scenario or config "
                                f"({MAX_FILE_BYTES // 2**20} MiB)", file=name)
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError("file not found", file=name) from None
    except NotADirectoryError:
        raise ScenarioError("file not found (a parent is not a directory)", file=name) from None
    except IsADirectoryError:
        raise ScenarioError("is a directory, not a scenario file", file=name) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"not UTF-8 text ({exc.reason} at byte {exc.start})",
                            file=name) from None
    except ValueError as exc:   # an embedded NUL in the path
        raise ScenarioError(f"not a usable path: {exc}", file=name[:200]) from None
    except OSError as exc:
        raise ScenarioError(f"cannot read: {exc.strerror or exc}", file=name) from None
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1} column {mark.column + 1}: " if mark else ""
        what = " ".join(str(part) for part in (exc.context, exc.problem) if part)
        raise ScenarioError(f"invalid YAML: {where}{_one_line(what)}", file=name) from None
    except yaml.YAMLError as exc:
        # e.g. a control character: the reader's message spans two lines.
        raise ScenarioError(f"invalid YAML: {_one_line(str(exc))}", file=name) from None
    except RecursionError:
        raise ScenarioError("invalid YAML: nested too deeply", file=name) from None
    except ValueError as exc:  # an integer literal of more than 4300 digits (int() refuses it)
        raise ScenarioError(f"invalid YAML: {_one_line(str(exc))}", file=name) from None


# --- typed field access with located errors -------------------------------------------------

_MISSING = object()


@dataclass(frozen=True)
class _Ctx:
    file: str | None
    base_dir: Path | None
    origin: GeoOrigin | None = None     # set once parsed: GeoJSON is projected around it

    def error(self, field: str | None, problem: str) -> ScenarioError:
        return ScenarioError(problem, file=self.file, field=field or None)


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _type_name(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return f"the string {value!r}" if len(value) <= 40 else "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _mapping(ctx: _Ctx, value: Any, path: str, allowed: tuple[str, ...],
             required: tuple[str, ...] = ()) -> dict:
    if not isinstance(value, dict):
        raise ctx.error(path, f"expected a mapping, got {_type_name(value)}")
    for key in value:
        if key not in allowed:
            shown = ", ".join(allowed)
            # repr for a key with a newline or control character: the message stays one line.
            name = key if isinstance(key, str) and key.isprintable() else repr(key)
            raise ctx.error(_join(path, name), f"unknown key (allowed here: {shown})")
    for key in required:
        if key not in value:
            raise ctx.error(_join(path, key), "required field is missing")
    return value


def _list(ctx: _Ctx, value: Any, path: str, *, min_len: int = 0) -> list:
    if not isinstance(value, list):
        raise ctx.error(path, f"expected a list, got {_type_name(value)}")
    if len(value) < min_len:
        raise ctx.error(path, f"needs at least {min_len} entries, got {len(value)}")
    return value


def _number_value(ctx: _Ctx, value: Any, path: str, *, lo: float | None = None,
                  hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
                  integer: bool = False) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an integer" if integer else "a number"
        raise ctx.error(path, f"expected {kind}, got {_type_name(value)}")
    if integer:
        if isinstance(value, float):
            if not (math.isfinite(value) and value.is_integer()):
                raise ctx.error(path, f"expected an integer, got {value!r}")
            value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:       # an integer literal beyond any float (YAML has no limit)
            raise ctx.error(path, "must be a finite number, got an integer too large for "
                                  "a float") from None
        if not math.isfinite(value):
            raise ctx.error(path, f"must be a finite number, got {value!r}")
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise ctx.error(path, f"{_shown(value)} is out of range: must be {_range_text(lo, hi, lo_open, hi_open)}")
    if hi is not None and (value > hi or (hi_open and value == hi)):
        raise ctx.error(path, f"{_shown(value)} is out of range: must be {_range_text(lo, hi, lo_open, hi_open)}")
    return value


def _shown(value: float | int) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:12]}...({len(text)} digits)"


def _range_text(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        return f"{'>' if lo_open else '>='} {lo:g} and {'<' if hi_open else '<='} {hi:g}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"{'<' if hi_open else '<='} {hi:g}"


def _number(ctx: _Ctx, m: Mapping, key: str, path: str, default: Any = _MISSING,
            **bounds) -> Any:
    if key not in m:
        if default is _MISSING:
            raise ctx.error(_join(path, key), "required field is missing")
        return default
    return _number_value(ctx, m[key], _join(path, key), **bounds)


def _string(ctx: _Ctx, m: Mapping, key: str, path: str, default: Any = _MISSING,
            choices: tuple[str, ...] | None = None) -> Any:
    if key not in m:
        if default is _MISSING:
            raise ctx.error(_join(path, key), "required field is missing")
        return default
    value = m[key]
    if not isinstance(value, str):
        raise ctx.error(_join(path, key), f"expected a string, got {_type_name(value)}")
    if choices is not None and value not in choices:
        raise ctx.error(_join(path, key), f"{value!r} is not one of: {', '.join(choices)}")
    return value


def _bool(ctx: _Ctx, m: Mapping, key: str, path: str, default: bool) -> bool:
    if key not in m:
        return default
    value = m[key]
    if not isinstance(value, bool):
        raise ctx.error(_join(path, key), f"expected true or false, got {_type_name(value)}")
    return value


def _one_of_units(ctx: _Ctx, m: Mapping, path: str, keys: tuple[str, str],
                  scales: tuple[float, float], required: bool, **bounds) -> float | None:
    """A quantity that may be written in either of two units (exactly one of the keys).
    Bounds apply in the first key's unit."""
    present = [k for k in keys if k in m]
    if len(present) > 1:
        raise ctx.error(_join(path, keys[1]), f"give either {keys[0]} or {keys[1]}, not both")
    if not present:
        if required:
            raise ctx.error(_join(path, keys[0]), f"required field is missing (or {keys[1]})")
        return None
    key = present[0]
    value = _number_value(ctx, m[key], _join(path, key))
    if key == keys[1]:
        in_first = value * scales[1] / scales[0]
        _check_converted(ctx, in_first, _join(path, key), keys[0], **bounds)
    else:
        _number_value(ctx, value, _join(path, key), **bounds)
    return value * (scales[0] if key == keys[0] else scales[1])


def _check_converted(ctx: _Ctx, value: float, path: str, unit_key: str, **bounds) -> None:
    try:
        _number_value(ctx, value, path, **bounds)
    except ScenarioError as exc:
        raise ctx.error(path, f"{exc.problem} (in the unit of {unit_key})") from None


def _identifier(ctx: _Ctx, m: Mapping, path: str, *, integer: bool) -> Any:
    if "id" not in m:
        raise ctx.error(_join(path, "id"), "required field is missing")
    value = m["id"]
    if integer:
        return _number_value(ctx, value, _join(path, "id"), lo=0, hi=2**31 - 1, integer=True)
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise ctx.error(_join(path, "id"), f"expected a string or integer, got {_type_name(value)}")
    text = str(value)
    if not text.strip():
        raise ctx.error(_join(path, "id"), "must not be empty")
    return text


def _xy(ctx: _Ctx, value: Any, path: str) -> tuple[float, float]:
    pair = _list(ctx, value, path)
    if len(pair) != 2:
        raise ctx.error(path, f"expected [east_m, north_m], got {len(pair)} numbers")
    lim = 2.0 * MAX_AREA_COORD_M      # buildings may stand outside D (their shadows reach in)
    return (_number_value(ctx, pair[0], _join(path, 0), lo=-lim, hi=lim),
            _number_value(ctx, pair[1], _join(path, 1), lo=-lim, hi=lim))


def _ring(ctx: _Ctx, value: Any, path: str) -> tuple[tuple[float, float], ...]:
    pts = [_xy(ctx, p, _join(path, i)) for i, p in enumerate(_list(ctx, value, path))]
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts = pts[:-1]          # closing vertex repeated, as in GeoJSON: accepted, dropped
    if len(set(pts)) < 3:
        raise ctx.error(path, "a polygon ring needs at least 3 distinct vertices")
    return tuple(pts)


# --- sections --------------------------------------------------------------------------------

def _origin(ctx: _Ctx, value: Any) -> GeoOrigin:
    m = _mapping(ctx, value, "origin", ("lat_deg", "lon_deg", "alt_m"), ("lat_deg", "lon_deg"))
    return GeoOrigin(_number(ctx, m, "lat_deg", "origin", lo=-90.0, hi=90.0),
                     _number(ctx, m, "lon_deg", "origin", lo=-180.0, hi=180.0),
                     _number(ctx, m, "alt_m", "origin", 0.0, lo=-500.0, hi=9000.0))


def _area(ctx: _Ctx, value: Any) -> Area:
    keys = ("east_min_m", "east_max_m", "north_min_m", "north_max_m")
    m = _mapping(ctx, value, "area", keys, keys)
    lim = MAX_AREA_COORD_M
    e0, e1, n0, n1 = (_number(ctx, m, k, "area", lo=-lim, hi=lim) for k in keys)
    if e1 <= e0:
        raise ctx.error("area.east_max_m", f"must be greater than east_min_m ({e0:g})")
    if n1 <= n0:
        raise ctx.error("area.north_max_m", f"must be greater than north_min_m ({n0:g})")
    return Area(e0, e1, n0, n1)


def _sun(ctx: _Ctx, value: Any) -> SunSpec:
    m = _mapping(ctx, value, "sun", ("azimuth_deg", "azimuth_rad", "elevation_deg",
                                     "elevation_rad", "start_utc", "varying", "update_period_s"))
    rad = math.pi / 180.0
    has_fixed = any(k in m for k in ("azimuth_deg", "azimuth_rad", "elevation_deg", "elevation_rad"))
    if has_fixed and "start_utc" in m:
        raise ctx.error("sun.start_utc", "give either a fixed azimuth/elevation or start_utc, not both")
    if has_fixed:
        for key in ("varying", "update_period_s"):
            if key in m:
                raise ctx.error(_join("sun", key), "only applies with start_utc (the fixed sun never moves)")
        az = _one_of_units(ctx, m, "sun", ("azimuth_deg", "azimuth_rad"), (rad, 1.0), True,
                           lo=0.0, hi=360.0, hi_open=True)
        el = _one_of_units(ctx, m, "sun", ("elevation_deg", "elevation_rad"), (rad, 1.0), True,
                           lo=MIN_SUN_ELEVATION_DEG, hi=90.0)
        return SunSpec(fixed=SunState(az, el))
    if "start_utc" not in m:
        raise ctx.error("sun", "give azimuth_deg + elevation_deg (fixed sun) or start_utc (computed)")
    start = m["start_utc"]
    if hasattr(start, "isoformat"):     # YAML reads an unquoted timestamp as a datetime
        start = start.isoformat()
    if not isinstance(start, str):
        raise ctx.error("sun.start_utc", f"expected an ISO-8601 date-time, got {_type_name(start)}")
    from autonomy.sun import parse_utc  # sun imports scenario; import here to avoid a cycle

    try:
        parse_utc(start)
    except ScenarioError as exc:
        raise ctx.error("sun.start_utc", exc.problem) from None
    return SunSpec(start_utc_iso=start, varying=_bool(ctx, m, "varying", "sun", False),
                   update_period_s=_number(ctx, m, "update_period_s", "sun", 60.0,
                                           lo=0.0, hi=86400.0, lo_open=True))


def _building(ctx: _Ctx, value: Any, path: str) -> Building:
    m = _mapping(ctx, value, path, ("id", "footprint_m", "holes_m", "height_m"),
                 ("id", "footprint_m", "height_m"))
    bid = _identifier(ctx, m, path, integer=False)
    shell = _ring(ctx, m["footprint_m"], _join(path, "footprint_m"))
    holes = tuple(_ring(ctx, h, _join(_join(path, "holes_m"), i))
                  for i, h in enumerate(_list(ctx, m.get("holes_m", []), _join(path, "holes_m"))))
    height = _number(ctx, m, "height_m", path, lo=0.0, hi=1000.0, lo_open=True)
    poly = Polygon(shell, holes=list(holes))
    if not poly.is_valid:
        raise ctx.error(_join(path, "footprint_m"),
                        f"polygon is not simple: {explain_validity(poly)}")
    if poly.area <= 0.0:
        raise ctx.error(_join(path, "footprint_m"), "polygon has zero area")
    return Building(bid, shell, height, holes)


def _geojson_buildings(ctx: _Ctx, value: Any) -> tuple[Building, ...]:
    from autonomy.geojson import DEFAULT_HEIGHT_M, DEFAULT_LEVEL_HEIGHT_M, import_buildings

    path = "buildings_geojson"
    m = _mapping(ctx, value, path, ("file", "default_height_m", "level_height_m", "id_prefix"),
                 ("file",))
    name = _string(ctx, m, "file", path)
    file = Path(name)
    if not file.is_absolute() and ctx.base_dir is not None:
        file = ctx.base_dir / file
    default_h = _number(ctx, m, "default_height_m", path, DEFAULT_HEIGHT_M,
                        lo=0.0, hi=1000.0, lo_open=True)
    level_h = _number(ctx, m, "level_height_m", path, DEFAULT_LEVEL_HEIGHT_M,
                      lo=0.0, hi=20.0, lo_open=True)
    prefix = _string(ctx, m, "id_prefix", path, "")
    try:
        result = import_buildings(file, ctx.origin, default_height_m=default_h,
                                  level_height_m=level_h)
    except ScenarioError as exc:
        raise ctx.error(_join(path, "file"), f"{exc.render()}") from None
    return tuple(dataclasses.replace(b, id=prefix + b.id) for b in result.buildings)


def _pose(ctx: _Ctx, value: Any, path: str) -> Pose:
    m = _mapping(ctx, value, path, ("east_m", "north_m", "heading_deg", "heading_rad"),
                 ("east_m", "north_m"))
    heading = _one_of_units(ctx, m, path, ("heading_deg", "heading_rad"), (math.pi / 180.0, 1.0),
                            False, lo=-360.0, hi=360.0)
    return Pose(_number(ctx, m, "east_m", path), _number(ctx, m, "north_m", path),
                0.0 if heading is None else heading)


_POWER_BOUNDS: dict[str, tuple[float, float, bool]] = {
    # field: (lower, upper, lower_open)
    "blade_profile_power_w": (0.0, 100_000.0, False),
    "induced_power_w": (0.0, 100_000.0, False),
    # Eq. 4 divides by U_tip^2 and mu^4 and takes sqrt(sqrt(1 + x^2) - x), x = v^2 / (2 mu^2):
    # with mu near 0 that underflows (5e-324^2 = 0) or cancels to a tiny negative number
    # (x > ~1e8), so both have a physical floor (real rotors: U_tip ~ 100 m/s, mu ~ 4 m/s).
    "tip_speed_m_s": (1.0, 1000.0, False),
    "mean_induced_velocity_m_s": (0.1, 100.0, False),
    "fuselage_drag_ratio": (0.0, 10.0, False),
    "air_density_kg_m3": (0.0, 2.0, True),
    "rotor_solidity": (0.0, 1.0, True),
    "rotor_disc_area_m2": (0.0, 100.0, True),
}


def _power(ctx: _Ctx, value: Any, path: str) -> PowerModel:
    m = _mapping(ctx, value, path, tuple(_POWER_BOUNDS))
    base = PowerModel()
    kwargs = {k: _number(ctx, m, k, path, getattr(base, k), lo=lo, hi=hi, lo_open=lo_open)
              for k, (lo, hi, lo_open) in _POWER_BOUNDS.items()}
    return PowerModel(**kwargs)


def _solar(ctx: _Ctx, value: Any, path: str) -> SolarPanel:
    m = _mapping(ctx, value, path, ("efficiency", "area_m2", "irradiance_w_m2"))
    base = SolarPanel()
    return SolarPanel(_number(ctx, m, "efficiency", path, base.efficiency, lo=0.0, hi=1.0),
                      _number(ctx, m, "area_m2", path, base.area_m2, lo=0.0, hi=100.0),
                      _number(ctx, m, "irradiance_w_m2", path, base.irradiance_w_m2,
                              lo=0.0, hi=1500.0))


_UAV_KEYS = ("id", "start", "max_speed_m_s", "max_yaw_rate_rad_s", "footprint_radius_m",
             "observation_angle_deg", "battery_capacity_wh", "battery_capacity_j",
             "initial_energy_wh", "initial_energy_j", "solar", "power")


def _uav(ctx: _Ctx, value: Any, path: str, defaults: Mapping, altitude_m: float) -> UavSpec:
    if isinstance(value, dict):
        merged = dict(defaults)
        # A per-UAV unit variant replaces the default written in the other unit.
        for pair in (("footprint_radius_m", "observation_angle_deg"),
                     ("battery_capacity_wh", "battery_capacity_j"),
                     ("initial_energy_wh", "initial_energy_j")):
            if any(k in value for k in pair):
                for k in pair:
                    merged.pop(k, None)
        merged.update(value)
        value = merged
    m = _mapping(ctx, value, path, _UAV_KEYS, ("id", "start"))
    base = UavSpec(0, Pose(0.0, 0.0))
    if "footprint_radius_m" in m and "observation_angle_deg" in m:
        raise ctx.error(_join(path, "observation_angle_deg"),
                        "give either footprint_radius_m or observation_angle_deg, not both")
    if "observation_angle_deg" in m:
        alpha = _number(ctx, m, "observation_angle_deg", path, lo=0.0, hi=180.0,
                        lo_open=True, hi_open=True)
        radius = altitude_m * math.tan(math.radians(alpha) / 2.0)     # eq. 6
    else:
        radius = _number(ctx, m, "footprint_radius_m", path, base.footprint_radius_m,
                         lo=0.0, hi=100_000.0, lo_open=True)
    capacity = _one_of_units(ctx, m, path, ("battery_capacity_wh", "battery_capacity_j"),
                             (J_PER_WH, 1.0), False, lo=0.0, hi=100_000.0, lo_open=True)
    capacity = base.battery_capacity_j if capacity is None else capacity
    initial = _one_of_units(ctx, m, path, ("initial_energy_wh", "initial_energy_j"),
                            (J_PER_WH, 1.0), False, lo=0.0, hi=100_000.0)
    if initial is not None and initial > capacity:
        key = "initial_energy_wh" if "initial_energy_wh" in m else "initial_energy_j"
        raise ctx.error(_join(path, key), "exceeds the battery capacity")
    return UavSpec(
        id=_identifier(ctx, m, path, integer=True),
        start=_pose(ctx, m["start"], _join(path, "start")),
        max_speed_m_s=_number(ctx, m, "max_speed_m_s", path, base.max_speed_m_s,
                              lo=0.0, hi=100.0, lo_open=True),
        max_yaw_rate_rad_s=_number(ctx, m, "max_yaw_rate_rad_s", path, base.max_yaw_rate_rad_s,
                                   lo=0.0, hi=20.0, lo_open=True),
        footprint_radius_m=radius,
        battery_capacity_j=capacity,
        initial_energy_j=initial,
        solar=_solar(ctx, m.get("solar", {}), _join(path, "solar")),
        power=_power(ctx, m.get("power", {}), _join(path, "power")),
    )


def _waypoint(ctx: _Ctx, value: Any, path: str) -> Waypoint:
    if isinstance(value, list):
        if len(value) != 3:
            raise ctx.error(path, f"expected [t_s, east_m, north_m], got {len(value)} numbers")
        t, e, n = (_number_value(ctx, v, _join(path, i)) for i, v in enumerate(value))
        if t < 0.0:
            raise ctx.error(_join(path, 0), f"time {t:g} s is before the mission start (0 s)")
        return Waypoint(t, e, n)
    m = _mapping(ctx, value, path, ("t_s", "east_m", "north_m"), ("t_s", "east_m", "north_m"))
    return Waypoint(_number(ctx, m, "t_s", path, lo=0.0), _number(ctx, m, "east_m", path),
                    _number(ctx, m, "north_m", path))


def _target(ctx: _Ctx, value: Any, path: str, area: Area) -> TargetSpec:
    m = _mapping(ctx, value, path, ("id", "waypoints"), ("id", "waypoints"))
    wpath = _join(path, "waypoints")
    raw = _list(ctx, m["waypoints"], wpath, min_len=1)
    _count_limit(ctx, raw, wpath, "waypoints", MAX_WAYPOINTS_PER_TARGET,
                 "MAX_WAYPOINTS_PER_TARGET")
    wps = tuple(_waypoint(ctx, w, _join(wpath, i)) for i, w in enumerate(raw))
    for i, (a, b) in enumerate(zip(wps, wps[1:]), start=1):
        if b.t_s <= a.t_s:
            raise ctx.error(_join(wpath, i), f"waypoint times must increase: {b.t_s:g} s after "
                                             f"{a.t_s:g} s")
    for i, w in enumerate(wps):
        # D is convex, so straight legs between waypoints inside it stay inside it.
        if not area.contains(w.east_m, w.north_m):
            raise ctx.error(_join(wpath, i), f"trajectory leaves the area D at "
                                             f"({w.east_m:g}, {w.north_m:g}) m")
    return TargetSpec(_identifier(ctx, m, path, integer=True), wps)


def _planner_kind(f: dataclasses.Field) -> tuple[str, bool]:
    """('bool' | 'int' | 'float' | 'str' | other, optional) from a field's annotation, which is
    a string here (`from __future__ import annotations` in autonomy.scenario)."""
    text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    parts = [p.strip() for p in text.replace("Optional[", "").rstrip("]").split("|")]
    optional = "None" in parts
    kinds = [p for p in parts if p != "None"]
    return (kinds[0] if len(kinds) == 1 else text), optional


def _planner(ctx: _Ctx, value: Any) -> PlannerSettings:
    fields = {f.name: f for f in dataclasses.fields(PlannerSettings)}
    m = _mapping(ctx, value, "planner", tuple(fields))
    kwargs = {}
    for key, raw in m.items():
        kind, optional = _planner_kind(fields[key])
        path = _join("planner", key)
        if raw is None and optional:
            kwargs[key] = None
        elif kind == "bool":
            kwargs[key] = _bool(ctx, m, key, "planner", False)
        elif kind in ("int", "float"):
            lo, hi, lo_open, hi_open = PLANNER_BOUNDS.get(key, (None, None, False, False))
            kwargs[key] = _number_value(ctx, raw, path, lo=lo, hi=hi, lo_open=lo_open,
                                        hi_open=hi_open, integer=kind == "int")
        elif kind == "str":
            kwargs[key] = _string(ctx, m, key, "planner", choices=PLANNER_CHOICES.get(key))
        else:
            raise ctx.error(path, "this setting cannot be given in a scenario file")
    return PlannerSettings(**kwargs)


def _planner_dict(p: PlannerSettings) -> dict:
    """The settings a scenario file can hold (plain bool / int / float / str, optional)."""
    return {f.name: getattr(p, f.name) for f in dataclasses.fields(p)
            if _planner_kind(f)[0] in ("bool", "int", "float", "str")}


def _unique(ctx: _Ctx, items, section: str) -> None:
    seen: dict = {}
    for i, item in enumerate(items):
        if item.id in seen:
            raise ctx.error(f"{section}[{i}].id", f"duplicate id {item.id!r} "
                                                  f"(also {section}[{seen[item.id]}])")
        seen[item.id] = i


# --- cross-field checks that need geometry ------------------------------------------------

def _check_sun_up(ctx: _Ctx, scenario: Scenario) -> None:
    from autonomy.sun import sun_at

    spec = scenario.sun
    if spec.fixed is not None:
        return
    times = [0.0]
    if spec.varying:
        updates = scenario.duration_s / spec.update_period_s
        if updates > MAX_SUN_UPDATES:
            raise ctx.error("sun.update_period_s", f"{updates:.0f} sun updates over the mission "
                                                   f"(at most {MAX_SUN_UPDATES}): raise the period")
        times = list(np.arange(0.0, scenario.duration_s, spec.update_period_s)) + [scenario.duration_s]
    for t in times:
        el = sun_at(spec, scenario.origin, float(t)).elevation_rad
        if el < math.radians(MIN_SUN_ELEVATION_DEG):
            where = "below the horizon" if el <= 0.0 else f"less than {MIN_SUN_ELEVATION_DEG:g} deg high"
            raise ctx.error("sun.start_utc", f"the sun is {where} at t = {t:g} s "
                                             f"(elevation {math.degrees(el):.1f} deg): "
                                             f"a solar UAV mission needs daylight")


def _check_uav_starts(ctx: _Ctx, scenario: Scenario) -> None:
    from autonomy.world import World

    z = scenario.altitude_m
    safety = scenario.planner.safety_radius_m
    tall = [(b, Polygon(b.footprint_m, holes=list(b.holes_m)))
            for b in scenario.buildings if b.height_m >= z]
    world = World.from_scenario(scenario) if scenario.uavs else None
    for i, u in enumerate(scenario.uavs):
        path = f"uavs[{i}].start"
        e, n = u.start.east_m, u.start.north_m
        if not scenario.area.contains(e, n):
            raise ctx.error(path, f"start ({e:g}, {n:g}) m is outside the area D")
        pt = Point(e, n)
        for b, poly in tall:
            if poly.covers(pt):
                raise ctx.error(path, f"start ({e:g}, {n:g}) m is inside building {b.id!r} "
                                      f"({b.height_m:g} m, taller than z = {z:g} m)")
            if safety > 0.0 and poly.distance(pt) < safety:
                raise ctx.error(path, f"start ({e:g}, {n:g}) m is within planner.safety_radius_m "
                                      f"= {safety:g} m of building {b.id!r}")
        if not bool(world.sunlit(np.array([[e, n]]), 0.0)[0]):
            raise ctx.error(path, f"start ({e:g}, {n:g}) m is in a building's shadow at t = 0 "
                                  f"(the UAV must start in sunlight)")


# --- limits across fields (the constants at the top) ---------------------------------------

_LIMITS_DOC = "limits across fields, docs/scenario.md"


def _over(ctx: _Ctx, field: str, what: str, limit: int, name: str, advice: str) -> ScenarioError:
    return ctx.error(field, f"{what}: more than the {limit:,} the stack can hold ({name}, "
                            f"{_LIMITS_DOC}): {advice}")


def _count_limit(ctx: _Ctx, items: list, field: str, what: str, limit: int, name: str) -> None:
    """A list too long to be worth parsing item by item."""
    if len(items) > limit:
        raise _over(ctx, field, f"{len(items):,} {what}", limit, name, f"use at most {limit:,}")


def plan_steps(planner: PlannerSettings) -> int:
    """Time steps of one plan's horizon (what Alg. 1 allocates per target)."""
    return max(1, math.ceil(planner.horizon_s / planner.step_s - 1e-9))


def _check_planner_limits(ctx: _Ctx, planner: PlannerSettings, n_targets: int) -> None:
    steps = planner.horizon_s / planner.step_s
    if steps > MAX_HORIZON_STEPS:
        raise _over(ctx, "planner.horizon_s / planner.step_s",
                    f"{steps:.4g} time steps per plan ({planner.horizon_s:g} s / "
                    f"{planner.step_s:g} s)", MAX_HORIZON_STEPS, "MAX_HORIZON_STEPS",
                    "raise step_s or shorten horizon_s")
    # Any run may use a rollout policy (`--policy`, `evaluate`): count its look-ahead always.
    look = plan_steps(planner) * planner.rollout_depth * max(1, n_targets)
    if look > MAX_HORIZON_TARGET_STEPS:
        raise _over(ctx, "planner.horizon_s / planner.step_s x planner.rollout_depth x targets",
                    f"{look:,} predicted target positions per decision ({plan_steps(planner):,} "
                    f"steps x {planner.rollout_depth} x {max(1, n_targets)} targets)",
                    MAX_HORIZON_TARGET_STEPS, "MAX_HORIZON_TARGET_STEPS",
                    "raise step_s, shorten horizon_s or use fewer targets")


def _check_tree_limits(ctx: _Ctx, planner: PlannerSettings, n_targets: int) -> None:
    from autonomy.rrt import SHARED_TREE_BUDGET

    share = SHARED_TREE_BUDGET if n_targets > 1 else 1.0
    flags = int(planner.max_nodes * share) * max(1, n_targets)
    if flags > MAX_TREE_TARGET_FLAGS:
        raise _over(ctx, "planner.max_nodes x targets",
                    f"{flags:,} tree-vertex x target flags per decision ({planner.max_nodes:,} "
                    f"nodes x {share:g} x {max(1, n_targets)} targets)", MAX_TREE_TARGET_FLAGS,
                    "MAX_TREE_TARGET_FLAGS", "lower max_nodes or use fewer targets")


def _check_waypoint_limits(ctx: _Ctx, scenario: Scenario) -> None:
    h = scenario.planner.horizon_s
    for j, t in enumerate(scenario.targets):
        times = np.fromiter((w.t_s for w in t.waypoints), dtype=float, count=len(t.waypoints))
        # The window (s, s + h) holding the most waypoints starts just before one of them.
        inside = np.searchsorted(times, times + h, side="left") - np.arange(len(times))
        most = int(inside.max())
        if most > MAX_WAYPOINTS_PER_HORIZON:
            first = times[int(inside.argmax())]
            raise _over(ctx, f"targets[{j}].waypoints / planner.horizon_s",
                        f"{most:,} waypoints within one {h:g} s horizon (from t = {first:g} s; "
                        f"the sim's target emulator publishes them in one bus message)",
                        MAX_WAYPOINTS_PER_HORIZON, "MAX_WAYPOINTS_PER_HORIZON",
                        "space the waypoints out or shorten planner.horizon_s")


def check_mission_size(scenario: Scenario, dt_s: float = MISSION_DT_S, *,
                       file: str | None = None, option: str | None = None) -> None:
    """The mission's arrays on a time grid of `dt_s` (`simulate` / `evaluate` `--dt`; the
    loader checks the default tick) against the limits above; `ScenarioError` if too big.
    `option` names the command-line option that chose dt, for the message."""
    ctx = _Ctx(file if file is not None else scenario.source_file, None)
    n_u, n_t = len(scenario.uavs), len(scenario.targets)
    ticks = math.ceil(scenario.duration_s / dt_s - 1e-9) + 1
    at = f" at {option} {dt_s:g} s" if option else f" at the {dt_s:g} s mission tick"
    grid = f"{scenario.duration_s:g} s / {dt_s:g} s"
    if ticks > MAX_MISSION_TICKS:
        raise _over(ctx, "duration_s", f"{ticks:,} mission ticks{at} ({grid})",
                    MAX_MISSION_TICKS, "MAX_MISSION_TICKS",
                    "shorten the mission or use a longer time step")
    samples = ticks * (n_u + n_t)
    if samples > MAX_MISSION_SAMPLES:
        raise _over(ctx, "duration_s x (uavs + targets)",
                    f"{samples:,} mission samples{at} ({ticks:,} ticks x {n_u} UAVs + {n_t} "
                    f"targets)", MAX_MISSION_SAMPLES, "MAX_MISSION_SAMPLES",
                    "shorten the mission or use fewer UAVs / targets")
    pairs = ticks * n_u * (n_u - 1)
    if pairs > MAX_MISSION_UAV_PAIR_SAMPLES:
        raise _over(ctx, "duration_s x uavs^2",
                    f"{pairs:,} UAV-pair separation samples{at} ({ticks:,} ticks x {n_u} x "
                    f"{n_u - 1} UAV pairs)", MAX_MISSION_UAV_PAIR_SAMPLES,
                    "MAX_MISSION_UAV_PAIR_SAMPLES", "shorten the mission or use fewer UAVs")


def _check_limits(ctx: _Ctx, scenario: Scenario) -> None:
    """Every limit across fields (the constants at the top of this module)."""
    from autonomy.plan_grid import DEFAULT_CELL_M

    a = scenario.area
    width, height = a.east_max_m - a.east_min_m, a.north_max_m - a.north_min_m
    cells = math.ceil(width / DEFAULT_CELL_M) * math.ceil(height / DEFAULT_CELL_M)
    if cells > MAX_PLAN_GRID_CELLS:
        raise _over(ctx, "area", f"{cells:,} planning-grid cells of {DEFAULT_CELL_M:g} m "
                                 f"({width:g} m x {height:g} m)", MAX_PLAN_GRID_CELLS,
                    "MAX_PLAN_GRID_CELLS", "make D smaller")
    _count_limit(ctx, list(scenario.buildings), "buildings", "buildings", MAX_BUILDINGS,
                 "MAX_BUILDINGS")
    vertices = sum(len(b.footprint_m) + sum(len(r) for r in b.holes_m)
                   for b in scenario.buildings)
    if vertices > MAX_BUILDING_VERTICES:
        raise _over(ctx, "buildings", f"{vertices:,} footprint and hole vertices",
                    MAX_BUILDING_VERTICES, "MAX_BUILDING_VERTICES",
                    "simplify the footprints or use fewer buildings")
    n_u, n_t = len(scenario.uavs), len(scenario.targets)
    if n_u * n_t > MAX_COVERAGE_PAIRS:
        raise _over(ctx, "uavs x targets", f"{n_u * n_t:,} UAV-target pairs ({n_u} x {n_t}) "
                                           f"in each tick's coverage matrix",
                    MAX_COVERAGE_PAIRS, "MAX_COVERAGE_PAIRS", "use fewer UAVs or targets")
    total = sum(len(t.waypoints) for t in scenario.targets)
    if total > MAX_WAYPOINTS:
        raise _over(ctx, "targets", f"{total:,} waypoints over all targets", MAX_WAYPOINTS,
                    "MAX_WAYPOINTS", "use fewer waypoints")
    _check_planner_limits(ctx, scenario.planner, n_t)
    _check_tree_limits(ctx, scenario.planner, n_t)
    _check_waypoint_limits(ctx, scenario)
    check_mission_size(scenario, MISSION_DT_S, file=ctx.file)


# --- public API ------------------------------------------------------------------------------

_TOP_KEYS = ("name", "origin", "area", "altitude_m", "duration_s", "seed", "sun", "buildings",
             "buildings_geojson", "uav_defaults", "uavs", "targets", "planner", "source_file")


def scenario_from_dict(data: dict, *, file: str | os.PathLike | None = None,
                       base_dir: str | os.PathLike | None = None) -> Scenario:
    """Validate a parsed scenario document. `file` is only used in messages (and recorded as
    `source_file`); relative paths inside the scenario (GeoJSON) resolve against `base_dir`,
    else against the file's directory, else the working directory."""
    name_of_file = None if file is None else str(file)
    if base_dir is None and file is not None:
        base_dir = Path(file).parent
    ctx = _Ctx(name_of_file, None if base_dir is None else Path(base_dir))
    if data is None:
        raise ctx.error(None, "the scenario is empty")
    m = _mapping(ctx, data, "", _TOP_KEYS, ("origin", "area", "altitude_m", "duration_s", "sun"))
    origin = _origin(ctx, m["origin"])
    area = _area(ctx, m["area"])
    altitude = _number(ctx, m, "altitude_m", "", lo=0.0, hi=10_000.0, lo_open=True)
    duration = _number(ctx, m, "duration_s", "", lo=0.0, hi=MAX_DURATION_S, lo_open=True)
    seed = _number(ctx, m, "seed", "", 0, lo=0, hi=2**63 - 1, integer=True)
    default_name = Path(name_of_file).stem if name_of_file else "scenario"
    name = _string(ctx, m, "name", "", default_name)
    source = _string(ctx, m, "source_file", "", None) if name_of_file is None else name_of_file
    sun = _sun(ctx, m["sun"])

    raw_buildings = _list(ctx, m.get("buildings", []), "buildings")
    _count_limit(ctx, raw_buildings, "buildings", "buildings", MAX_BUILDINGS, "MAX_BUILDINGS")
    buildings = [_building(ctx, b, f"buildings[{i}]") for i, b in enumerate(raw_buildings)]
    if "buildings_geojson" in m:
        imported = _geojson_buildings(dataclasses.replace(ctx, origin=origin),
                                      m["buildings_geojson"])
        inline_ids = {b.id for b in buildings}
        clash = next((b.id for b in imported if b.id in inline_ids), None)
        if clash is not None:
            raise ctx.error("buildings_geojson.id_prefix",
                            f"imported building id {clash!r} clashes with an inline building; "
                            f"set an id_prefix")
        buildings.extend(imported)
    _unique(ctx, buildings, "buildings")

    defaults = m.get("uav_defaults", {})
    defaults = _mapping(ctx, defaults, "uav_defaults", tuple(k for k in _UAV_KEYS
                                                             if k not in ("id", "start")))
    uavs = tuple(_uav(ctx, u, f"uavs[{i}]", defaults, altitude)
                 for i, u in enumerate(_list(ctx, m.get("uavs", []), "uavs")))
    _unique(ctx, uavs, "uavs")
    targets = tuple(_target(ctx, t, f"targets[{i}]", area)
                    for i, t in enumerate(_list(ctx, m.get("targets", []), "targets")))
    _unique(ctx, targets, "targets")
    planner = _planner(ctx, m.get("planner", {}))

    scenario = Scenario(name=name, origin=origin, area=area, altitude_m=altitude,
                        duration_s=duration, seed=seed, sun=sun, buildings=tuple(buildings),
                        uavs=uavs, targets=targets, planner=planner, source_file=source)
    _check_limits(ctx, scenario)        # before the checks below build the World
    _check_sun_up(ctx, scenario)
    _check_uav_starts(ctx, scenario)
    return scenario


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read and validate a scenario YAML file (see docs/scenario.md)."""
    return scenario_from_dict(read_yaml(path), file=path)


def scenario_to_dict(s: Scenario) -> dict:
    """The fully resolved scenario as plain JSON/YAML data in the scenario schema: buildings
    inline in local metres, internal units (J, rad), every default written out.
    `scenario_from_dict(scenario_to_dict(s))` gives back an equal `Scenario`."""
    if s.sun.fixed is not None:
        sun: dict = {"azimuth_rad": s.sun.fixed.azimuth_rad,
                     "elevation_rad": s.sun.fixed.elevation_rad}
    else:
        sun = {"start_utc": s.sun.start_utc_iso, "varying": s.sun.varying,
               "update_period_s": s.sun.update_period_s}
    out: dict = {
        "name": s.name,
        "origin": {"lat_deg": s.origin.lat_deg, "lon_deg": s.origin.lon_deg,
                   "alt_m": s.origin.alt_m},
        "area": {"east_min_m": s.area.east_min_m, "east_max_m": s.area.east_max_m,
                 "north_min_m": s.area.north_min_m, "north_max_m": s.area.north_max_m},
        "altitude_m": s.altitude_m,
        "duration_s": s.duration_s,
        "seed": s.seed,
        "sun": sun,
        "buildings": [_building_dict(b) for b in s.buildings],
        "uavs": [_uav_dict(u) for u in s.uavs],
        "targets": [{"id": t.id, "waypoints": [[w.t_s, w.east_m, w.north_m] for w in t.waypoints]}
                    for t in s.targets],
        "planner": _planner_dict(s.planner),
    }
    if s.source_file is not None:
        out["source_file"] = s.source_file
    return out


def _building_dict(b: Building) -> dict:
    d: dict = {"id": b.id, "height_m": b.height_m, "footprint_m": [list(p) for p in b.footprint_m]}
    if b.holes_m:
        d["holes_m"] = [[list(p) for p in ring] for ring in b.holes_m]
    return d


def _uav_dict(u: UavSpec) -> dict:
    d: dict = {
        "id": u.id,
        "start": {"east_m": u.start.east_m, "north_m": u.start.north_m,
                  "heading_rad": u.start.heading_rad},
        "max_speed_m_s": u.max_speed_m_s,
        "max_yaw_rate_rad_s": u.max_yaw_rate_rad_s,
        "footprint_radius_m": u.footprint_radius_m,
        "battery_capacity_j": u.battery_capacity_j,
    }
    if u.initial_energy_j is not None:
        d["initial_energy_j"] = u.initial_energy_j
    d["solar"] = dataclasses.asdict(u.solar)
    d["power"] = dataclasses.asdict(u.power)
    return d



# --- writing YAML people read -----------------------------------------------------------------

class _Flow(list):
    """A list written on one line (`[x, y]`), for coordinates and waypoints."""


class _Dumper(yaml.SafeDumper):
    pass


_Dumper.add_representer(_Flow, lambda d, v: d.represent_sequence(
    "tag:yaml.org,2002:seq", v, flow_style=True))


def _friendly(d: dict) -> dict:
    """scenario_to_dict output in the units people write: Wh, degrees."""
    d = dict(d)
    d.pop("source_file", None)
    sun = dict(d["sun"])
    for unit in ("azimuth", "elevation"):
        if f"{unit}_rad" in sun:
            sun[f"{unit}_deg"] = round(math.degrees(sun.pop(f"{unit}_rad")), 9)
    d["sun"] = sun
    uavs = []
    for u in d["uavs"]:
        u = dict(u)
        u["start"] = dict(u["start"])
        u["start"]["heading_deg"] = round(math.degrees(u["start"].pop("heading_rad")), 9)
        for key in ("battery_capacity", "initial_energy"):
            if f"{key}_j" in u:
                value = u.pop(f"{key}_j")
                u[f"{key}_wh"] = round(value / J_PER_WH, 9)
        ordered = {k: u.pop(k) for k in ("id", "start", "max_speed_m_s", "max_yaw_rate_rad_s",
                                          "footprint_radius_m", "battery_capacity_wh") if k in u}
        ordered.update(u)
        uavs.append(ordered)
    d["uavs"] = uavs
    return _flowify(d)


def _flowify(d: dict) -> dict:
    out = dict(d)
    out["buildings"] = [_flow_building(b) for b in d["buildings"]]
    out["targets"] = [{"id": t["id"], "waypoints": [_Flow(w) for w in t["waypoints"]]}
                      for t in d["targets"]]
    return out


def _flow_building(b: dict) -> dict:
    out = dict(b)
    out["footprint_m"] = _Flow(_Flow(p) for p in b["footprint_m"])
    if "holes_m" in b:
        out["holes_m"] = [_Flow(_Flow(p) for p in ring) for ring in b["holes_m"]]
    return out


def _comment(lines: list[str]) -> str:
    return "".join(f"# {line}\n" if line else "#\n" for line in lines)


def scenario_yaml(s: Scenario, header: list[str] = ()) -> str:
    """The scenario as a YAML file in Wh and degrees, with `header` as leading comments.
    Loading it gives back the same scenario (up to the rounding of Wh and degrees to 1e-9)."""
    body = yaml.dump(_friendly(scenario_to_dict(s)), Dumper=_Dumper, sort_keys=False,
                     default_flow_style=False, width=100, allow_unicode=True)
    return _comment(list(header)) + body


def buildings_yaml(buildings, header: list[str] = (), *, origin: GeoOrigin | None = None) -> str:
    """A YAML snippet with `origin` and `buildings`, to paste into a scenario."""
    doc: dict = {}
    if origin is not None:
        doc["origin"] = {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg,
                         "alt_m": origin.alt_m}
    doc["buildings"] = [_flow_building(_building_dict(_rounded(b))) for b in buildings]
    return _comment(list(header)) + yaml.dump(doc, Dumper=_Dumper, sort_keys=False,
                                              default_flow_style=False, width=100)


def _rounded(b: Building) -> Building:
    """Millimetres are far below what a footprint survey resolves; keep the file readable."""
    def ring(r):
        return tuple((round(e, 3), round(n, 3)) for e, n in r)

    return Building(b.id, ring(b.footprint_m), round(b.height_m, 3),
                    tuple(ring(h) for h in b.holes_m))


# --- command-line overrides -------------------------------------------------------------------

def parse_override(text: str) -> tuple[str, Any]:
    """`planner.KEY=VALUE` -> ("KEY", value): VALUE is read as YAML (so `0.5`, `true`,
    `energy_margin`), validated later with the rest of the planner settings."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"expected KEY=VALUE, got {text!r}", field="--set")
    section, dot, name = key.partition(".")
    fields = {f.name for f in dataclasses.fields(PlannerSettings)}
    if section != "planner" or not dot or name not in fields:
        raise ScenarioError(f"{key!r}: only planner settings can be overridden "
                            f"(planner.KEY with KEY one of {', '.join(sorted(fields))})",
                            field="--set")
    try:
        value = yaml.load(raw, Loader=_StrictLoader) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    return name, value


def with_overrides(scenario: Scenario, overrides: Mapping[str, Any] | tuple[str, ...]
                   ) -> Scenario:
    """The scenario with planner settings replaced (`{"shadow_rule": "energy_margin"}` or
    `("planner.shadow_rule=energy_margin",)`), validated by the same rules as a file."""
    if not isinstance(overrides, Mapping):
        overrides = dict(parse_override(o) for o in overrides)
    if not overrides:
        return scenario
    merged = _planner_dict(scenario.planner) | dict(overrides)
    ctx = _Ctx("--set", None)
    out = dataclasses.replace(scenario, planner=_planner(ctx, merged))
    _check_limits(ctx, out)
    return out
