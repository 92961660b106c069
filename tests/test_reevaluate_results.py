"""`recipes/reevaluate_results.py`: which committed policies it re-evaluates, and that it holds each to the success
its folder committed; `recipes/evaluate.py --arrival`, which the evaluation-only arrival ablations need."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch
from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)

from envs.navigation import NavigationEnv
from navrl.experiment.export import export_policy
from navrl.vracer.networks import make_actor_critic


def _recipe(name: str):
    return load_script(f"recipes/{name}.py", f"{name}_recipe")  # registered: its dataclass looks its module up


def _policy(path: Path, sensors: str = "velocity", seed: int = 0) -> Path:
    torch.manual_seed(seed)
    dim = NavigationEnv(1, sensors=sensors, task="published").observation_spec["observation"].shape[-1]
    return export_policy(path, make_actor_critic(dim, 1).net, {}, sensors,
                         NavigationEnv(1, sensors=sensors, task="published").config)


def _write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_the_plan_takes_each_swimmers_lowest_seed_and_an_evaluation_only_folders_own_task(tmp_path):
    reeval = _recipe("reevaluate_results")
    results = tmp_path / "results"
    study = results / "study"
    for name in ("flow_blind_seed1", "flow_blind_seed0", "velocity_seed2"):
        _policy(study / "policies" / f"{name}.pt", name.split("_seed")[0])
    _write_csv(study / "runs.csv", [{"swimmer": "flow_blind", "seed": 1, "success_rate": 0.3},
                                    {"swimmer": "flow_blind", "seed": 0, "success_rate": 0.2},
                                    {"swimmer": "velocity", "seed": 2, "success_rate": 0.99},
                                    {"swimmer": "velocity", "seed": 3, "success_rate": 0.98}])  # seed 3: no file
    only = results / "ablations" / "segment"
    _write_csv(only / "runs.csv", [{"swimmer": "flow_blind", "seed": 0, "success_rate": 0.25,
                                    "policy": str(study / "policies" / "flow_blind_seed0.pt")}])
    (only / "summary.json").write_text(json.dumps({"task": {"arrival": "segment", "flow": "cylinder_re400"}}))
    _write_csv(results / "summaries_only" / "runs.csv", [{"swimmer": "velocity", "seed": 0, "success_rate": 1.0}])

    items = {(i.folder, Path(i.policy).name): i for i in reeval.plan(results)}
    assert sorted(items) == [("ablations/segment", "flow_blind_seed0.pt"), ("study", "flow_blind_seed0.pt"),
                             ("study", "velocity_seed2.pt")]
    seed0 = items["study", "flow_blind_seed0.pt"]
    assert seed0.committed == 0.2 and seed0.arguments == []
    assert items["ablations/segment", "flow_blind_seed0.pt"].arguments == ["--arrival", "segment", "--flow",
                                                                          "cylinder_re400"]
    assert reeval.wakes_needed(items["study", "velocity_seed2.pt"]) == []  # the shipped wake is never generated


def test_a_committed_number_off_by_more_than_the_tolerance_fails_the_pass(tmp_path):
    """Two folders commit the same policy: one with the success its evaluation gives, one two points off. The
    pass measures both through `evaluate.py`, writes both rows, and exits 1 for the one outside 0.5 points."""
    reeval, evaluate = _recipe("reevaluate_results"), _recipe("evaluate")
    policy = _policy(tmp_path / "policy.pt")
    assert evaluate.main([str(policy), "--json", str(tmp_path / "e.json"), "--no-write", "--threads", "1"]) == 0
    rate = json.loads((tmp_path / "e.json").read_text())["success_rate"]
    results = tmp_path / "results"
    for folder, committed in (("right", rate), ("wrong", rate + 0.02)):
        _write_csv(results / folder / "runs.csv", [{"swimmer": "velocity", "seed": 0, "success_rate": committed,
                                                    "policy": str(policy)}])
        (results / folder / "summary.json").write_text(json.dumps({"task": {}}))
    assert reeval.main(["--results", str(results)]) == 1
    with open(results / "reevaluation" / "reevaluation.csv", newline="") as fh:
        rows = {r["folder"]: r for r in csv.DictReader(fh)}
    assert rows["right"]["within_tolerance"] == "True" and float(rows["right"]["difference_points"]) == 0.0
    assert rows["wrong"]["within_tolerance"] == "False" and float(rows["wrong"]["difference_points"]) == -2.0
    summary = json.loads((results / "reevaluation" / "summary.json").read_text())
    assert summary["policies"] == 2 and summary["within_tolerance"] == 1 and summary["not_evaluated"] == []


def test_evaluate_judges_arrival_by_the_rule_it_is_given(tmp_path):
    """`--arrival segment` evaluates the same episodes with arrival anywhere along each step: the summary says
    so, and no episode that arrives at a step's end fails to arrive along it."""
    evaluate = _recipe("evaluate")
    rates = {}
    for rule in ("step_end", "segment"):
        out = tmp_path / f"{rule}.json"
        assert evaluate.main(["--policy", "naive", "--task", "published", "--episodes", "300", "--arrival", rule,
                              "--json", str(out), "--no-write", "--threads", "1"]) == 0
        summary = json.loads(out.read_text())
        assert summary["task"]["arrival"] == rule
        rates[rule] = summary["success_rate"]
    assert rates["segment"] >= rates["step_end"]
