"""PNG plots of a run directory, as the paper's Figs. 8-10: the city, shadows and tracks in one
panel per 100 s, and the per-target revisit / uncertainty timeline of Fig. 8f.

Reads only the run directory's files (tracks, visits, report) plus the scenario and world, so
the SITL fleet recorder's directories plot the same way. Matplotlib runs on the Agg backend:
no display needed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (backend first)
import numpy as np  # noqa: E402
import shapely  # noqa: E402
from matplotlib.collections import LineCollection, PathCollection  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch  # noqa: E402
from matplotlib.path import Path as MplPath  # noqa: E402

from autonomy.rundir import (REPORT_FILE, VISITS_FILE, read_csv, read_visits,  # noqa: E402
                             target_track_path, uav_track_path)
from autonomy.scenario import Scenario  # noqa: E402
from autonomy.world import World  # noqa: E402

PANEL_S = 100.0                    # the paper's figures show 100 s per panel
_UAV_COLOURS = ("#1f4fd1", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")
# Targets: hues away from the buildings' yellow-brown scale.
_TARGET_COLOURS = ("#e7298a", "#00a6c8", "#66a61e", "#7570b3", "#333333", "#1b9e77",
                   "#a6761d", "#e6ab02")
_DPI = 110


def _ring_path(rings: list[np.ndarray]) -> MplPath:
    """A compound path (exterior + holes); even-odd filling leaves the holes empty."""
    verts, codes = [], []
    for ring in rings:
        ring = np.asarray(ring, dtype=float)
        if len(ring) < 3:
            continue
        verts.extend(ring.tolist())
        verts.append(ring[0].tolist())
        codes.extend([MplPath.MOVETO] + [MplPath.LINETO] * (len(ring) - 1) + [MplPath.CLOSEPOLY])
    return MplPath(verts, codes)


def _geometry_paths(geom) -> list[MplPath]:
    paths = []
    for part in shapely.get_parts(geom):
        if part.is_empty or part.geom_type != "Polygon":
            continue
        rings = [np.asarray(part.exterior.coords)[:-1]]
        rings += [np.asarray(r.coords)[:-1] for r in part.interiors]
        paths.append(_ring_path(rings))
    return paths


class _City:
    """What every panel draws of the city, built once per figure: one matplotlib path per
    building (exterior + holes) and its height colour, split into the buildings below the
    flight altitude and the taller ones (hatched, black outline), plus the shadow paths of
    the last sun state drawn."""

    def __init__(self, scenario: Scenario, world: World, norm: Normalize, cmap):
        self.scenario, self.world = scenario, world
        tall = np.array([b.height_m >= scenario.altitude_m for b in scenario.buildings],
                        dtype=bool)
        paths = [_ring_path([np.asarray(b.footprint_m)] + [np.asarray(h) for h in b.holes_m])
                 for b in scenario.buildings]
        # One colormap call for all buildings: called per building it was ~1.6 s of a
        # 1,240-building, five-panel figure.
        colours = cmap(norm(np.array([b.height_m for b in scenario.buildings], dtype=float)))
        colours = np.asarray(colours, dtype=float).reshape(-1, 4)
        self.low = ([p for p, t in zip(paths, tall) if not t], colours[~tall])
        self.tall = ([p for p, t in zip(paths, tall) if t], colours[tall])
        self.tall_hatch = (MplPath.make_compound_path(*self.tall[0]) if self.tall[0]
                           else None)
        self._shadow_geom = None
        self._shadow_paths: list[MplPath] = []

    def shadow_paths(self, t_s: float) -> list[MplPath]:
        geom = self.world.shadows(t_s)
        # The world caches one geometry per sun state, so a fixed sun (or panels within one
        # sun update period) gives the same object: convert it once.
        if geom is not self._shadow_geom:
            self._shadow_geom, self._shadow_paths = geom, _geometry_paths(geom)
        return self._shadow_paths


def _draw_city(ax, city: _City, t_s: float) -> None:
    # One collection per kind per panel, not one patch per polygon: with 1,000+ buildings the
    # per-artist cost of matplotlib (add_patch limit updates, layout, per-path draw calls)
    # dominated the whole `sunpatrol simulate` (docs/performance.md, "Plots").
    scenario, world = city.scenario, city.world
    if world.sun_elevation_rad(t_s) > 0.0:
        ax.add_collection(PathCollection(city.shadow_paths(t_s), facecolors="#5b6b8a",
                                         edgecolors="none", alpha=0.28, zorder=1),
                          autolim=False)
    # Patches default to mitred joins, collections to round ones: keep the old outlines.
    low_paths, low_colours = city.low
    if low_paths:
        ax.add_collection(PathCollection(low_paths, facecolors=low_colours,
                                         edgecolors="#777777", linewidths=0.4,
                                         joinstyle="miter", zorder=2), autolim=False)
    tall_paths, tall_colours = city.tall
    if tall_paths:
        # Drawn after the lower ones, so a shared wall shows the obstacle's black outline.
        # Faces, then the hatch, then the outlines, as Agg draws one hatched patch. Agg
        # renders a hatch tile per hatched path: per building that was ~1.2 s of the five
        # panels, so the hatch is one compound path of all tall buildings (the tiles are
        # anchored to the canvas, so the lines fall on the same pixels).
        ax.add_collection(PathCollection(tall_paths, facecolors=tall_colours,
                                         edgecolors="none", zorder=2), autolim=False)
        # A collection with no face and no edge colour is not drawn at all: a transparent
        # edge of width 0 keeps the hatch.
        ax.add_collection(PathCollection([city.tall_hatch], facecolors="none",
                                         edgecolors=(0.0, 0.0, 0.0, 0.0), linewidths=0.0,
                                         hatch="//", hatchcolors="black", zorder=2),
                          autolim=False)
        ax.add_collection(PathCollection(tall_paths, facecolors="none", edgecolors="black",
                                         linewidths=1.1, joinstyle="miter", zorder=2),
                          autolim=False)
    a = scenario.area
    ax.set_xlim(a.east_min_m, a.east_max_m)
    ax.set_ylim(a.north_min_m, a.north_max_m)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)


def _window(track: dict[str, np.ndarray], t0: float, t1: float) -> dict[str, np.ndarray]:
    m = (track["t_s"] >= t0) & (track["t_s"] <= t1)
    return {k: v[m] for k, v in track.items()}


def _load(run_dir: Path, scenario: Scenario):
    uavs = {u.id: {k: np.asarray(v) for k, v in read_csv(uav_track_path(run_dir, u.id)).items()}
            for u in scenario.uavs}
    targets = {t.id: {k: np.asarray(v)
                      for k, v in read_csv(target_track_path(run_dir, t.id)).items()}
               for t in scenario.targets}
    visits = read_visits(run_dir) if (run_dir / VISITS_FILE).exists() else []
    return uavs, targets, visits


def plot_panels(run_dir: Path, scenario: Scenario, world: World,
                out: Path | None = None) -> Path:
    """One map panel per 100 s (Figs. 8a-e, 9a-e, 10a-e)."""
    run_dir = Path(run_dir)
    uavs, targets, visits = _load(run_dir, scenario)
    n_panels = max(1, math.ceil(scenario.duration_s / PANEL_S - 1e-9))
    cols = min(3, n_panels)
    rows = math.ceil(n_panels / cols)
    a = scenario.area
    aspect = a.height_m / a.width_m if a.width_m > 0 else 1.0
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.2 * rows * aspect + 1.2),
                             squeeze=False, constrained_layout=True)
    heights = [b.height_m for b in scenario.buildings] or [0.0, 1.0]
    norm = Normalize(vmin=0.0, vmax=max(heights))
    cmap = plt.get_cmap("YlOrBr")
    radius = {u.id: u.footprint_radius_m for u in scenario.uavs}
    uav_colour = {u.id: _UAV_COLOURS[k % len(_UAV_COLOURS)] for k, u in enumerate(scenario.uavs)}
    city = _City(scenario, world, norm, cmap)
    for p in range(rows * cols):
        ax = axes[p // cols][p % cols]
        if p >= n_panels:
            ax.set_visible(False)
            continue
        t0, t1 = p * PANEL_S, min(scenario.duration_s, (p + 1) * PANEL_S)
        _draw_city(ax, city, 0.5 * (t0 + t1))
        # Target tracks: one collection per panel. The end squares and visit stars stay
        # Line2D markers: a scatter draws them about a pixel smaller (Agg snaps Line2D
        # markers to whole pixels).
        lines, line_colours = [], []
        for n, (tid, tr) in enumerate(targets.items()):
            w = _window(tr, t0, t1)
            if not len(w["t_s"]):
                continue
            colour = _TARGET_COLOURS[n % len(_TARGET_COLOURS)]
            lines.append(np.column_stack([w["x_m"], w["y_m"]]))
            line_colours.append(colour)
            ax.plot(w["x_m"][-1], w["y_m"][-1], "s", color=colour, ms=6, mec="black",
                    mew=0.6, zorder=5)
            ax.annotate(f"T{tid}", (w["x_m"][-1], w["y_m"][-1]), xytext=(4, 4),
                        textcoords="offset points", fontsize=8, color="black", zorder=6)
            for v in visits:
                if v.target != tid or not (t0 <= v.t_s <= t1):
                    continue
                x, y = np.interp(v.t_s, tr["t_s"], tr["x_m"]), np.interp(v.t_s, tr["t_s"], tr["y_m"])
                ax.plot(x, y, "*", color=uav_colour.get(v.uav, "gold"), mec="black", mew=0.6,
                        ms=11, zorder=6)
        if lines:
            ax.add_collection(LineCollection(lines, colors=line_colours, linewidths=1.4,
                                             linestyles="--", zorder=3), autolim=False)
        for n, (uid, tr) in enumerate(uavs.items()):
            w = _window(tr, t0, t1)
            if not len(w["t_s"]):
                continue
            colour = _UAV_COLOURS[n % len(_UAV_COLOURS)]
            ax.plot(w["x_m"], w["y_m"], "-", color=colour, lw=1.8, zorder=4,
                    label=f"UAV {uid}")
            ax.plot(w["x_m"][0], w["y_m"][0], "o", color=colour, ms=5, zorder=5)
            x, y, h = w["x_m"][-1], w["y_m"][-1], w["heading_rad"][-1]
            ax.add_patch(Circle((x, y), radius[uid], fill=False, ec=colour, lw=0.8, ls=":",
                                zorder=4))
            ax.annotate("", xy=(x + 25 * math.cos(h), y + 25 * math.sin(h)), xytext=(x, y),
                        arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.5), zorder=6)
        ax.set_title(f"{t0:.0f}-{t1:.0f} s", fontsize=10)
    handles = [Line2D([], [], color=_UAV_COLOURS[n % len(_UAV_COLOURS)], lw=1.8,
                      label=f"UAV {u.id}") for n, u in enumerate(scenario.uavs)]
    handles += [Line2D([], [], color=_TARGET_COLOURS[n % len(_TARGET_COLOURS)], lw=1.4, ls="--",
                       marker="s", ms=5, label=f"target T{t.id}")
                for n, t in enumerate(scenario.targets)]
    handles += [Line2D([], [], ls="", marker="*", ms=10, color="#bbbbbb", mec="black",
                       label="visit start (colour: UAV)"),
                Patch(facecolor="#5b6b8a", alpha=0.28, label="shadow at flight altitude"),
                Patch(facecolor="white", edgecolor="black", hatch="//",
                      label=f"taller than z = {scenario.altitude_m:g} m")]
    spare = [axes[p // cols][p % cols] for p in range(n_panels, rows * cols)]
    if spare:
        spare[0].set_visible(True)
        spare[0].axis("off")
        spare[0].legend(handles=handles, loc="center", fontsize=9, frameon=False)
    else:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(6, len(handles)),
                   fontsize=8, frameon=False)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes, shrink=0.5, label="building height (m)")
    fig.suptitle(f"{scenario.name}: UAV tracks (dot: start of panel, arrow: end, dotted: camera "
                 "footprint R) and targets (square: position at panel end)", fontsize=10)
    out = Path(out) if out else run_dir / "plots" / "panels.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=_DPI)
    plt.close(fig)
    return out


def plot_revisit(run_dir: Path, scenario: Scenario, report: dict | None = None,
                 out: Path | None = None) -> Path:
    """Fig. 8f: per target, time since its last visit (the paper's linear uncertainty gamma
    with sigma = 0) over the mission, coverage stretches shaded, and tau_j of eq. 12."""
    run_dir = Path(run_dir)
    if report is None and (run_dir / REPORT_FILE).exists():
        report = json.loads((run_dir / REPORT_FILE).read_text())
    per_target = {t["id"]: t for t in report["targets"]} if report else {}
    visits = read_visits(run_dir) if (run_dir / VISITS_FILE).exists() else []
    n = len(scenario.targets)
    fig, axes = plt.subplots(max(1, n), 1, figsize=(10, 1.55 * max(1, n) + 1.0), sharex=True,
                             squeeze=False, constrained_layout=True)
    t = np.linspace(0.0, scenario.duration_s, 2001)
    uav_colour = {u.id: _UAV_COLOURS[k % len(_UAV_COLOURS)] for k, u in enumerate(scenario.uavs)}
    for row, spec in enumerate(scenario.targets):
        ax = axes[row][0]
        mine = sorted((v for v in visits if v.target == spec.id), key=lambda v: v.t_s)
        # Time since the last covered instant: 0 while covered, then growing.
        last = np.full_like(t, -np.inf)
        for v in mine:
            last = np.maximum(last, np.where(t >= v.t_s, np.minimum(t, v.end_s), -np.inf))
        since = np.where(np.isfinite(last), t - last, t)
        ax.fill_between(t, since, color="#cfd8e8", step=None)
        ax.plot(t, since, color="#33415c", lw=1.2)
        # A visit can last one sample; draw at least 0.4 % of the mission so it stays visible.
        min_bar_s = scenario.duration_s / 250.0
        for v in mine:
            ax.axvspan(v.t_s, max(v.end_s, v.t_s + min_bar_s),
                       color=uav_colour.get(v.uav, "green"), alpha=0.45, lw=0)
        info = per_target.get(spec.id)
        if info is not None:
            tau = info["revisit_s"]
            ax.axhline(tau, color="#d62728", lw=0.9, ls="--")
            n_vis = info["visits"]
            ax.text(0.995, 0.93, f"T{spec.id}: revisit (eq. 12) {tau:.1f} s, {n_vis} visit"
                    f"{'' if n_vis == 1 else 's'}, longest gap incl. ends "
                    f"{info['max_gap_with_ends_s']:.1f} s",
                    transform=ax.transAxes, ha="right", va="top", fontsize=8,
                    bbox=dict(fc="white", ec="none", alpha=0.8))
        ax.set_ylabel(f"T{spec.id}\nunseen (s)", fontsize=8)
        ax.set_ylim(0, max(scenario.duration_s * 0.25, float(np.nanmax(since)) * 1.1 + 1))
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[-1][0].set_xlabel("mission time (s)")
    axes[-1][0].set_xlim(0, scenario.duration_s)
    planner = scenario.planner
    if planner.uncertainty == "linear" and planner.sigma_s == 0.0:
        what = "time since last visit (= the uncertainty gamma: linear, sigma = 0)"
    else:
        what = (f"time since last visit (the planner's gamma is {planner.uncertainty} with "
                f"sigma = {planner.sigma_s:g} s)")
    title = f"{what}; bars: visits, coloured by UAV; dashed: revisit time"
    if report:
        title = (f"max revisit {report['max_revisit_s']:.1f} s (eq. 12), mean "
                 f"{report['mean_revisit_s']:.1f} s; " + title)
    fig.suptitle(title, fontsize=9)
    out = Path(out) if out else run_dir / "plots" / "revisit.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=_DPI)
    plt.close(fig)
    return out


def plot_run(run_dir: Path, scenario: Scenario, world: World,
             report: dict | None = None) -> list[Path]:
    """Both figures into run_dir/plots/. `report` is the report about to be written (the
    report is written last, after the plots); without it report.json is read if present."""
    return [plot_panels(run_dir, scenario, world), plot_revisit(run_dir, scenario, report)]
