"""Bad input through the real command line: exit code 2, one line on stderr naming file and
field, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "config" / "scenarios" / "reference.yaml"


def run_check(path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", "check", str(path)],
                          capture_output=True, text=True, timeout=120)


def reference_doc() -> dict:
    return yaml.safe_load(REFERENCE.read_text())


def tall_building(doc):
    return next(b for b in doc["buildings"] if b["height_m"] > doc["altitude_m"])


CASES = {
    "unknown key": (lambda d: d["uavs"][0].update(colour="red"), "uavs[0].colour", "unknown key"),
    "wrong type": (lambda d: d["uavs"][0].update(max_speed_m_s="10 m/s"), "uavs[0].max_speed_m_s", "expected a number"),
    "out of range": (lambda d: d["uavs"][0].update(max_yaw_rate_rad_s=0), "uavs[0].max_yaw_rate_rad_s", "out of range"),
    "non-finite": (lambda d: d.update(altitude_m=float("nan")), "altitude_m", "finite"),
    "not simple": (lambda d: d["buildings"][3].update(footprint_m=[[0, 0], [50, 50], [50, 0], [0, 50]]),
                   "buildings[3].footprint_m", "not simple"),
    "start in building": (lambda d: d["uavs"][0].update(start={"east_m": tall_building(d)["footprint_m"][0][0] + 1,
                                                               "north_m": tall_building(d)["footprint_m"][0][1] + 1}),
                          "uavs[0].start", "inside building"),
    "waypoint times": (lambda d: d["targets"][1]["waypoints"].__setitem__(1, [0.0, 20.0, 20.0]),
                       "targets[1].waypoints[1]", "must increase"),
    "leaves D": (lambda d: d["targets"][2]["waypoints"].append([10_000.0, 2_000.0, 20.0]),
                 "targets[2].waypoints[", "leaves the area"),
    "duplicate id": (lambda d: d["targets"][4].update(id=0), "targets[4].id", "duplicate"),
    "missing geojson": (lambda d: d.update(buildings_geojson={"file": "none.geojson"}),
                        "buildings_geojson.file", "file not found"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_scenario_exits_2_with_one_located_line(tmp_path, case):
    fn, field, words = CASES[case]
    doc = reference_doc()
    fn(doc)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    proc = run_check(path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"sunpatrol check: error: {path}: {field}")
    assert words in lines[0]


def test_start_in_shadow_via_cli(tmp_path):
    doc = reference_doc()
    # Put the UAV just on the anti-sun side of a tall building: inside its shadow at z.
    b = tall_building(doc)
    xs = [p[0] for p in b["footprint_m"]]
    ys = [p[1] for p in b["footprint_m"]]
    az = doc["sun"]["azimuth_deg"]
    assert az == 135.0            # sun in the south-east: shadows fall to the north-west
    doc["uavs"][0]["start"] = {"east_m": min(xs) - 1.0, "north_m": max(ys) + 1.0}
    path = tmp_path / "shadow.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    proc = run_check(path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "uavs[0].start" in proc.stderr and "shadow" in proc.stderr


@pytest.mark.parametrize("content", ["sun: {azimuth_deg: 1\n", "\tarea: 1\n", "a: [1, 2\n"])
def test_invalid_yaml(tmp_path, content):
    path = tmp_path / "broken.yaml"
    path.write_text(content)
    proc = run_check(path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{path}: invalid YAML: line" in proc.stderr


def test_missing_unreadable_and_directory(tmp_path):
    for target, words in ((tmp_path / "none.yaml", "file not found"),
                          (tmp_path, "is a directory")):
        proc = run_check(target)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        assert words in proc.stderr
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xff")
    proc = run_check(binary)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "UTF-8" in proc.stderr
