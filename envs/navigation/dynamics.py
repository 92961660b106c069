"""The task's physics as plain tensor functions: the Euler step, the end-of-step judgement, flow time, disk draws
and the outcome codes.

`SwimmerBatch` (behind both envs) and the planner's rollout (`navrl.planning.rollout.euler_rollout`) call these same
functions, so the rules of the task exist once: a planner rollout in float32 reproduces the environment bit for bit
(tests/test_planner_env_agreement.py). Nothing here holds state or knows about batches that finish at different
times; the callers freeze finished swimmers themselves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum

import torch


class Outcome(IntEnum):
    """How a swimmer's episode stands after a step: one code set for the env and the planner.

    The env reports ``failure`` ∈ {NONE, EXIT, COLLISION, TIMEOUT} beside a separate success flag (NONE on success);
    the planner's rollouts report ``status`` ∈ {NONE (still running, or truncated at the step limit), SUCCESS, EXIT,
    COLLISION}. SUCCESS is 4, not 1, so that the env's failure codes 0–3, which stored summaries hold, keep their
    values.
    """

    NONE = 0
    EXIT = 1
    COLLISION = 2
    TIMEOUT = 3
    SUCCESS = 4


#: the codes as plain ints: torch takes them as scalars faster than enum members (SwimmerBatch.step is hot)
NONE, EXIT, COLLISION, TIMEOUT, SUCCESS = (int(o) for o in Outcome)
#: the env's failure codes by name (what summaries and `info["outcome"]` report)
FAILURE_NAMES = {NONE: "none", EXIT: "exit", COLLISION: "collision", TIMEOUT: "timeout"}


def sample_disk(
    k: int,
    center: Sequence[float],
    radius: float,
    generator: torch.Generator,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """k points uniform over the area of a disk, (k, 2) float32.

    With u₁, u₂ ~ U[0, 1): r = R √u₁ (the area within r grows as r², so √ makes the density uniform), φ = 2π u₂.
    The env draws its starts and targets with this, and the planner its episodes, from one generator stream each.
    """
    u = torch.rand(k, 2, generator=generator, device=device if device is not None else generator.device)
    r = radius * u[:, 0].sqrt()
    phi = 2 * math.pi * u[:, 1]
    return torch.stack([center[0] + r * phi.cos(), center[1] + r * phi.sin()], dim=-1)


def flow_time(t0: torch.Tensor, steps: torch.Tensor, dt: float) -> torch.Tensor:
    """Flow time t_n = t_0 + n Δt after n steps, in t0's dtype (the one formula both sides use, so times agree)."""
    return t0 + steps.to(t0.dtype) * dt


def euler_step(
    position: torch.Tensor, heading: torch.Tensor, u: torch.Tensor, v: torch.Tensor, dt: float, speed: float
) -> torch.Tensor:
    """One forward-Euler step of the task: X_{n+1} = X_n + Δt (U_swim [cos θ_n, sin θ_n] + U_flow(X_n, t_n)).

    position (*S, 2); heading θ, u and v (*S) — the flow sampled at X_n and t_n. Every swimmer moves; callers keep
    finished ones where they are.
    """
    vel = torch.stack([speed * heading.cos() + u, speed * heading.sin() + v], dim=-1)
    return position + dt * vel


def judge_step(
    previous: torch.Tensor,
    position: torch.Tensor,
    target: torch.Tensor,
    *,
    success_radius: float,
    area: Sequence[float],
    cylinder_radius: float | None = None,
    arrival: str = "step_end",
    blocked: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """How the step X_n → X_{n+1} (`previous` → `position`, each (*S, 2)) ends: (success, collision, exited, dist).

    success: arrival within `success_radius` of the target — judged at the step's end (``"step_end"``, the letter:
    ‖X_{n+1} − X_T‖ < r) or by the swept segment's closest approach (``"segment"``); collision (not success): inside
    the cylinder at the origin, ‖X_{n+1}‖ < `cylinder_radius`, or where `blocked` (other obstacles) is True; exited
    (neither): outside the closed area (x_min, x_max, y_min, y_max). dist = ‖X_{n+1} − X_T‖ for the reward. The
    flags are not masked: the caller ands them with its running swimmers.
    """
    dist = (position - target).norm(dim=-1)
    if arrival == "segment":  # closest approach of the swept segment X_n -> X_{n+1} to the target
        seg = position - previous
        rel = target - previous
        s = ((rel * seg).sum(-1) / seg.square().sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
        arrival_dist = (rel - s.unsqueeze(-1) * seg).norm(dim=-1)
    elif arrival == "step_end":
        arrival_dist = dist
    else:
        raise ValueError(f"unknown arrival rule {arrival!r}")
    x, y = position[..., 0], position[..., 1]
    x0, x1, y0, y1 = area
    success = arrival_dist < success_radius
    hit = torch.zeros_like(success) if cylinder_radius is None else x * x + y * y < cylinder_radius**2
    if blocked is not None:
        hit = hit | blocked
    collision = ~success & hit
    exited = ~success & ~collision & ((x < x0) | (x > x1) | (y < y0) | (y > y1))
    return success, collision, exited, dist
