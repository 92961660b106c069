"""Evaluation of policies on fixed episode sets, the naive baseline, and the pictures."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from envs.navigation import CylinderNavigationEnv
from envs.navigation.render import animate_rollout, plot_trajectories
from navrl.experiment.evaluation import evaluate
from navrl.experiment.policies import naive_policy


def test_naive_policy_points_at_the_target():
    from tensordict import TensorDict

    td = TensorDict(
        {"position": torch.tensor([[0.0, 0.0], [1.0, 1.0]]), "target": torch.tensor([[0.0, 2.0], [0.0, 1.0]])}, [2]
    )
    out = naive_policy()(td)
    torch.testing.assert_close(out["action"].flatten(), torch.tensor([np.pi / 2, np.pi]))


def test_evaluation_is_reproducible_and_complete():
    env = CylinderNavigationEnv(50, sensors="flow_blind")
    a = evaluate(env, naive_policy(), 120, seed=5, keep_trajectories=7)
    b = evaluate(env, naive_policy(), 120, seed=5, keep_trajectories=7)
    assert a.episodes == 120
    torch.testing.assert_close(a.trip_time, b.trip_time)
    torch.testing.assert_close(a.start, b.start)
    outcomes = a.failure_breakdown()
    assert sum(outcomes.values()) == pytest.approx(1.0)
    assert a.trajectories.shape[1] == 7
    # every kept path starts at its start point and ends where the episode ended
    torch.testing.assert_close(a.trajectories[0], a.start[:7])
    steps = (a.trip_time[:7] / 0.3).round().long()
    for i in range(7):
        assert torch.isfinite(a.trajectories[: steps[i] + 1, i]).all()
        assert torch.isnan(a.trajectories[steps[i] + 1 :, i]).all()
    json.dumps(a.summary())
    other = evaluate(env, naive_policy(), 120, seed=6)
    assert not torch.equal(other.start, a.start)


def test_pictures_are_written(tmp_path):
    env = CylinderNavigationEnv(6, sensors="flow_blind")
    res = evaluate(env, naive_policy(), 6, seed=0, keep_trajectories=6)
    fig = plot_trajectories(env.flow, res.trajectories.numpy(), res.success.numpy(), res.target.numpy())
    fig.savefig(tmp_path / "paths.png")
    assert (tmp_path / "paths.png").stat().st_size > 10_000
    short = res.trajectories[:12].numpy()
    gif = animate_rollout(env.flow, short, res.success.numpy(), res.target.numpy(), 0.0, tmp_path / "a.gif")
    assert gif.stat().st_size > 10_000
    with pytest.raises(ValueError, match="unsupported"):
        animate_rollout(env.flow, short, res.success.numpy(), res.target.numpy(), 0.0, tmp_path / "a.avi")
