"""`navrl/CylinderWake-v0` and `navrl/DoubleGyre-v0`: one swimmer as a `gymnasium.Env`, for Stable-Baselines3 and
other gymnasium users.

    import envs, gymnasium
    env = gymnasium.make("navrl/CylinderWake-v0", sensors="velocity")
    env = gymnasium.make("navrl/CylinderWake-v0", sensors="velocity", task="published")   # success within D/6
    env = gymnasium.make("navrl/DoubleGyre-v0", sensors="velocity")                       # the double gyre task

The dynamics are the batched env's (`SwimmerBatch` with one swimmer). The heading is a Box(−π, π) action (only
cos θ and sin θ matter, and SB3 wants bounded actions). The last step's `info["is_success"]` tells the outcome.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from .config import NavigationConfig, resolve_task
from .flows import Flow, build_flow
from .sensors import resolve_sensors
from .swimmers import FAILURE_NAMES, SwimmerBatch


@lru_cache(maxsize=8)
def _shared_flow(flow: str | None, channels: tuple[str, ...], config: NavigationConfig) -> Flow:
    """One read-only copy of a flow per process, shared by every gymnasium env (vector envs hold many)."""
    return build_flow(config, channels, flow)


class NavigationGymEnv(gym.Env):
    """A single swimmer crossing the task's flow: the Re = 400 cylinder wake by default, the double gyre with
    ``task="double_gyre"`` (`navrl/DoubleGyre-v0`); see `NavigationEnv` for the task."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        sensors: str = "velocity",
        flow: str | Path | Flow | None = None,
        config: NavigationConfig | None = None,
        task: str | None = None,
        sensor_noise: float | None = None,
        render_mode: str | None = None,
        **config_overrides,
    ) -> None:
        config = resolve_task(config, task, config_overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        sensor_list = resolve_sensors(sensors, sensor_noise)
        channels = tuple(dict.fromkeys(["u", "v", "omega"] + [c for s in sensor_list for c in s.channels]))
        if isinstance(flow, str | Path | None):
            flow = _shared_flow(None if flow is None else str(flow), channels, config)
        else:
            flow = build_flow(config, channels, flow)
        self.swimmers = SwimmerBatch(flow, sensor_list, 1, config, "cpu", torch.Generator())
        self.config = config
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.swimmers.obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-math.pi, math.pi, shape=(1,), dtype=np.float32)
        self._path: list[np.ndarray] = []
        self._seeded = False

    def _obs(self) -> np.ndarray:
        return self.swimmers.observe()[0].numpy().astype(np.float32)

    def _info(self) -> dict:
        s = self.swimmers
        return {
            "position": s.position[0].numpy().copy(),
            "target": s.target[0].numpy().copy(),
            "time": float(s.time[0]),
            "step_count": int(s.steps[0]),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """New episode. `options` may fix "start", "target" (x, y) and "start_time" (flow time)."""
        super().reset(seed=seed)
        if seed is not None or not self._seeded:
            self.swimmers.generator.manual_seed(int(self.np_random.integers(2**62)))
            self._seeded = True
        opts = options or {}
        as_t = lambda k, shape: None if k not in opts else torch.as_tensor(opts[k], dtype=torch.float32).reshape(shape)  # noqa: E731
        self.swimmers.reset(start=as_t("start", (1, 2)), target=as_t("target", (1, 2)), t0=as_t("start_time", (1,)))
        self._path = [self.swimmers.position[0].numpy().copy()]
        return self._obs(), self._info()

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"action must hold one heading, got shape {np.shape(action)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a}")
        if bool(self.swimmers.done[0]):
            raise RuntimeError("the episode has ended; call reset()")
        out = self.swimmers.step(torch.tensor(a, dtype=torch.float32))
        terminated, truncated = bool(out["terminated"][0]), bool(out["truncated"][0])
        info = self._info()
        self._path.append(self.swimmers.position[0].numpy().copy())
        if terminated or truncated:
            info["is_success"] = bool(self.swimmers.success[0])
            info["outcome"] = "success" if info["is_success"] else FAILURE_NAMES[int(self.swimmers.failure[0])]
            info["trip_time"] = float(self.swimmers.trip_time[0])
        return self._obs(), float(out["reward"][0]), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from .render import render_frame

        s = self.swimmers
        return render_frame(
            s.flow, float(s.time[0]), np.stack(self._path), s.start[0].numpy(), s.target[0].numpy(), self.config
        )

