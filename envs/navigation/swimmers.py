"""The physics of the task for a batch of swimmers, as plain torch tensors (no TorchRL, no gymnasium).

Both the TorchRL env and the gymnasium env wrap this one class, so the dynamics, reward and termination rules
exist once; the Euler step, its judgement and the disk draws are `dynamics`' functions, which the planner's rollout
calls too. Every operation is over the whole batch; finished swimmers stay frozen until they are reset.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..flow.mixture import FlowMixture
from .config import NavigationConfig
from .dynamics import COLLISION, EXIT, FAILURE_NAMES, NONE, TIMEOUT, euler_step, flow_time, judge_step, sample_disk
from .sensors import Sensor, SensorReading

__all__ = ["COLLISION", "EXIT", "FAILURE_NAMES", "NONE", "TIMEOUT", "SwimmerBatch"]  # codes: see dynamics.Outcome


class SwimmerBatch:
    """State and dynamics of n point swimmers in a periodic flow.

    X_{n+1} = X_n + Δt (U_swim [cos θ_n, sin θ_n] + U_flow(X_n, t_n)); reward
    r = −Δt + w (‖X_n − X_T‖ − ‖X_{n+1} − X_T‖) / U_swim + bonus·success.
    """

    def __init__(
        self,
        flow,
        sensors: Sequence[Sensor],
        n: int,
        config: NavigationConfig = NavigationConfig(),
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
    ) -> None:
        if n < 1:
            raise ValueError("need at least one swimmer")
        self.config = config
        self.device = torch.device(device)
        self.flow = flow.to(self.device)
        self.flow.check_covers(config.area)
        self.sensors = list(sensors)
        self.n = n
        self.generator = generator or torch.Generator(device=self.device)
        for s in self.sensors:
            for c in s.channels:
                self.flow.channel_index(c)  # raises a clear KeyError if a sensor needs a channel not loaded
        self._iu, self._iv = self.flow.channel_index("u"), self.flow.channel_index("v")
        self.keeps_previous = any(s.uses_previous for s in self.sensors)
        self.keeps_track = any(getattr(s, "uses_track", False) for s in self.sensors)
        self.obs_dim = sum(s.dim for s in self.sensors)
        self.labels = [lab for s in self.sensors for lab in s.labels]
        #: each sensor's noise std (a number, a per-output tensor, or None without noise), built once
        self._noise_std = [None if not s.noisy else s.noise if isinstance(s.noise, float)
                           else torch.tensor(s.noise, device=self.device) for s in self.sensors]
        self.phase_period = self.flow.shedding_period
        #: a `FlowMixture`: each swimmer's member flow, drawn at reset (None for one flow)
        self.which = torch.zeros(n, dtype=torch.int64, device=self.device) if isinstance(flow, FlowMixture) else None

        z = lambda *shape, dtype=torch.float32: torch.zeros(*shape, device=self.device, dtype=dtype)  # noqa: E731
        self.position = z(n, 2)
        self.start = z(n, 2)
        self.target = z(n, 2)
        self.t0 = z(n)
        self.steps = z(n, dtype=torch.int64)
        self.distance = z(n)
        self.samples = z(n, len(self.flow.channels))
        self.previous_samples = z(n, len(self.flow.channels)) if self.keeps_previous else None
        self.previous_position = z(n, 2) if self.keeps_track else None  # X_{n-1}; the start at n = 0
        self.previous_heading = z(n) if self.keeps_track else None  # θ_{n-1}; 0 (unused) at n = 0
        self.terminated = torch.ones(n, dtype=torch.bool, device=self.device)
        self.truncated = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.success = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.failure = z(n, dtype=torch.int64)

    # ------------------------------------------------------------------ episodes
    @property
    def done(self) -> torch.Tensor:
        """Episode over (terminated or truncated); such swimmers stay frozen until reset."""
        return self.terminated | self.truncated

    @property
    def time(self) -> torch.Tensor:
        """Flow time t_n = t_0 + n Δt of every swimmer."""
        return flow_time(self.t0, self.steps, self.config.dt)

    @property
    def trip_time(self) -> torch.Tensor:
        return self.steps.to(torch.float32) * self.config.dt

    def reset(
        self,
        mask: torch.Tensor | None = None,
        start: torch.Tensor | None = None,
        target: torch.Tensor | None = None,
        t0: torch.Tensor | None = None,
    ) -> None:
        """Start new episodes for the masked swimmers (all if mask is None); the others are untouched.

        Start, target and start time are drawn as the task says unless given (k rows each, k = mask.sum()).
        """
        cfg = self.config
        idx = torch.arange(self.n, device=self.device) if mask is None else mask.reshape(-1).nonzero().squeeze(-1)
        k = idx.numel()
        if k == 0:
            return
        draw_start = sample_disk(k, cfg.start_center, cfg.start_radius, self.generator, self.device)
        draw_target = sample_disk(k, cfg.target_center, cfg.target_radius, self.generator, self.device)
        period = self.phase_period
        if self.which is not None:  # a mixture: each episode's member, and its phase over that member's period
            members = torch.randint(self.flow.members, (k,), generator=self.generator, device=self.device)
            self.which = self.which.index_put((idx,), members)
            period = self.flow.periods[members]
        if cfg.random_phase:
            draw_t0 = torch.rand(k, generator=self.generator, device=self.device) * period
        else:
            draw_t0 = torch.zeros(k, device=self.device)
        start = draw_start if start is None else start.to(self.device, torch.float32).reshape(k, 2)
        target = draw_target if target is None else target.to(self.device, torch.float32).reshape(k, 2)
        t0 = draw_t0 if t0 is None else t0.to(self.device, torch.float32).reshape(k)
        # out-of-place writes: tensors handed out by earlier steps (TensorDicts a collector still holds) must
        # keep the values of the episodes that just ended
        put = lambda t, v: t.index_put((idx,), v)  # noqa: E731
        self.start = put(self.start, start)
        self.position = put(self.position, start)
        self.target = put(self.target, target)
        self.t0 = put(self.t0, t0)
        self.steps = put(self.steps, torch.zeros_like(idx))
        self.distance = put(self.distance, (start - target).norm(dim=-1))
        false = torch.zeros(k, dtype=torch.bool, device=self.device)
        self.terminated = put(self.terminated, false)
        self.truncated = put(self.truncated, false)
        self.success = put(self.success, false)
        self.failure = put(self.failure, torch.full_like(idx, NONE))
        self.samples = put(self.samples, self._sample(start[:, 0], start[:, 1], t0, idx))
        if self.previous_samples is not None:
            self.previous_samples = put(self.previous_samples, self._sample(start[:, 0], start[:, 1], t0 - cfg.dt, idx))
        if self.previous_position is not None:
            self.previous_position = put(self.previous_position, start)
            self.previous_heading = put(self.previous_heading, torch.zeros(k, device=self.device))

    def _sample(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor, rows: torch.Tensor | None = None
                ) -> torch.Tensor:
        """The flow at the points of swimmers `rows` (all when None), each in its own member flow of a mixture."""
        if self.which is None:
            return self.flow.sample(x, y, t)
        return self.flow.sample(x, y, t, which=self.which if rows is None else self.which[rows])

    # ------------------------------------------------------------------ dynamics
    def step(self, heading: torch.Tensor) -> dict[str, torch.Tensor]:
        """Advance every running swimmer by one Euler step with heading θ (radians, shape (n,)).

        Returns per-swimmer reward (zero for swimmers already finished, which do not move), and the terminated and
        truncated flags of every swimmer (finished ones keep reporting how they ended).
        """
        cfg = self.config
        active = ~self.done
        u = self.samples[:, self._iu]
        v = self.samples[:, self._iv]
        moved = euler_step(self.position, heading, u, v, cfg.dt, cfg.swim_speed)
        new_pos = torch.where(active.unsqueeze(-1), moved, self.position)
        steps = self.steps + active.to(torch.int64)
        new_samples = self._sample(new_pos[:, 0], new_pos[:, 1], flow_time(self.t0, steps, cfg.dt))

        success, collision, exited, dist = judge_step(
            self.position,
            new_pos,
            self.target,
            success_radius=cfg.success_radius,
            area=cfg.area,
            cylinder_radius=cfg.cylinder_radius or None,  # 0: no cylinder (the gyre)
            arrival=cfg.arrival,
        )
        success, collision, exited = active & success, active & collision, active & exited
        terminated = success | collision | exited
        truncated = active & ~terminated & (steps >= cfg.max_steps)
        end_dist = torch.where(success, torch.zeros_like(dist), dist) if cfg.exact_total_reward else dist
        reward = -cfg.dt + cfg.progress_weight * (self.distance - end_dist) / cfg.swim_speed
        reward = torch.where(active, reward + cfg.success_bonus * success.to(reward.dtype), torch.zeros_like(reward))

        if self.previous_samples is not None:
            self.previous_samples = torch.where(active.unsqueeze(-1), self.samples, self.previous_samples)
        self.samples = torch.where(active.unsqueeze(-1), new_samples, self.samples)
        if self.previous_position is not None:
            self.previous_position = torch.where(active.unsqueeze(-1), self.position, self.previous_position)
            self.previous_heading = torch.where(active, heading.to(self.previous_heading.dtype),
                                                self.previous_heading)
        self.position = new_pos
        self.steps = steps
        self.distance = torch.where(active, dist, self.distance)
        self.success = self.success | success
        failure = torch.where(collision, COLLISION, torch.where(exited, EXIT, torch.where(truncated, TIMEOUT, NONE)))
        self.failure = torch.where(active, failure, self.failure)
        self.terminated = self.terminated | terminated
        self.truncated = self.truncated | truncated
        return {"reward": reward, "terminated": self.terminated, "truncated": self.truncated}

    # ------------------------------------------------------------------ sensing
    def observe(self) -> torch.Tensor:
        """The sensor set's (n, obs_dim) observation of the current state, noise included."""
        reading = SensorReading(
            self.position, self.target, self.time, self.flow.channels, self.samples, self.previous_samples,
            self.previous_position, self.previous_heading, self.steps,
        )
        parts = []
        for s, std in zip(self.sensors, self._noise_std, strict=True):
            out = s.read(reading)
            if std is not None:
                out = out + std * torch.randn(out.shape, generator=self.generator, device=self.device)
            parts.append(out)
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Everything needed to continue the same episodes (the flow itself is not included)."""
        names = (
            "position",
            "start",
            "target",
            "t0",
            "steps",
            "distance",
            "samples",
            "terminated",
            "truncated",
            "success",
            "failure",
        )
        state = {k: getattr(self, k).clone() for k in names}
        if self.previous_samples is not None:
            state["previous_samples"] = self.previous_samples.clone()
        if self.previous_position is not None:
            state["previous_position"] = self.previous_position.clone()
            state["previous_heading"] = self.previous_heading.clone()
        if self.which is not None:
            state["which"] = self.which.clone()
        state["generator"] = self.generator.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            if k == "generator":
                self.generator.set_state(v)
            else:
                setattr(self, k, v.to(self.device).clone())
