"""The naive-sensitivity table: the same episodes in every row, so looser arrival rules only add successes."""

from __future__ import annotations

import pytest
import torch

from envs.navigation import NavigationEnv, task_preset
from navrl.experiment.evaluation import evaluate
from navrl.experiment.policies import naive_policy
from navrl.studies.sensitivity import Variant, naive_sensitivity, sensitivity_variants

pytestmark = pytest.mark.usefixtures("one_thread")


def test_variants_cover_the_issue_table():
    rows = sensitivity_variants()
    assert {r.factor for r in rows} == {"radius x arrival", "time limit", "navigation area"}
    radii = {round(r.task.success_radius, 6) for r in rows}
    assert radii == {round(1 / 12, 6), round(1 / 6, 6), 0.25}
    assert {r.task.max_steps for r in rows} == {100, 200, 400}
    assert {r.task.arrival for r in rows} == {"step_end", "segment"}
    bounds = NavigationEnv(1, sensors="flow_blind").flow.bounds
    assert any(tuple(r.task.area) == tuple(round(v, 6) for v in bounds) for r in rows)


def _successes(task) -> torch.Tensor:
    env = NavigationEnv(300, sensors="flow_blind", config=task, compile_flow=False)
    return evaluate(env, naive_policy(), 600, seed=11, keep_trajectories=0).success


def test_looser_rules_keep_every_success():
    letter = task_preset("letter")
    base = _successes(letter)
    for looser in (dict(success_radius=1 / 6), dict(arrival="segment"), dict(max_steps=800),
                   dict(area=(-2.5, 14.5, -6.5, 6.5))):
        more = _successes(task_preset("letter", **looser))
        assert bool((more | ~base).all()), looser  # every success under the letter's rule stays one
    assert int(_successes(task_preset("letter", success_radius=1 / 4)).sum()) > int(base.sum())


def test_rows_report_what_they_measured():
    variants = [Variant("radius", "D/12", task_preset("letter")), Variant("radius", "D/6", task_preset("published"))]
    rows = naive_sensitivity(500, seed=5, variants=variants, progress=False)
    assert [r["label"] for r in rows] == ["D/12", "D/6"]
    for r in rows:
        assert r["episodes"] == 500 and r["successes"] == round(r["success_rate"] * 500)
        assert sum(r["outcomes"].values()) == pytest.approx(1.0, rel=1e-5)
    assert rows[1]["successes"] >= rows[0]["successes"]
