"""Scenario YAML -> Scenario: the schema, its unit variants, the round trip, and every class of
validation error, each located by file and field path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
import yaml

from autonomy.errors import ScenarioError
from autonomy.scenario_load import (
    load_scenario, scenario_from_dict, scenario_to_dict, scenario_yaml,
)

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "config" / "scenarios"


def base_doc() -> dict:
    """A small valid scenario: one tall and one low building, one UAV in the sun."""
    return {
        "name": "tiny",
        "origin": {"lat_deg": 40.0, "lon_deg": -74.0},
        "area": {"east_min_m": 0, "east_max_m": 400, "north_min_m": 0, "north_max_m": 300},
        "altitude_m": 65,
        "duration_s": 500,
        "seed": 3,
        "sun": {"azimuth_deg": 180, "elevation_deg": 45},
        "buildings": [
            {"id": "tall", "height_m": 100, "footprint_m": [[100, 100], [150, 100], [150, 150], [100, 150]]},
            {"id": "low", "height_m": 30, "footprint_m": [[200, 100], [250, 100], [250, 150], [200, 150]],
             "holes_m": [[[210, 110], [220, 110], [220, 120], [210, 120]]]},
        ],
        "uavs": [{"id": 0, "start": {"east_m": 300, "north_m": 50, "heading_deg": 90},
                  "battery_capacity_wh": 15}],
        "targets": [{"id": 0, "waypoints": [[0, 10, 10], [100, 390, 10], {"t_s": 200, "east_m": 390, "north_m": 290}]}],
    }


def error_of(doc: dict, **kw) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(doc, file="s.yaml", **kw)
    return info.value


def test_valid_document_resolves_units_and_defaults():
    s = scenario_from_dict(base_doc(), file="s.yaml")
    u = s.uavs[0]
    assert u.battery_capacity_j == pytest.approx(15 * 3600.0)
    assert u.start.heading_rad == pytest.approx(math.pi / 2)
    assert u.footprint_radius_m == 50.0 and u.max_speed_m_s == 10.0
    assert s.sun.fixed.azimuth_rad == pytest.approx(math.pi)
    assert s.buildings[1].holes_m and s.targets[0].waypoints[2].t_s == 200.0
    assert s.source_file == "s.yaml" and s.seed == 3


def test_observation_angle_gives_footprint_radius_by_eq6():
    doc = base_doc()
    doc["uavs"][0]["observation_angle_deg"] = 90.0
    s = scenario_from_dict(doc)
    assert s.uavs[0].footprint_radius_m == pytest.approx(65.0 * math.tan(math.radians(45.0)))


def test_uav_defaults_apply_and_per_uav_values_win():
    doc = base_doc()
    doc["uav_defaults"] = {"max_speed_m_s": 12.0, "footprint_radius_m": 40.0,
                           "solar": {"area_m2": 0.8}}
    doc["uavs"].append({"id": 1, "start": {"east_m": 320, "north_m": 60},
                        "observation_angle_deg": 60.0})
    s = scenario_from_dict(doc)
    assert [u.max_speed_m_s for u in s.uavs] == [12.0, 12.0]
    assert s.uavs[0].footprint_radius_m == 40.0
    assert s.uavs[1].footprint_radius_m == pytest.approx(65.0 * math.tan(math.radians(30.0)))
    assert s.uavs[1].solar.area_m2 == 0.8


@pytest.mark.parametrize("name", ["reference.yaml", "reference-15ms.yaml", "reference-2uav.yaml",
                                  "broadway.yaml"])
def test_committed_scenarios_load_and_round_trip_exactly(name):
    s = load_scenario(SCENARIOS / name)
    d = scenario_to_dict(s)
    again = scenario_from_dict(json.loads(json.dumps(d)))   # JSON-serialisable, as scenario.json
    assert again == s


def test_friendly_yaml_round_trips(tmp_path):
    s = scenario_from_dict(base_doc(), file="x.yaml")
    out = tmp_path / "x.yaml"
    out.write_text(scenario_yaml(s, ["header"]))
    assert out.read_text().startswith("# header\n")
    assert load_scenario(out) == scenario_from_dict(base_doc(), file=str(out))


def test_reference_matches_the_paper_setting():
    s = load_scenario(SCENARIOS / "reference.yaml")
    assert (s.altitude_m, s.duration_s, len(s.targets), len(s.uavs)) == (65.0, 500.0, 5, 1)
    u = s.uavs[0]
    assert (u.max_speed_m_s, u.max_yaw_rate_rad_s, u.footprint_radius_m) == (10.0, 0.5, 50.0)
    heights = [b.height_m for b in s.buildings]
    assert 30.0 <= min(heights) and max(heights) <= 120.0
    assert any(h > 65 for h in heights) and any(h < 65 for h in heights)
    assert s.sun.fixed is not None
    assert 45.0 <= math.degrees(s.sun.fixed.elevation_rad) <= 60.0
    assert load_scenario(SCENARIOS / "reference-15ms.yaml").uavs[0].max_speed_m_s == 15.0
    assert len(load_scenario(SCENARIOS / "reference-2uav.yaml").uavs) == 2
    for name in ("reference.yaml", "reference-15ms.yaml", "reference-2uav.yaml"):
        assert "sunpatrol generate" in (SCENARIOS / name).read_text().splitlines()[0]


def test_varying_sun_from_date_time():
    doc = base_doc()
    doc["origin"] = {"lat_deg": 40.7395, "lon_deg": -73.9895}
    doc["sun"] = {"start_utc": "2024-06-21T16:00:00Z", "varying": True, "update_period_s": 60}
    s = scenario_from_dict(doc)
    assert s.sun.varying and s.sun.fixed is None and s.sun.update_period_s == 60.0


def test_geojson_buildings_relative_to_scenario_file(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "b.geojson").write_text(json.dumps({
        "type": "FeatureCollection", "features": [{
            "type": "Feature", "properties": {"@id": "way/1", "height": "20 m"},
            "geometry": {"type": "Polygon", "coordinates": [[
                [-74.0, 40.0005], [-73.9995, 40.0005], [-73.9995, 40.001], [-74.0, 40.001],
                [-74.0, 40.0005]]]}}]}))
    doc = base_doc()
    doc["buildings_geojson"] = {"file": "data/b.geojson", "id_prefix": "osm:"}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(doc))
    s = load_scenario(path)
    imported = [b for b in s.buildings if b.id == "osm:way/1"]
    assert len(imported) == 1 and imported[0].height_m == 20.0
    east = [p[0] for p in imported[0].footprint_m]
    assert min(east) == pytest.approx(0.0, abs=1e-6) and max(east) == pytest.approx(42.7, abs=0.2)


# --- each validation class ------------------------------------------------------------------

def mutate(fn):
    doc = base_doc()
    fn(doc)
    return doc


@pytest.mark.parametrize("fn, field, words", [
    (lambda d: d.update(colour="red"), "colour", "unknown key"),
    (lambda d: d["uavs"][0].update(max_sped_m_s=3), "uavs[0].max_sped_m_s", "unknown key"),
    (lambda d: d["uavs"][0].update(max_speed_m_s="fast"), "uavs[0].max_speed_m_s", "expected a number"),
    (lambda d: d["uavs"][0].update(max_speed_m_s=True), "uavs[0].max_speed_m_s", "expected a number"),
    (lambda d: d.update(buildings={"id": 1}), "buildings", "expected a list"),
    (lambda d: d["uavs"][0].update(max_speed_m_s=-1), "uavs[0].max_speed_m_s", "out of range"),
    (lambda d: d["uavs"][0].update(max_speed_m_s=float("nan")), "uavs[0].max_speed_m_s", "finite"),
    (lambda d: d.update(duration_s=float("inf")), "duration_s", "finite"),
    (lambda d: d["sun"].update(elevation_deg=0), "sun.elevation_deg", "out of range"),
    (lambda d: d["buildings"][0].update(height_m=0), "buildings[0].height_m", "out of range"),
    (lambda d: d["uavs"][0].update(observation_angle_deg=180), "uavs[0].observation_angle_deg", "out of range"),
    (lambda d: d["uavs"][0].update(battery_capacity_j=5), "uavs[0].battery_capacity_j", "not both"),
    (lambda d: d["uavs"][0].update(initial_energy_wh=16), "uavs[0].initial_energy_wh", "exceeds"),
    (lambda d: d.update(seed=1.5), "seed", "integer"),
    (lambda d: d.pop("altitude_m"), "altitude_m", "missing"),
    (lambda d: d["area"].update(east_max_m=-5), "area.east_max_m", "greater than"),
    (lambda d: d["buildings"][0].update(footprint_m=[[0, 0], [10, 10], [10, 0], [0, 10]]),
     "buildings[0].footprint_m", "not simple"),
    (lambda d: d["buildings"][1].update(holes_m=[[[300, 300], [310, 300], [310, 310]]]),
     "buildings[1].footprint_m", "not simple"),
    (lambda d: d["buildings"][0].update(footprint_m=[[0, 0], [1, 1]]), "buildings[0].footprint_m", "3 distinct"),
    (lambda d: d["uavs"][0].update(start={"east_m": 120, "north_m": 120}), "uavs[0].start", "inside building 'tall'"),
    # sun due south at 45 deg: the 100 m building's shadow at 65 m reaches 35 m north of it.
    (lambda d: d["uavs"][0].update(start={"east_m": 125, "north_m": 170}), "uavs[0].start", "shadow"),
    (lambda d: d["uavs"][0].update(start={"east_m": 500, "north_m": 50}), "uavs[0].start", "outside the area"),
    (lambda d: d["targets"][0].update(waypoints=[[0, 1, 1], [10, 2, 2], [10, 3, 3]]),
     "targets[0].waypoints[2]", "must increase"),
    (lambda d: d["targets"][0].update(waypoints=[[0, 1, 1], [10, 450, 2]]),
     "targets[0].waypoints[1]", "leaves the area"),
    (lambda d: d["targets"].append({"id": 0, "waypoints": [[0, 5, 5]]}), "targets[1].id", "duplicate id 0"),
    (lambda d: d["uavs"].append({"id": 0, "start": {"east_m": 310, "north_m": 50}}), "uavs[1].id", "duplicate"),
    (lambda d: d["buildings"][1].update(id="tall"), "buildings[1].id", "duplicate"),
    (lambda d: d.update(planner={"policy": "greedy"}), "planner.policy", "not one of"),
    (lambda d: d.update(planner={"max_nodes": 0}), "planner.max_nodes", "out of range"),
    (lambda d: d.update(sun={"start_utc": "yesterday"}), "sun.start_utc", "ISO-8601"),
    (lambda d: d.update(sun={"start_utc": "2024-06-21T03:00:00Z"}), "sun.start_utc", "below the horizon"),
    (lambda d: d["sun"].update(start_utc="2024-06-21T16:00:00Z"), "sun.start_utc", "not both"),
    (lambda d: d.update(sun={"start_utc": "2024-06-21T16:00:00Z", "varying": True,
                             "update_period_s": 0.001}), "sun.update_period_s", "sun updates"),
    (lambda d: d.update(buildings_geojson={"file": "nope.geojson"}), "buildings_geojson.file", "file not found"),
])
def test_each_bad_input_names_file_field_and_problem(fn, field, words):
    err = error_of(mutate(fn))
    assert err.file == "s.yaml"
    assert err.field == field, str(err)
    assert words in err.problem, str(err)
    assert str(err).startswith(f"s.yaml: {field}: ")
    assert "\n" not in str(err)


def test_midnight_sun_check_covers_the_whole_varying_mission():
    doc = base_doc()
    doc["origin"] = {"lat_deg": 40.7395, "lon_deg": -73.9895}
    # Sunset in New York on 2024-06-21 is about 00:31 UTC: fine at the start, not 1 h later.
    doc["sun"] = {"start_utc": "2024-06-21T23:50:00Z", "varying": True}
    doc["duration_s"] = 3600
    doc["buildings"] = []           # the low evening sun would put the start in a shadow
    err = error_of(doc)
    assert "at t = " in err.problem and err.field == "sun.start_utc"
    assert "below the horizon" in err.problem or "less than 1 deg high" in err.problem
    doc["sun"]["varying"] = False
    assert scenario_from_dict(doc).sun.varying is False


@pytest.mark.parametrize("text, words", [
    ("origin: [1, 2\n", "invalid YAML: line"),
    ("a: 1\na: 2\n", "duplicate key 'a'"),
    ("", "empty"),
    ("- 1\n- 2\n", "expected a mapping"),
    ("[" * 5000 + "]" * 5000, "nest"),      # libyaml: "nesting depth"; pure Python: "nested"
])
def test_unreadable_yaml_is_one_line(tmp_path, text, words):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert words in str(info.value) and str(p) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_and_non_utf8_files(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "none.yaml")
    p = tmp_path / "bin.yaml"
    p.write_bytes(b"\xff\xfe\x00junk")
    with pytest.raises(ScenarioError, match="UTF-8"):
        load_scenario(p)


def test_yaml12_exponent_floats_are_numbers(tmp_path):
    doc = base_doc()
    text = yaml.safe_dump(doc).replace("duration_s: 500", "duration_s: 5e2")
    p = tmp_path / "e.yaml"
    p.write_text(text)
    assert load_scenario(p).duration_s == 500.0


# --- anything else is a ScenarioError, never another exception --------------------------------

def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


_JUNK = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                  st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                  st.lists(st.integers(-5, 5), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@given(data=st.data())
@settings(max_examples=150, deadline=None)
def test_any_corrupted_field_gives_a_scenario_error_or_a_scenario(data):
    doc = base_doc()
    paths = list(_paths(doc))[1:]
    path = data.draw(st.sampled_from(paths))
    junk = data.draw(_JUNK)
    node = doc
    for key in path[:-1]:
        node = node[key]
    if data.draw(st.booleans()) and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = junk
    try:
        scenario_from_dict(doc, file="s.yaml")
    except ScenarioError as exc:
        assert str(exc).startswith("s.yaml") and "\n" not in str(exc)
