"""Evaluation summaries: statistics over seeds per (scenario, policy), table and JSON shape."""

from __future__ import annotations

import json

import numpy as np
import pytest

from autonomy.evaluate import EvalRun, format_table, summarise, summary_json


def _runs(rng: np.random.Generator) -> list[EvalRun]:
    runs = []
    for path, name in (("a.yaml", "alpha"), ("b.yaml", "beta")):
        for policy in ("nn_lambda", "random"):
            for seed in range(7):
                times = tuple(rng.uniform(0.001, 0.2, rng.integers(0, 5)))
                runs.append(EvalRun(name, path, policy, seed, float(rng.uniform(100, 400)),
                                    float(rng.uniform(50, 100)), float(rng.uniform(100, 500)),
                                    len(times) + 2, 1, times, 0, float(rng.uniform(1e5, 3e5)),
                                    float(rng.uniform(0, 20))))
    return runs


def test_summary_statistics_per_scenario_and_policy():
    runs = _runs(np.random.default_rng(4))
    summary = summarise(runs)
    assert [(s.scenario, s.policy) for s in summary] == [
        ("alpha", "nn_lambda"), ("alpha", "random"), ("beta", "nn_lambda"), ("beta", "random")]
    for s in summary:
        mine = [r for r in runs if r.scenario == s.scenario and r.policy == s.policy]
        worst = [r.max_revisit_s for r in mine]
        assert s.runs == len(mine) == 7
        assert s.max_revisit_mean_s == pytest.approx(np.mean(worst))
        assert s.max_revisit_p90_s == pytest.approx(np.percentile(worst, 90))
        assert s.max_revisit_min_s <= s.max_revisit_mean_s <= s.max_revisit_max_s
        times = [t for r in mine for t in r.plan_times_s]
        assert s.plan_time_p95_s == pytest.approx(np.percentile(times, 95))
        assert s.failure_rate == pytest.approx(len(mine) / sum(r.plans for r in mine))
        assert s.min_battery_j == min(r.min_battery_j for r in mine)
        assert s.shadow_time_max_s == max(r.shadow_time_s for r in mine)


def test_table_and_json_carry_every_cell():
    runs = _runs(np.random.default_rng(9))
    summary = summarise(runs)
    table = format_table(summary).splitlines()
    assert "max rev mean s" in table[0] and "plan p95 ms" in table[0]
    assert len(table) == 2 + len(summary)
    for line, s in zip(table[2:], summary):
        assert line.split()[:3] == [s.scenario, s.policy, str(s.runs)]
        assert f"{s.max_revisit_p90_s:.1f}" in line.split()
    data = json.loads(json.dumps(summary_json(summary, runs)))
    assert len(data["runs"]) == len(runs) and len(data["summary"]) == len(summary)
    assert data["summary"][0]["max_revisit_mean_s"] == pytest.approx(summary[0].max_revisit_mean_s)


def test_command_line_policies_are_the_planners():
    # The CLI modules keep their own copy so that `sunpatrol --help` does not import the planner.
    from autonomy import choice, cli_evaluate, cli_simulate, evaluate

    assert cli_evaluate.POLICIES == cli_simulate.POLICIES == evaluate.POLICIES == choice.POLICIES
