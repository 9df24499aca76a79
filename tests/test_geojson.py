"""GeoJSON / OSM importer: the Broadway sample, hand-made edge cases, the projection error, and
the `import-geojson` command writing a snippet a scenario can use."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import yaml

from autonomy.errors import ScenarioError
from autonomy.geojson import LocalProjection, import_buildings, parse_height_m
from autonomy.scenario import GeoOrigin
from autonomy.scenario_load import scenario_from_dict

REPO_SAMPLE = Path(__file__).resolve().parents[1] / "config" / "data" / "broadway-nyc.geojson"
# The team's shared copy beside the checkout (CI lays it there too); the repo's copy always exists.
SHARED_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "osm" / "broadway-nyc.geojson"
SAMPLE = SHARED_SAMPLE if SHARED_SAMPLE.is_file() else REPO_SAMPLE
NYC = GeoOrigin(40.73815, -73.98997)


def square(lon0, lat0, side_deg=0.0004):
    return [[lon0, lat0], [lon0 + side_deg, lat0], [lon0 + side_deg, lat0 + side_deg],
            [lon0, lat0 + side_deg], [lon0, lat0]]


def write(tmp_path, features, name="f.geojson") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return p


def feature(geometry, **props):
    return {"type": "Feature", "properties": props, "geometry": geometry}


@pytest.mark.parametrize("path", [SAMPLE, REPO_SAMPLE])
def test_broadway_sample_counts(path):
    if not path.exists():
        pytest.skip(f"{path} not present")
    r = import_buildings(path, NYC)
    assert (r.features, r.kept, r.height_from_tag, r.from_levels, r.defaulted) == (67, 67, 67, 0, 0)
    assert r.skipped.total == 0
    heights = [b.height_m for b in r.buildings]
    assert min(heights) == pytest.approx(5.1) and max(heights) == pytest.approx(83.6)
    xy = np.array([p for b in r.buildings for p in b.footprint_m])
    span = xy.max(axis=0) - xy.min(axis=0)
    # README: about 270 m x 320 m
    assert 250 < span[0] < 290 and 300 < span[1] < 340
    assert len({b.id for b in r.buildings}) == 67


def test_multipolygon_holes_strings_levels_points_and_bad_features(tmp_path):
    lon, lat = NYC.lon_deg, NYC.lat_deg
    outer = square(lon, lat, 0.001)
    hole = square(lon + 0.0003, lat + 0.0003, 0.0002)
    features = [
        feature({"type": "MultiPolygon", "coordinates": [[square(lon, lat)], [square(lon + 0.002, lat)]]},
                height="17.5 m", **{"@id": "way/1"}),
        feature({"type": "Polygon", "coordinates": [outer, hole]}, height="55 ft", **{"@id": "way/2"}),
        feature({"type": "Polygon", "coordinates": [square(lon, lat + 0.002)]},
                **{"building:levels": "4", "@id": "way/3"}),
        feature({"type": "Polygon", "coordinates": [square(lon, lat + 0.003)]},
                height="tall", **{"@id": "way/4"}),                      # unreadable -> default
        feature({"type": "Polygon", "coordinates": [square(lon, lat + 0.004)]}, height=12),
        feature({"type": "Point", "coordinates": [lon, lat]}, entrance="main"),
        feature({"type": "LineString", "coordinates": [[lon, lat], [lon + 0.001, lat]]}),
        feature(None),
        feature({"type": "Polygon", "coordinates": [[[lon, lat], ["x", lat]]]}),
        feature({"type": "Polygon", "coordinates": [[[lon, lat], [lon + 0.001, lat + 0.001],
                                                     [lon + 0.001, lat], [lon, lat + 0.001], [lon, lat]]]}),
        "not a feature",
    ]
    r = import_buildings(write(tmp_path, features), NYC, default_height_m=9.0, level_height_m=3.5)
    by_id = {b.id: b for b in r.buildings}
    assert set(by_id) == {"way/1#0", "way/1#1", "way/2", "way/3", "way/4", "feature4"}
    assert by_id["way/1#0"].height_m == 17.5 and by_id["way/1#1"].height_m == 17.5
    assert by_id["way/2"].height_m == pytest.approx(55 * 0.3048)
    assert len(by_id["way/2"].holes_m) == 1
    assert by_id["way/3"].height_m == pytest.approx(14.0)
    assert by_id["way/4"].height_m == 9.0
    assert by_id["feature4"].height_m == 12.0
    assert (r.kept, r.height_from_tag, r.from_levels, r.defaulted, r.bad_height_tags) == (6, 4, 1, 1, 1)
    s = r.skipped
    assert (s.not_polygon, s.no_geometry, s.bad_coordinates, s.not_simple) == (2, 2, 1, 1)
    assert r.features == 11
    # Footprint in metres: the 0.0004 deg square is ~34 m east and ~44 m north at this latitude.
    e = [p[0] for p in by_id["way/1#0"].footprint_m]
    n = [p[1] for p in by_id["way/1#0"].footprint_m]
    assert max(e) - min(e) == pytest.approx(0.0004 * 111_320 * math.cos(math.radians(NYC.lat_deg)), rel=0.005)
    assert max(n) - min(n) == pytest.approx(0.0004 * 111_030, rel=0.005)


@pytest.mark.parametrize("text, metres", [
    ("17.5", 17.5), ("17.5 m", 17.5), ("17.5m", 17.5), ("20 metres", 20.0), ("55 ft", 16.764),
    ("10'", 3.048), (30, 30.0), ("12,5", 12.5), ("-3", None), ("0", None), ("abc", None),
    (True, None), (None, None), ("1e400", None), (5000, None), (float("nan"), None),
])
def test_height_strings(text, metres):
    got = parse_height_m(text)
    assert got == (None if metres is None else pytest.approx(metres))


@pytest.mark.parametrize("content, words", [
    ("{not json", "invalid JSON: line 1"),
    ('{"type": "Topology"}', "not a FeatureCollection"),
    ('[1, 2]', "not a GeoJSON object"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"type": "FeatureCollection", "features": 3}', "no 'features' list"),
])
def test_broken_files_raise_one_clear_error(tmp_path, content, words):
    p = tmp_path / "bad.geojson"
    p.write_text(content)
    with pytest.raises(ScenarioError) as info:
        import_buildings(p, NYC)
    assert words in str(info.value) and str(p) in str(info.value)


def test_other_crs_and_far_away_data_are_refused(tmp_path):
    p = tmp_path / "merc.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [],
                             "crs": {"type": "name", "properties": {"name": "EPSG:3857"}}}))
    with pytest.raises(ScenarioError, match="EPSG:3857"):
        import_buildings(p, NYC)
    ok = tmp_path / "crs84.geojson"
    ok.write_text(json.dumps({"type": "FeatureCollection", "features": [], "crs": {
        "type": "name", "properties": {"name": "urn:ogc:def:crs:OGC:1.3:CRS84"}}}))
    assert import_buildings(ok, NYC).kept == 0
    # lat/lon swapped: the footprint lands thousands of km away.
    swapped = write(tmp_path, [feature({"type": "Polygon", "coordinates": [
        [[lat, lon] for lon, lat in square(NYC.lon_deg, NYC.lat_deg)]]})])
    with pytest.raises(ScenarioError, match="km from the origin"):
        import_buildings(swapped, NYC)


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        import_buildings(tmp_path / "nope.geojson", NYC)


def _enu_exact(lat_deg, lon_deg, origin: GeoOrigin):
    """Geodetic -> ECEF -> ENU on the WGS-84 ellipsoid (at height 0): the reference."""
    a, e2 = 6378137.0, 6.69437999014e-3

    def ecef(lat, lon):
        lat, lon = math.radians(lat), math.radians(lon)
        n = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
        return np.array([n * math.cos(lat) * math.cos(lon), n * math.cos(lat) * math.sin(lon),
                         n * (1 - e2) * math.sin(lat)])

    d = ecef(lat_deg, lon_deg) - ecef(origin.lat_deg, origin.lon_deg)
    la, lo = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    east = -math.sin(lo) * d[0] + math.cos(lo) * d[1]
    north = (-math.sin(la) * math.cos(lo) * d[0] - math.sin(la) * math.sin(lo) * d[1]
             + math.cos(la) * d[2])
    return east, north


@pytest.mark.parametrize("distance_m, bound_m", [(1000.0, 0.1), (3000.0, 0.7)])
def test_projection_error_is_within_the_documented_bound(distance_m, bound_m):
    proj = LocalProjection(NYC)
    worst = 0.0
    for bearing in np.linspace(0, 2 * math.pi, 16, endpoint=False):
        e, n = distance_m * math.sin(bearing), distance_m * math.cos(bearing)
        lon, lat = proj.to_geo(e, n)
        ex, nx = _enu_exact(lat, lon, NYC)
        worst = max(worst, math.hypot(ex - e, nx - n))
    assert worst < bound_m
    assert proj.to_local(*proj.to_geo(123.0, -45.0)) == pytest.approx((123.0, -45.0), abs=1e-9)


def test_cli_writes_a_snippet_that_loads_into_a_scenario(tmp_path):
    lon, lat = NYC.lon_deg, NYC.lat_deg
    src = write(tmp_path, [feature({"type": "Polygon", "coordinates": [square(lon, lat)]},
                                   **{"building:levels": 3}),
                           feature({"type": "Point", "coordinates": [lon, lat]})])
    out = tmp_path / "snippet.yaml"
    proc = subprocess.run([sys.executable, "-m", "fleet.cli", "import-geojson", str(src),
                           "--origin", f"{lat},{lon}", "--level-height", "4", "--out", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "kept 1 buildings" in proc.stdout and "not a polygon 1" in proc.stdout
    snippet = yaml.safe_load(out.read_text())
    doc = {"origin": snippet["origin"], "buildings": snippet["buildings"],
           "area": {"east_min_m": -100, "east_max_m": 100, "north_min_m": -100, "north_max_m": 100},
           "altitude_m": 30, "duration_s": 100, "sun": {"azimuth_deg": 180, "elevation_deg": 60}}
    s = scenario_from_dict(doc)
    assert len(s.buildings) == 1 and s.buildings[0].height_m == 12.0


def test_cli_bad_origin_and_broken_file_exit_2(tmp_path):
    bad = tmp_path / "b.geojson"
    bad.write_text("{")
    for args in (["--origin", "north,west"], ["--origin", "95,0"], ["--origin", "40,-74"]):
        proc = subprocess.run([sys.executable, "-m", "fleet.cli", "import-geojson", str(bad), *args],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr and proc.stderr.strip()


_JSONISH = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers(-1000, 1000) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=30)


@given(geometry=st.one_of(
    _JSONISH,
    st.fixed_dictionaries({"type": st.sampled_from(["Polygon", "MultiPolygon", "Point"]),
                           "coordinates": _JSONISH})),
    props=st.dictionaries(st.sampled_from(["height", "building:levels", "@id"]), _JSONISH, max_size=3))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_junk_features_are_skipped_or_refused_never_crash(tmp_path, geometry, props):
    p = write(tmp_path, [{"type": "Feature", "properties": props, "geometry": geometry}])
    try:
        r = import_buildings(p, NYC)
    except ScenarioError as exc:
        assert "\n" not in str(exc)
        return
    assert r.kept + r.skipped.total >= 1
    for b in r.buildings:
        assert 0 < b.height_m <= 1000
