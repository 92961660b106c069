"""`NavigationEnv`: the navigation task as a batched, TensorDict-native TorchRL environment."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .config import NavigationConfig, resolve_task
from .flows import Flow, build_flow, channel_scales
from .sensors import Sensor, resolve_sensors, scaled_noise
from .swimmers import SwimmerBatch

#: keys written besides "observation" at every reset and step (for evaluation and plots)
INFO_KEYS = ("position", "target", "time", "step_count", "success", "failure", "trip_time")


def load_flow_for(
    sensors: Sequence[Sensor], flow: Flow | str | Path | None, device, compile: bool,
    config: NavigationConfig | None = None,
) -> Flow:
    """The flow with the channels the dynamics (u, v), the pictures (ω) and the sensors need: `flow` if given (an
    object, a flow name or a dataset path), else the one `config` names (`envs.navigation.flows.build_flow`)."""
    channels = ["u", "v", "omega"] + [c for s in sensors for c in s.channels]
    return build_flow(config if config is not None else NavigationConfig(), channels, flow, device, compile)


class NavigationEnv(EnvBase):
    """n swimmers in the Re = 400 cylinder wake, stepped as one tensor operation (batch_size = [n]).

    Keys: "observation" (n, obs_dim) from the sensor set; "action" (n, 1) heading θ in radians; "reward" (n, 1);
    "done"/"terminated"/"truncated" (n, 1). Also, for evaluation and plotting: "position", "target" (n, 2),
    "time" (flow time, n, 1), "step_count", "success", "failure" (0 none, 1 exit, 2 collision, 3 timeout) and
    "trip_time" (n, 1). Finished swimmers stay frozen (reward 0) until reset, so plain `step` never corrupts
    them; `step_and_maybe_reset` (collectors) resets exactly the finished rows through the "_reset" mask.

    `env.reset(TensorDict({"start": ..., "target": ..., "start_time": ...}, [n]))` starts chosen episodes
    instead of random ones (any subset of the three keys).

    Args:
        num_swimmers: batch size.
        sensors: a registered sensor-set name (flow_blind, vorticity, velocity, velocity_vorticity,
            velocity_gradient, pressure, ...) or a list of `Sensor` objects.
        flow: a `FlowField` or `AnalyticFlow`, a flow name (`envs.navigation.flows.FLOWS`) or a dataset path; None:
            the flow the task names (the packaged Re = 400 wake for the cylinder tasks, the double gyre for its task).
        config: task numbers (`NavigationConfig`); keyword overrides of it are accepted too.
        task: a named task instead of `config`: ``"letter"`` (the default, D/12), ``"published"`` (D/6) or
            ``"double_gyre"`` (the published version's second flow).
        sensor_noise: if given, the std of Gaussian noise on every flow sensor (absolute, in the flow's units).
        relative_noise: if given, σ of Gaussian noise on every flow channel relative to the flow's scale of that
            channel (`envs.navigation.flows.channel_scales` over the task's area: U∞ for u and v, the RMS
            vorticity for ω); give one of the two.
        compile_flow: fuse flow sampling with `torch.compile` (default: on for batches ≥ 256).
        seed: seeds the env's generator (starts, targets, phases, sensor noise).
    """

    def __init__(
        self,
        num_swimmers: int = 1,
        sensors: str | Sequence[Sensor] = "velocity",
        flow: Flow | str | Path | None = None,
        config: NavigationConfig | None = None,
        task: str | None = None,
        sensor_noise: float | None = None,
        relative_noise: float | None = None,
        device: torch.device | str = "cpu",
        compile_flow: bool | None = None,
        seed: int | None = None,
        **config_overrides,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_swimmers]))
        config = resolve_task(config, task, config_overrides)
        self.config = config
        self.sensor_set = sensors if isinstance(sensors, str) else "custom"
        sensor_list = resolve_sensors(sensors, sensor_noise)
        compile_flow = num_swimmers >= 256 if compile_flow is None else compile_flow
        flow = load_flow_for(sensor_list, flow, self.device, compile_flow, config)
        if relative_noise is not None:
            if sensor_noise is not None:
                raise ValueError("give sensor_noise (absolute) or relative_noise (× the flow's scales), not both")
            sensor_list = scaled_noise(sensor_list, relative_noise, channel_scales(flow, config.area))
        self.swimmers = SwimmerBatch(
            flow, sensor_list, num_swimmers, config, self.device, torch.Generator(device=self.device)
        )
        self.flow = self.swimmers.flow
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    def resized(self, num_swimmers: int) -> NavigationEnv:
        """The same env (sensor set with its noise, the same flow object, task, device) with another batch size;
        its generator is unseeded (call `set_seed`)."""
        env = NavigationEnv(num_swimmers, sensors=self.sensors, flow=self.flow, config=self.config,
                                    device=self.device)
        env.sensor_set = self.sensor_set
        return env

    @property
    def sensors(self) -> list[Sensor]:
        return self.swimmers.sensors

    @property
    def observation_labels(self) -> list[str]:
        return self.swimmers.labels

    def _make_specs(self) -> None:
        n, dev = self.batch_size[0], self.device
        b = (n,)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*b, self.swimmers.obs_dim), device=dev),
            position=Unbounded(shape=(*b, 2), device=dev),
            target=Unbounded(shape=(*b, 2), device=dev),
            time=Unbounded(shape=(*b, 1), device=dev),
            step_count=Bounded(0, self.config.max_steps, shape=(*b, 1), dtype=torch.int64, device=dev),
            success=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            failure=Bounded(0, 3, shape=(*b, 1), dtype=torch.int64, device=dev),
            trip_time=Unbounded(shape=(*b, 1), device=dev),
            shape=b,
            device=dev,
        )
        self.action_spec = Unbounded(shape=(*b, 1), device=dev)
        self.reward_spec = Unbounded(shape=(*b, 1), device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            shape=b,
            device=dev,
        )

    def _state_td(self) -> dict[str, torch.Tensor]:
        s = self.swimmers
        return {
            "observation": s.observe(),
            "position": s.position,
            "target": s.target,
            "time": s.time.unsqueeze(-1),
            "step_count": s.steps.unsqueeze(-1),
            "success": s.success.unsqueeze(-1),
            "failure": s.failure.unsqueeze(-1),
            "trip_time": s.trip_time.unsqueeze(-1),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        given = {}
        if tensordict is not None:
            keys = tensordict.keys()
            if "_reset" in keys:
                mask = tensordict.get("_reset").reshape(-1)
            # optional fixed episodes: "start", "target" (n, 2) and "start_time" (n, 1), rows of the reset swimmers
            rows = slice(None) if mask is None else mask
            given = {
                k: tensordict.get(name)[rows]
                for k, name in (("start", "start"), ("target", "target"), ("t0", "start_time"))
                if name in keys
            }
        self.swimmers.reset(mask, **given)
        out = self._state_td()
        done = self.swimmers.done.unsqueeze(-1)  # False for every row just reset
        out.update(done=done, terminated=torch.zeros_like(done), truncated=torch.zeros_like(done))
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        heading = self._check_action(tensordict.get("action"))
        result = self.swimmers.step(heading)
        out = self._state_td()
        terminated = result["terminated"].unsqueeze(-1)
        truncated = result["truncated"].unsqueeze(-1)
        out.update(
            reward=result["reward"].unsqueeze(-1),
            terminated=terminated,
            truncated=truncated,
            done=terminated | truncated,
        )
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _check_action(self, action: torch.Tensor | None) -> torch.Tensor:
        """A clear error instead of a corrupted state for missing, misshaped, non-float or non-finite actions."""
        n = self.batch_size[0]
        if action is None:
            raise KeyError("the tensordict passed to step() has no 'action'")
        if not torch.is_floating_point(action):
            raise TypeError(f"action must be a floating-point heading in radians, got dtype {action.dtype}")
        if action.shape not in ((n, 1), (n,)):
            raise ValueError(f"action must have shape ({n}, 1) — one heading per swimmer — got {tuple(action.shape)}")
        heading = action.reshape(n).to(torch.float32)
        if not torch.isfinite(heading).all():
            bad = (~torch.isfinite(heading)).nonzero().flatten()[:5].tolist()
            raise ValueError(f"action holds NaN/Inf headings (swimmers {bad}...); the state was not changed")
        return heading

    def _set_seed(self, seed: int | None) -> None:
        self.swimmers.generator.manual_seed(int(seed) if seed is not None else torch.seed())

    def state_dict(self, *args, **kwargs) -> dict:
        return {"swimmers": self.swimmers.state_dict()}

    def load_state_dict(self, state_dict: dict, *args, **kwargs) -> None:
        self.swimmers.load_state_dict(state_dict["swimmers"])

    def __repr__(self) -> str:
        return (
            f"NavigationEnv(num_swimmers={self.batch_size[0]}, sensors={self.sensor_set} "
            f"{self.observation_labels}, device={self.device}, flow={self.flow!r})"
        )
