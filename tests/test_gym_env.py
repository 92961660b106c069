"""The single-swimmer gymnasium entry `navrl/CylinderWake-v0`, its vector and TorchRL wrappers."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers navrl/CylinderWake-v0)
from envs.navigation import NavigationEnv


@pytest.mark.parametrize("sensors", ["flow_blind", "vorticity", "velocity", "track", "track_vorticity"])
def test_passes_the_gymnasium_checker(sensors):
    env = gym.make("navrl/CylinderWake-v0", sensors=sensors)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == ({"flow_blind": 2, "track": 6, "track_vorticity": 8}.get(sensors, 4),)


def test_final_info_reports_the_outcome():
    env = gym.make("navrl/CylinderWake-v0", sensors="velocity")
    obs, info = env.reset(seed=0, options={"start": (5.0, 1.0), "target": (5.0, 1.0 + 0.24), "start_time": 0.0})
    # swim straight up in the still-ish wake: the flow pushes it sideways, so only check the episode ends cleanly
    for _ in range(500):
        obs, reward, terminated, truncated, info = env.step(np.array([math.pi / 2], dtype=np.float32))
        if terminated or truncated:
            break
    assert terminated or truncated
    assert isinstance(info["is_success"], bool) and info["outcome"] in ("success", "exit", "collision", "timeout")
    assert info["is_success"] == (info["outcome"] == "success")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))


def test_same_dynamics_as_the_batched_env():
    genv = gym.make("navrl/CylinderWake-v0", sensors="velocity").unwrapped
    tenv = NavigationEnv(1, sensors="velocity")
    opts = {"start": (4.2, -1.5), "target": (5.5, 2.5), "start_time": 1.7}
    obs, _ = genv.reset(seed=0, options=opts)
    from tensordict import TensorDict

    td = tenv.reset(
        TensorDict(
            {
                "start": torch.tensor([[4.2, -1.5]]),
                "target": torch.tensor([[5.5, 2.5]]),
                "start_time": torch.tensor([[1.7]]),
            },
            [1],
        )
    )
    np.testing.assert_allclose(obs, td["observation"][0].numpy(), atol=1e-6)
    for k in range(10):
        a = 0.3 * k
        obs, r, *_ = genv.step(np.array([a], dtype=np.float32))
        td["action"] = torch.tensor([[a]])
        td = tenv.step(td)["next"]
        np.testing.assert_allclose(obs, td["observation"][0].numpy(), atol=1e-5)
        assert r == pytest.approx(td["reward"].item(), abs=1e-5)


def test_bad_actions_are_rejected():
    env = gym.make("navrl/CylinderWake-v0").unwrapped
    env.reset(seed=1)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError):
        env.step(np.zeros(2))


def test_sync_vector_env_and_torchrl_wrapper():
    vec = gym.vector.SyncVectorEnv([lambda: gym.make("navrl/CylinderWake-v0") for _ in range(4)])
    obs, _ = vec.reset(seed=3)
    assert obs.shape == (4, 4)
    obs, rew, term, trunc, _ = vec.step(np.zeros((4, 1), dtype=np.float32))
    assert rew.shape == (4,)
    from torchrl.envs import GymEnv

    env = GymEnv("navrl/CylinderWake-v0", sensors="velocity")
    env.set_seed(0)
    rollout = env.rollout(20)
    assert rollout["next", "observation"].shape[-1] == 4 and rollout.shape[0] >= 1


def test_render_returns_an_image():
    env = gym.make("navrl/CylinderWake-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(1, dtype=np.float32))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[-1] == 3 and frame.dtype == np.uint8
