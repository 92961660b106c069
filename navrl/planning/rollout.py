"""Batched swimmer rollouts for the planners: the environment's Euler dynamics, and continuous-time paths.

`euler_rollout` steps swimmers with the environment's own functions (`envs.navigation.dynamics`: X_{n+1} = X_n +
Δt (F [cos θ_n, sin θ_n] + U(X_n, t_n)), success when ‖X − target‖ < 1/12 for the letter's task, failure when
leaving the area or entering the cylinder, a step limit) and the task's numbers from its `NavigationConfig`, so
that a planner's policy is scored on the very dynamics RL faces — for any velocity callable, not only a
`FlowField`, and in float64 if wanted, which is why it does not drive a `SwimmerBatch` itself. `extract_path`
integrates the continuous dynamics under the optimal feedback heading with small Heun steps: the paths to draw,
and an independent check of the solver (an achieved trip time can only be ≥ the optimum).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from envs.navigation.config import NavigationConfig
from envs.navigation.dynamics import COLLISION, EXIT, NONE, SUCCESS, euler_step, flow_time, judge_step

from .geometry import Area, Obstacle, point_blocked
from .velocity import as_velocity
from .wake import DEFAULT_TASK

PolicyFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""policy(position (B, 2), target (B, 2), time (B,)) -> heading θ (B,)."""

#: the one set of outcome codes (`envs.navigation.dynamics.Outcome`) under the planner's names
RUNNING, LEFT_AREA, HIT_OBSTACLE = NONE, EXIT, COLLISION
__all__ = ["HIT_OBSTACLE", "LEFT_AREA", "RUNNING", "SUCCESS", "RolloutResult", "euler_rollout", "extract_path"]


@dataclass
class RolloutResult:
    """Outcome per swimmer: status (an `Outcome` code: RUNNING means truncated at the step limit, which the env
    reports as TIMEOUT; SUCCESS, LEFT_AREA = EXIT, HIT_OBSTACLE = COLLISION), steps taken, trip time."""

    status: torch.Tensor
    steps: torch.Tensor
    dt: float
    positions: torch.Tensor | None = None

    @property
    def success(self) -> torch.Tensor:
        return self.status == SUCCESS

    @property
    def trip_time(self) -> torch.Tensor:
        """steps × Δt on success, +inf otherwise."""
        t = self.steps.to(torch.float64) * self.dt
        return torch.where(self.success, t, torch.full_like(t, float("inf")))


def _check_batch(start: torch.Tensor, target: torch.Tensor, t0: torch.Tensor) -> tuple[torch.Tensor, ...]:
    start = torch.as_tensor(start)
    if start.ndim != 2 or start.shape[-1] != 2:
        raise ValueError(f"start must be (B, 2), got {tuple(start.shape)}")
    b = start.shape[0]
    target = torch.as_tensor(target, dtype=start.dtype, device=start.device).expand(b, 2)
    t_dtype = start.dtype if start.is_floating_point() else torch.float64
    t0 = torch.as_tensor(t0, dtype=t_dtype, device=start.device).expand(b)
    return start, target, t0


def _status(success: torch.Tensor, collision: torch.Tensor, exited: torch.Tensor) -> torch.Tensor:
    """The int8 status code of each swimmer from `judge_step`'s flags (which exclude one another)."""
    code = torch.where(exited, LEFT_AREA, RUNNING)
    return torch.where(success, SUCCESS, torch.where(collision, HIT_OBSTACLE, code)).to(torch.int8)


def euler_rollout(
    policy: PolicyFn,
    velocity,
    start: torch.Tensor,
    target: torch.Tensor,
    t0: torch.Tensor | float,
    *,
    config: NavigationConfig = DEFAULT_TASK,
    dt: float | None = None,
    speed: float | None = None,
    max_steps: int | None = None,
    area: Area | None = None,
    obstacles: Sequence[Obstacle] | None = None,
    target_radius: float | None = None,
    record: bool = False,
) -> RolloutResult:
    """Roll B swimmers through the task's forward-Euler dynamics under `policy`, all in lockstep.

    The step, its judgement and the flow time are the env's own functions (`euler_step`, `judge_step`,
    `flow_time`) with the numbers of the task `config` (default: the letter's), its arrival rule included; `dt`,
    `speed`, `max_steps`, `area` and `target_radius` (the success radius) override them, for test problems outside
    the task. `obstacles` None is the task's cylinder, judged as the env judges it (‖X‖ < r); a sequence of
    obstacles replaces it (``()``: none). Everything runs in `start`'s dtype: float32 with a `FlowField` reproduces
    `SwimmerBatch` bit for bit (tests/test_planner_env_agreement.py); float64 is the precise path.

    Swimmers stop at their terminal step; the rest continue until all have stopped or `max_steps` is reached.
    """
    dt = config.dt if dt is None else dt
    speed = config.swim_speed if speed is None else speed
    max_steps = config.max_steps if max_steps is None else max_steps
    area = config.area if area is None else area
    target_radius = config.success_radius if target_radius is None else target_radius
    if dt <= 0 or max_steps < 1:
        raise ValueError("need dt > 0 and max_steps ≥ 1")
    fn, _ = as_velocity(velocity)
    x, target, t0 = _check_batch(start, target, t0)
    x = x.clone()
    b = x.shape[0]
    status = torch.full((b,), RUNNING, dtype=torch.int8, device=x.device)
    steps = torch.zeros(b, dtype=torch.long, device=x.device)
    traj = [x.clone()] if record else None
    for n in range(max_steps):
        active = status == RUNNING
        if not bool(active.any()):
            break
        t = flow_time(t0, torch.full_like(steps, n), dt)  # the running swimmers have taken n steps
        theta = policy(x, target, t).to(x.dtype)
        u, v = fn(x[:, 0], x[:, 1], t)
        moved = euler_step(x, theta, u.to(x.dtype), v.to(x.dtype), dt, speed)
        new = torch.where(active.unsqueeze(-1), moved, x)
        steps = steps + active.long()
        success, collision, exited, _ = judge_step(
            x, new, target, success_radius=target_radius, area=area, arrival=config.arrival,
            cylinder_radius=(config.cylinder_radius or None) if obstacles is None else None,
            blocked=None if obstacles is None else point_blocked(new[:, 0], new[:, 1], obstacles),
        )
        status = torch.where(active, _status(success, collision, exited), status)
        x = new
        if record:
            traj.append(x.clone())
    return RolloutResult(status, steps, dt, torch.stack(traj) if record else None)


def extract_path(
    plan,
    velocity,
    start: torch.Tensor,
    t0: torch.Tensor | float,
    *,
    dt: float = 0.02,
    max_time: float | None = None,
    area: Area | None = None,
    obstacles: Sequence[Obstacle] | None = None,
    arrive_within: float | None = None,
) -> dict[str, torch.Tensor]:
    """Continuous-time paths under the optimal heading of `plan` (a `TimeToReach`), Heun steps of `dt`.

    Returns {"path": (n + 1, B, 2), "time": (n + 1,) offsets from t0, "arrival": (B,) trip time (+inf if not
    reached; the crossing of the disk edge is interpolated within the step), "status": (B,) as in `euler_rollout`}.
    Area and obstacles default to the plan's grid edges and to no obstacle check. A point target (radius 0) is
    "reached" within `arrive_within` (default half a grid cell), and the last bit is added at swimming speed.
    """
    fn, _ = as_velocity(velocity)
    dev = plan.device
    tgt = torch.tensor(plan.target.center, dtype=torch.float64, device=dev)
    x, target, t0 = _check_batch(torch.as_tensor(start, dtype=torch.float64, device=dev), tgt, t0)
    b = x.shape[0]
    area = area if area is not None else plan.grid.area
    obstacles = obstacles if obstacles is not None else ()
    max_time = max_time if max_time is not None else plan.max_trip
    n_steps = int(round(max_time / dt))
    f = plan.speed
    radius = plan.target.radius
    if arrive_within is None:
        arrive_within = 0.5 * min(plan.grid.dx, plan.grid.dy) if radius == 0 else 0.0
    extra = max(arrive_within - radius, 0.0) / f  # time for the rest of the way at swimming speed
    radius = max(radius, arrive_within)

    def rhs(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        th = plan.heading(p[:, 0].to(plan.values.dtype), p[:, 1].to(plan.values.dtype), t).to(torch.float64)
        u, v = fn(p[:, 0], p[:, 1], t)
        return torch.stack([f * torch.cos(th) + u.to(torch.float64), f * torch.sin(th) + v.to(torch.float64)], -1)

    status = torch.full((b,), RUNNING, dtype=torch.int8, device=dev)
    arrival = torch.full((b,), float("inf"), dtype=torch.float64, device=dev)
    dist = torch.linalg.vector_norm(x - target, dim=-1)
    status[dist < radius] = SUCCESS
    arrival[dist < radius] = 0.0
    path = [x.clone()]
    for n in range(n_steps):
        active = status == RUNNING
        if not bool(active.any()):
            break
        t = t0 + n * dt
        k1 = rhs(x, t)
        k2 = rhs(x + dt * k1, t + dt)
        xn = torch.where(active.unsqueeze(-1), x + 0.5 * dt * (k1 + k2), x)
        success, collision, exited, dn = judge_step(
            x, xn, target, success_radius=radius, area=area, blocked=point_blocked(xn[:, 0], xn[:, 1], obstacles)
        )
        frac = ((dist - radius) / (dist - dn).clamp_min(1e-12)).clamp(0.0, 1.0)
        arrival = torch.where(active & success, (n + frac) * dt + extra, arrival)
        status = torch.where(active, _status(success, collision, exited), status)
        x, dist = xn, dn
        path.append(x.clone())
    times = torch.arange(len(path), dtype=torch.float64, device=dev) * dt
    return {"path": torch.stack(path), "time": times, "arrival": arrival, "status": status}
