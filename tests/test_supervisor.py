"""Supervision of `sunpatrol sim`'s children (fleet/supervisor.py): the restart policy is the
systemd units', a crash loop hits the start limit and is given up, and `--chaos` schedules.

The launcher test runs real processes (recorder, targets, vehicles over real UDP and zenoh)
with the stand-in onboard service of tests/sim_standin.py in its crash mode (exit 3 at sim
t = 20 s, so every restart crashes again at once)."""

from __future__ import annotations

import configparser
import json
import signal
from pathlib import Path

import pytest

from fleet.supervisor import (POLICIES, SYSTEMD_DEFAULT_START_LIMIT_BURST,
                              SYSTEMD_DEFAULT_START_LIMIT_INTERVAL_S, RestartPolicy, StartLimit,
                              chaos_schedule)
from tests.test_sim import city_file, communicate_watching, launch, pids_alive  # noqa: F401

UNITS = Path(__file__).resolve().parent.parent / "deploy" / "systemd"


def _seconds(text: str) -> float:
    text = text.strip()
    return float(text[:-1]) if text.endswith("s") else float(text)


@pytest.mark.parametrize("role,unit", [("onboard", "sunpatrol-onboard@.service"),
                                       ("vehicle", "sunpatrol-vehicle@.service"),
                                       ("targets", "sunpatrol-targets.service")])
def test_restart_policy_is_the_systemd_units(role, unit):
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    parser.read(UNITS / unit)
    service, unit_section = parser["Service"], parser["Unit"]
    policy = POLICIES[role]
    assert policy.unit == unit
    assert policy.restart == service.get("Restart", "no")
    assert policy.restart_sec == _seconds(service.get("RestartSec", "0.1"))
    assert policy.start_limit_interval_s == _seconds(unit_section.get(
        "StartLimitIntervalSec", str(SYSTEMD_DEFAULT_START_LIMIT_INTERVAL_S)))
    assert policy.start_limit_burst == int(unit_section.get(
        "StartLimitBurst", str(SYSTEMD_DEFAULT_START_LIMIT_BURST)))


def test_on_failure_semantics_and_the_start_limit_window():
    p = RestartPolicy()
    assert p.wants_restart(3) and p.wants_restart(-signal.SIGKILL) and p.wants_restart(-signal.SIGSEGV)
    assert not p.wants_restart(0)
    for clean in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGPIPE):
        assert not p.wants_restart(-clean)
    limit = StartLimit(120.0, 5)
    assert [limit.allow(t) for t in (0, 10, 20, 30, 40, 50)] == [True] * 5 + [False]
    assert limit.allow(121.0)          # a new window opens after the interval


def test_chaos_schedule_is_fixed_by_its_seed():
    names = {"onboard": ["onboard-0", "onboard-1"], "vehicle": ["vehicle-0", "vehicle-1"],
             "targets": ["targets"], "recorder": ["recorder"]}
    a, b = chaos_schedule(1, names, 500.0), chaos_schedule(1, names, 500.0)
    assert a == b and 3 <= len(a) <= 8
    assert all(50.0 <= x.t_sim_s <= 450.0 for x in a)
    assert chaos_schedule(2, names, 500.0) != a
    assert all(x.kind == "kill" for x in chaos_schedule(3, names, 500.0, kinds=("kill",)))


def test_a_crash_loop_is_given_up_after_the_start_limit_and_the_run_keeps_its_report(
        city_file, tmp_path):
    out = tmp_path / "crashloop"
    # RestartSec 0.3 s, at most 3 starts in 60 s: start + 2 restarts, then given up.
    proc = launch(city_file, out, speedup=2.0, mode="crash",
                  extra=["--fast-restarts", "0.3,60,3"])
    stdout, stderr, seen = communicate_watching(proc, 150)
    assert proc.returncode == 1, stderr
    reason = [ln for ln in stderr.splitlines() if ln.startswith("sunpatrol sim:")]
    assert len(reason) == 1 and "code 3" in reason[0], stderr
    assert "Traceback" not in stderr
    report = json.loads((out / "report.json").read_text())
    sup = report["supervision"]
    assert sorted(sup["gave_up"]) == ["onboard-0", "onboard-1"]
    assert sup["restarts"]["onboard-0"] == 2 and sup["restarts"]["onboard-1"] == 2
    crashes = [f for f in sup["faults"] if f["child"] == "onboard-0"]
    assert len(crashes) == 3 and all(f["status"] == "exit code 3" for f in crashes)
    assert [f["restart"] for f in crashes] == [1, 2, None] and crashes[-1]["gave_up"]
    assert report["sitl"]["complete"]
    events = (out / "events.csv").read_text()
    assert events.count("restarted") == 4 and events.count("gave_up") == 2
    log = (out / "logs" / "launcher.log").read_text()
    assert "event=gave_up child=onboard-0" in log
    assert "restarts" in stdout and "faults" in stdout
    assert pids_alive(seen) == []


@pytest.mark.slow
def test_chaos_run_of_the_reference_fleet_finishes_with_every_kill_restarted_and_no_visit_lost(
        tmp_path):
    """`sunpatrol sim --chaos 16` (reference-2uav, x20, the real services): seed 16 SIGKILLs a
    vehicle, the recorder and an onboard service and SIGSTOPs the recorder twice."""
    import subprocess
    import sys
    import time as _time

    out = tmp_path / "chaos"
    began = _time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "fleet.cli", "sim", "--chaos", "16",
                           "--speedup", "20", "--no-plots", "--out", str(out)],
                          capture_output=True, text=True, timeout=240)
    wall = _time.monotonic() - began
    print(proc.stdout, proc.stderr[-2000:], f"wall {wall:.1f} s", sep="\n")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "SIGKILL onboard-0" in proc.stderr       # the schedule, printed at launch
    report = json.loads((out / "report.json").read_text())
    sup = report["supervision"]
    kills = [f for f in sup["faults"] if f["cause"] == "chaos-kill"]
    assert {f["role"] for f in kills} == {"vehicle", "recorder", "onboard"}
    assert all(f["restart"] is not None and f["back_sim_s"] is not None for f in kills)
    assert all(f["ready_sim_s"] is not None for f in kills if f["role"] == "onboard")
    assert not sup["gave_up"] and not sup["unplanned"]
    assert report["sitl"]["complete"] and report["sitl"]["recorder_resumes"]
    v = sup["visits"]
    assert v["visits_committed"] > 0
    assert v["lost"] == 0 and v["duplicated"] == 0, v
    assert "faults (chaos seed 16)" in proc.stdout and "lost 0, duplicated 0" in proc.stdout
