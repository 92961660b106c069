"""Task presets (letter: D/12, published: D/6) everywhere a task is chosen, and the segment arrival rule."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import pytest
import torch
from tensordict import TensorDict

import envs  # noqa: F401  (registers navrl/CylinderWake-v0)
from envs.navigation import (
    TASKS,
    NavigationConfig,
    NavigationEnv,
    task_name,
    task_preset,
    task_record,
)
from navrl.experiment.config import VRACERConfig, parse_args
from navrl.experiment.export import env_for, export_policy, load_policy, task_config
from navrl.experiment.run import check_resumed_task
from navrl.vracer.networks import make_actor_critic

pytestmark = pytest.mark.usefixtures("one_thread")


def test_presets_and_names():
    assert TASKS["letter"] == NavigationConfig() and TASKS["letter"].success_radius == pytest.approx(1 / 12)
    assert TASKS["published"].success_radius == pytest.approx(1 / 6)
    # nothing but the radius differs between the two texts' cylinder tasks
    diff = {k for k, v in dataclasses.asdict(TASKS["letter"]).items()
            if dataclasses.asdict(TASKS["published"])[k] != v}
    assert diff == {"success_radius"}
    assert task_name(NavigationConfig()) == "letter" and task_name(task_preset("published")) == "published"
    assert task_name(task_preset("letter", max_steps=200)) == "custom"
    rec = task_record(task_preset("published"))
    assert rec["name"] == "published" and rec["success_radius"] == pytest.approx(1 / 6)
    with pytest.raises(ValueError, match="unknown task"):
        task_preset("nature")
    with pytest.raises(ValueError, match="arrival"):
        NavigationConfig(arrival="midpoint")
    with pytest.raises(ValueError, match="not both"):
        NavigationEnv(2, config=NavigationConfig(), task="published")


def test_envs_take_the_task():
    env = NavigationEnv(3, sensors="flow_blind", task="published")
    assert env.config == TASKS["published"]
    assert NavigationEnv(3, sensors="flow_blind").config == TASKS["letter"]
    genv = gym.make("navrl/CylinderWake-v0", sensors="velocity", task="published").unwrapped
    assert genv.config.success_radius == pytest.approx(1 / 6)


def _one_step(config: NavigationConfig, start, target) -> tuple[bool, torch.Tensor]:
    """One Euler step from `start` with heading 0 (downstream) at t = 0: (arrived?, end position)."""
    env = NavigationEnv(1, sensors="flow_blind", config=config, compile_flow=False)
    td = env.reset(TensorDict({"start": torch.tensor([start]), "target": torch.tensor([target]),
                               "start_time": torch.zeros(1, 1)}, [1]))
    td["action"] = torch.zeros(1, 1)
    out = env.step(td)["next"]
    return bool(out["success"].item()), out["position"][0]


def test_segment_arrival_counts_a_step_that_passes_over_the_target():
    """A target 0.03 D beside the middle of a step (≈ 0.5 D long downstream) is missed at the step's end (≈ 0.25 D
    away) but passed over by its segment; a target 0.5 D beside the middle is missed both ways."""
    start = (5.0, -2.0)
    _, end = _one_step(NavigationConfig(), start, (12.0, 4.0))
    middle = (torch.tensor(start) + end) / 2
    step = end - torch.tensor(start)
    normal = torch.tensor([-step[1], step[0]]) / step.norm()
    assert step.norm() > 0.4  # downstream: swim speed plus the free stream
    near = (middle + 0.03 * normal).tolist()
    assert not _one_step(NavigationConfig(), start, near)[0]
    assert _one_step(NavigationConfig(arrival="segment"), start, near)[0]
    far = (middle + 0.5 * normal).tolist()
    assert not _one_step(NavigationConfig(arrival="segment"), start, far)[0]


def test_success_radius_is_what_the_env_judges():
    """The same episodes with the published radius succeed at least as often, and at least once more here."""
    def naive_success(task: str) -> torch.Tensor:
        from navrl.experiment.evaluation import evaluate
        from navrl.experiment.policies import naive_policy

        env = NavigationEnv(400, sensors="flow_blind", task=task)
        return evaluate(env, naive_policy(), 400, seed=3).success

    letter, published = naive_success("letter"), naive_success("published")
    assert bool((published | ~letter).all())  # every letter success is a published success
    assert int(published.sum()) > int(letter.sum())


def test_policy_files_and_configs_say_their_task(tmp_path):
    ac = make_actor_critic(2, 1)
    path = export_policy(tmp_path / "p.pt", ac.net, {}, "flow_blind", task_preset("published"))
    _, payload = load_policy(path)
    assert payload["task_name"] == "published" and task_config(payload) == TASKS["published"]
    assert env_for(payload, 2).config == TASKS["published"]  # the policy's own task unless another is named
    assert env_for(payload, 2, task="letter").config == TASKS["letter"]
    cfg = parse_args(VRACERConfig(), ["--task", "published"])
    assert cfg.task == "published"
    with pytest.raises(SystemExit):
        parse_args(VRACERConfig(), ["--task", "nature"])
    with pytest.raises(ValueError, match="--task letter"):
        check_resumed_task({"config": {"task": "letter"}}, cfg, tmp_path / "checkpoint.pt")
    check_resumed_task({"config": {}}, VRACERConfig(), tmp_path / "checkpoint.pt")  # older checkpoints: letter
