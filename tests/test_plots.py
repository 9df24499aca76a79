"""The run directory's plots (autonomy/plots.py, docs/outputs.md "Plots") draw what they should:
every building once per panel, shaded by height, the ones taller than z hatched with a black
outline, the shadows, every target's track, the legend; and write real PNGs.

A generated city of a few dozen buildings (plus one with a courtyard) flown by the simple
ChasePilot of tests/mission_helpers.py, so no planner runs."""

from __future__ import annotations

import dataclasses

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.colors import Normalize, to_rgba
from matplotlib.figure import Figure
from matplotlib.path import Path as MplPath
from PIL import Image

from autonomy.generate import CityParams, generate_city
from autonomy.mission import report_dict, simulate
from autonomy.plots import plot_panels, plot_revisit
from autonomy.rundir import RunWriter
from autonomy.scenario import Building
from autonomy.scenario_load import scenario_to_dict
from autonomy.world import World
from tests.mission_helpers import ChasePilot

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
COURTYARD = Building("courtyard", ((5.0, 5.0), (25.0, 5.0), (25.0, 25.0), (5.0, 25.0)), 90.0,
                     (((10.0, 10.0), (20.0, 10.0), (20.0, 20.0), (10.0, 20.0)),))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    scenario = generate_city(CityParams(width_m=700.0, height_m=700.0, n_targets=3,
                                        n_uavs=2, duration_s=250.0, seed=4),
                             np.random.default_rng(4))
    # A corner of D outside the street grid: a building with a hole, taller than z.
    scenario = dataclasses.replace(scenario, buildings=scenario.buildings + (COURTYARD,))
    world = World.from_scenario(scenario)
    out = tmp_path_factory.mktemp("plots") / "run"
    with RunWriter(out, scenario_to_dict(scenario), [u.id for u in scenario.uavs],
                   [t.id for t in scenario.targets]) as writer:
        result = simulate(scenario, ChasePilot, seed=4, world=world, recorder=writer)
        report = report_dict(result)
        writer.close()
        writer.finish(report)
    return scenario, world, out, report


@pytest.fixture(scope="module")
def panels(run):
    """plot_panels' figure (it closes it after saving: keep a reference at savefig)."""
    scenario, world, out, _ = run
    saved = []
    original = Figure.savefig

    def keep(self, *args, **kwargs):
        saved.append(self)
        return original(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Figure, "savefig", keep)
        path = plot_panels(out, scenario, world)
    return path, saved[0]


def _panel_axes(fig):
    return [ax for ax in fig.axes if ax.get_visible() and ax.get_title().endswith(" s")]


def _buildings_drawn(ax):
    """Building collections of one panel: those at z-order 2 that fill their paths."""
    return [c for c in ax.collections if isinstance(c, PathCollection) and c.get_zorder() == 2
            and len(c.get_facecolor())]


def test_every_panel_draws_every_building_once_shaded_by_height(run, panels):
    scenario, _, _, _ = run
    _, fig = panels
    axes = _panel_axes(fig)
    assert len(axes) == 3                    # 250 s: 0-100, 100-200, 200-250
    # The colour bar's scale (docs/outputs.md): 0 m to the tallest building, YlOrBr.
    norm = Normalize(0.0, max(b.height_m for b in scenario.buildings))
    want = plt.get_cmap("YlOrBr")(norm(np.array([b.height_m for b in scenario.buildings])))
    assert [ax for ax in fig.axes if ax.get_ylabel() == "building height (m)"]
    for ax in axes:
        drawn = _buildings_drawn(ax)
        assert sum(len(c.get_paths()) for c in drawn) == len(scenario.buildings)
        faces = np.concatenate([c.get_facecolor() for c in drawn])
        assert sorted(map(tuple, np.round(faces, 9))) == sorted(map(tuple, np.round(want, 9)))
        # The courtyard is one path with its hole (two rings), not two buildings.
        rings = [int(np.sum(p.codes == MplPath.MOVETO)) for c in drawn for p in c.get_paths()]
        assert sorted(rings)[-1] == 2 and rings.count(2) == 1


def test_tall_buildings_are_hatched_with_a_black_outline(run, panels):
    scenario, _, _, _ = run
    _, fig = panels
    tall = [b for b in scenario.buildings if b.height_m >= scenario.altitude_m]
    assert 0 < len(tall) < len(scenario.buildings)      # both kinds are in the city
    for ax in _panel_axes(fig):
        z2 = [c for c in ax.collections if c.get_zorder() == 2]
        hatched = [c for c in z2 if c.get_hatch() == "//"]
        assert hatched
        hatched_rings = sum(int(np.sum(p.codes == MplPath.MOVETO))
                            for c in hatched for p in c.get_paths())
        rings_of_tall = sum(1 + len(b.holes_m) for b in tall)
        assert hatched_rings == rings_of_tall
        black = [c for c in z2 if len(c.get_edgecolor()) and
                 np.allclose(c.get_edgecolor()[0], to_rgba("black")) and
                 c.get_linewidth()[0] > 0]
        assert sum(len(c.get_paths()) for c in black) == len(tall)
        grey = [c for c in z2 if len(c.get_edgecolor()) and
                np.allclose(c.get_edgecolor()[0], to_rgba("#777777"))]
        assert sum(len(c.get_paths()) for c in grey) == len(scenario.buildings) - len(tall)


def test_panels_show_shadows_target_tracks_and_the_legend(run, panels):
    scenario, _, _, _ = run
    _, fig = panels
    for ax in _panel_axes(fig):
        shadows = [c for c in ax.collections if c.get_zorder() == 1]
        assert len(shadows) == 1 and len(shadows[0].get_paths()) >= 1   # fixed sun at 50 deg
        tracks = [c for c in ax.collections if isinstance(c, LineCollection)]
        assert sum(len(c.get_segments()) for c in tracks) == len(scenario.targets)
        assert len([t for t in ax.texts if t.get_text().startswith("T")]) == len(scenario.targets)
    legend_texts = {t.get_text() for ax in fig.axes if ax.get_legend()
                    for t in ax.get_legend().get_texts()}
    legend_texts |= {t.get_text() for lg in fig.legends for t in lg.get_texts()}
    assert {f"UAV {u.id}" for u in scenario.uavs} <= legend_texts
    assert {f"target T{t.id}" for t in scenario.targets} <= legend_texts
    assert {"visit start (colour: UAV)", "shadow at flight altitude",
            f"taller than z = {scenario.altitude_m:g} m"} <= legend_texts


def test_both_plots_are_real_pngs(run, panels):
    scenario, _, out, report = run
    panels_png, _ = panels
    revisit_png = plot_revisit(out, scenario, report)
    for path, min_px in ((panels_png, (1000, 600)), (revisit_png, (800, 400))):
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 20_000, path
        with Image.open(path) as im:
            assert im.size[0] >= min_px[0] and im.size[1] >= min_px[1], (path, im.size)
            # Not a blank canvas: many distinct colours (buildings, shadows, tracks).
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 50, path
