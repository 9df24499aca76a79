"""`sunpatrol bench`: the suite registry and the LoS suite, run as the user runs them."""

from __future__ import annotations

import subprocess
import sys

from autonomy import cli_bench
from autonomy.bench import los


def sunpatrol(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_los_suite_prints_every_city_and_figure():
    done = sunpatrol("bench", "--only", "los", "--quick")
    assert done.returncode == 0, done.stderr
    out = done.stdout
    for city in ("los sparse", "los dense", "los broadway"):
        assert city in out
    assert out.count("camera LoS, ground within R") == 3
    assert "obstacle_free" in out and "segments_sunlit" in out and "sunlit_at" in out
    assert "goal >=" in out


def test_unknown_suite_is_a_clean_error():
    done = sunpatrol("bench", "--only", "nosuch")
    assert done.returncode == 2
    assert "unknown suite nosuch" in done.stderr
    assert "Traceback" not in done.stderr


def test_registry_modules_expose_run():
    assert cli_bench.SUITES["los"] == "autonomy.bench.los"
    assert callable(los.run)


def test_bench_city_has_the_stated_size():
    import numpy as np

    w = los.grid_city(400.0, np.random.default_rng(0))
    assert len(w.buildings) == 100
    assert (w.area.width_m, w.area.height_m) == (400.0, 400.0)
    heights = w.heights_m
    assert heights.min() >= 30.0 and heights.max() <= 120.0
    assert not w.inside_building(np.array([[0.0, 0.0, 1.0]]))[0]   # streets at the corners
