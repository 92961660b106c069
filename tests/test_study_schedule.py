"""Dealing a study's runs to processes and stacks (`navrl.experiment.schedule`), and training them side by side."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.config import VRACERConfig
from navrl.experiment.factories import observation_dim
from navrl.experiment.schedule import estimated_steps, plan_processes, stack_cost, train_in_processes

SWIMMERS = ("flow_blind", "vorticity", "velocity")


def study(seeds: int = 5, **overrides) -> list[VRACERConfig]:
    return [dataclasses.replace(VRACERConfig(), sensors=s, seed=k, workers=0, **overrides)
            for s in SWIMMERS for k in range(seeds)]


def test_every_run_once_in_a_stack_of_one_observation_size():
    runs = study()
    for processes in (1, 2, 3):
        plans = plan_processes(runs, processes)
        placed = [c for plan in plans for stack in plan.stacks for c in stack]
        assert sorted(placed, key=runs.index) == runs and len(placed) == len(runs)
        for plan in plans:
            for stack in plan.stacks:
                assert len({observation_dim(c.sensors) for c in stack}) == 1
        assert plans == plan_processes(runs, processes)  # deterministic


def test_one_process_is_one_stack_per_observation_size():
    (plan,) = plan_processes(study(), 1)
    assert [sorted({c.sensors for c in st}) for st in plan.stacks] in (
        [["flow_blind"], ["velocity", "vorticity"]], [["velocity", "vorticity"], ["flow_blind"]])


def test_two_processes_balance_the_estimated_cost():
    runs = study()
    one = plan_processes(runs, 1)[0].estimated_seconds
    plans = plan_processes(runs, 2)
    costs = [p.estimated_seconds for p in plans]
    assert len(plans) == 2 and max(costs) < 0.6 * one
    assert max(costs) - min(costs) < 0.15 * max(costs)
    assert costs == sorted(costs, reverse=True)
    # the cost model: a max(s) + b sum(s); a frozen run stops costing b
    a = stack_cost(runs[:1])
    assert stack_cost(runs[:2]) < 2 * a and stack_cost([]) == 0.0
    assert estimated_steps(runs[0]) == pytest.approx(20_000 * 51.0 / 2.0)


def test_max_stack_splits_each_process_into_consecutive_stacks():
    runs = study()  # 3 swimmers x 5 seeds
    for processes in (1, 2):
        unlimited = plan_processes(runs, processes)
        for k in (1, 2):
            plans = plan_processes(runs, processes, max_stack=k)
            placed = [c for plan in plans for stack in plan.stacks for c in stack]
            assert sorted(placed, key=runs.index) == runs and len(placed) == len(runs)
            assert max(len(st) for plan in plans for st in plan.stacks) == k
            for plan in plans:
                for stack in plan.stacks:
                    assert len({observation_dim(c.sensors) for c in stack}) == 1
                    assert [runs.index(c) for c in stack] == sorted(runs.index(c) for c in stack)
        assert plan_processes(runs, processes, max_stack=len(runs)) == unlimited
    alone = plan_processes(runs, 2, max_stack=1)
    assert all(len(st) == 1 for plan in alone for st in plan.stacks)
    costs = [p.estimated_seconds for p in alone]  # still balanced, each run costing a + b
    assert max(costs) - min(costs) < 0.15 * max(costs)
    assert sum(costs) == pytest.approx(sum(stack_cost([c]) for c in runs))


def test_bad_input():
    with pytest.raises(ValueError, match="at least 1"):
        plan_processes(study(1), 0)
    with pytest.raises(ValueError, match="max_stack must be at least 1"):
        plan_processes(study(1), 1, max_stack=0)
    assert plan_processes([], 2) == []


TINY = dict(episodes=30, warmup_frames=600, batch_size=64, memory_size=4096, envs_per_worker=16, frames_per_batch=128,
            eval_every=10**6, eval_episodes=16, final_eval_episodes=16, compile=False, progress=False)


@pytest.mark.numerics
def test_two_processes_train_report_and_repeat_exactly(tmp_path):
    """Side-by-side processes give every run its summary, and the same plan run again gives the same runs bit for
    bit (collection is in-process and each process's stacks are fixed by the plan)."""
    returns = []
    for attempt in ("first", "again"):
        runs = [dataclasses.replace(c, out_dir=str(tmp_path / attempt)) for c in study(1, **TINY)]
        report = train_in_processes(plan_processes(runs, 2))
        assert len(report) == 2 and all(r["wall_seconds"] > 0 for r in report)
        assert sorted(run for r in report for st in r["stacks"] for run in st["runs"]) == \
            sorted(c.run_name for c in runs)
        for c in runs:
            summary = json.loads((tmp_path / attempt / c.run_name / "summary.json").read_text())
            assert summary["episodes"] >= 30 and summary["task"]["name"] == "letter"
        returns.append({c.run_name: load_checkpoint(tmp_path / attempt / c.run_name / "checkpoint.pt",
                                                    kind="training")["record"]["returns"] for c in runs})
    for name, first in returns[0].items():
        assert torch.equal(first, returns[1][name]), name


def test_one_process_trains_here(tmp_path):
    """With one plan nothing is spawned: the stacks train in this process, one after another."""
    runs = [dataclasses.replace(c, out_dir=str(tmp_path)) for c in study(1, **TINY)
            if c.sensors != "velocity"]
    (report,) = train_in_processes(plan_processes(runs, 1))
    assert [st["runs"] for st in report["stacks"]] in (
        [["flow_blind_seed0"], ["vorticity_seed0"]], [["vorticity_seed0"], ["flow_blind_seed0"]])
    assert all((tmp_path / c.run_name / "policy.pt").exists() for c in runs)


def test_a_failing_process_is_named(tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the runs' folder should be")
    runs = [dataclasses.replace(c, out_dir=str(blocker)) for c in study(1, **TINY)]
    with pytest.raises(RuntimeError, match="--resume"):
        train_in_processes(plan_processes(runs, 2))
