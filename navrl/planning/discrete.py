"""Exact dynamic programming on the environment's own discrete dynamics, as a cross-check of the HJ yardstick.

For one target and one start time t0, backwards over the env's time grid t_n = t0 + n Δt:

    W_n(x) = Δt                                   if some heading lands within the target radius,
           = Δt + min_h W_{n+1}(x + Δt (V(x, t_n) + F h))   otherwise (landing outside the area or in an obstacle: ∞),

with W_N = ∞. W_n(x) is the least trip time (a whole number of steps × Δt) of the Euler dynamics from x at t_n, up to
heading quantisation (`n_headings`) and bilinear interpolation of W_{n+1} between nodes. The capture test is
exact: from the drifted point p = x + Δt V the landings form the circle of radius F Δt about p, which meets the
target disk iff | |target − p| − F Δt | < radius.

One backward pass also serves every later start on the same chain (start time t0 + m Δt with m steps less of
horizon), which is why `DiscreteValue` keeps all W_n. Cost: n_steps × nodes × n_headings bilinear reads — tens
of seconds per (target, t0) on two CPU cores at Δx = 1/16 — so this is a cross-check, not the per-episode yardstick.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from envs.navigation.config import NavigationConfig

from .geometry import Disk, Grid, Obstacle, obstacle_mask, point_blocked
from .interpolation import grid_cell
from .velocity import as_velocity

BIG_STEPS = 1.0e4


@dataclass
class DiscreteValue:
    """W_n on the grid for n = 0..N (W_N = ∞) along the time chain t_n = t0 + n Δt, with lookups and the policy."""

    grid: Grid
    target: Disk
    obstacles: tuple
    t0: float
    dt: float
    speed: float
    values: torch.Tensor  # (N + 1, ny, nx), BIG_STEPS where unreachable
    angles: torch.Tensor
    velocity: object
    info: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return self.values.shape[0] - 1

    def _interp(self, w: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return _bilinear(w, self.grid, self.blocked_nodes, x, y)

    @property
    def blocked_nodes(self) -> torch.Tensor:
        return self.info["blocked"]

    def backup(self, x: torch.Tensor, y: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(W_n, best heading) at points (*S) by one exact Bellman step on W_{n+1} (W_n itself is not interpolated)."""
        if not 0 <= n < self.n_steps:
            raise IndexError(f"step {n} outside [0, {self.n_steps})")
        t = torch.full_like(x, self.t0 + n * self.dt, dtype=torch.float64)
        u, v = _flow(self.velocity, x, y, t)
        return _bellman(self.values[n + 1], self.grid, self.blocked_nodes, self.target, self.obstacles, x, y, u, v,
                        self.dt, self.speed, self.angles)

    def value(self, x: torch.Tensor, y: torch.Tensor, n: int = 0) -> torch.Tensor:
        """Discrete optimal trip time from (x, y) at t0 + n Δt; +inf if not reachable within the remaining steps."""
        w, _ = self.backup(x, y, n)
        return torch.where(w > (self.n_steps - n) * self.dt + 1e-3, torch.full_like(w, float("inf")), w)

    def policy(self, position: torch.Tensor, target: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """The DP's greedy heading at the env step n = round((time − t0) / Δt) (for `euler_rollout`)."""
        n = torch.round((time - self.t0) / self.dt).long()
        if int(n.min()) < 0 or int(n.max()) >= self.n_steps:
            raise IndexError("time outside the solved chain")
        theta = torch.empty(position.shape[:-1], dtype=position.dtype, device=position.device)
        for m in torch.unique(n).tolist():
            sel = n == m
            _, h = self.backup(position[sel, 0].to(self.values.dtype), position[sel, 1].to(self.values.dtype), m)
            theta[sel] = h.to(theta.dtype)
        return theta


def _flow(velocity, x, y, t):
    u, v = velocity(x, y, t)
    return u.to(x.dtype), v.to(x.dtype)


def _bilinear(w: torch.Tensor, grid: Grid, blocked: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear W at points, leaving out blocked corners (inside the cylinder) and renormalising."""
    nx = grid.shape[1]
    base, wx, wy = grid_cell(grid, x, y)
    flat, bflat = w.reshape(-1), blocked.reshape(-1)
    acc = torch.zeros_like(x)
    tot = torch.zeros_like(x)
    for off, wt in ((0, (1 - wx) * (1 - wy)), (1, wx * (1 - wy)), (nx, (1 - wx) * wy), (nx + 1, wx * wy)):
        i = base + off
        wt = torch.where(bflat[i] | (flat[i] >= BIG_STEPS), torch.zeros_like(wt), wt)
        acc = acc + wt * flat[i]
        tot = tot + wt
    return torch.where(tot > 1e-9, acc / tot.clamp_min(1e-9), torch.full_like(acc, BIG_STEPS))


def _bellman(w_next, grid, blocked, target, obstacles, x, y, u, v, dt, speed, angles):
    """(W, argmin heading) of one backward step at points (*S) given W_{n+1} on the grid."""
    # the env's Euler step (envs.navigation.dynamics.euler_step) regrouped for a fan of headings: drift once per node
    px, py = x + dt * u, y + dt * v
    rx, ry = target.x - px, target.y - py
    capture = (torch.hypot(rx, ry) - speed * dt).abs() < target.radius
    lx = px.unsqueeze(-1) + dt * speed * torch.cos(angles)
    ly = py.unsqueeze(-1) + dt * speed * torch.sin(angles)
    val = _bilinear(w_next, grid, blocked, lx, ly)
    bad = ~grid.contains(lx, ly)
    if obstacles:
        bad |= point_blocked(lx, ly, obstacles)
    val = torch.where(bad, torch.full_like(val, BIG_STEPS), val)
    best, j = val.min(dim=-1)
    w = torch.where(capture, torch.full_like(best, dt), (dt + best).clamp(max=BIG_STEPS))
    heading = torch.where(capture, torch.atan2(ry, rx), angles[j])
    return w, heading


def solve_discrete(
    velocity,
    target: Disk,
    grid: Grid,
    obstacles: Sequence[Obstacle] = (),
    *,
    t0: float = 0.0,
    dt: float = NavigationConfig().dt,
    speed: float = NavigationConfig().swim_speed,
    n_steps: int = NavigationConfig().max_steps,
    n_headings: int = 64,
    chunk_nodes: int = 8192,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    progress: bool = True,
) -> DiscreteValue:
    """Backward DP over `n_steps` env steps from the chain start t0 (see the module docstring)."""
    if dt <= 0 or n_steps < 1 or n_headings < 4:
        raise ValueError("need dt > 0, n_steps ≥ 1 and n_headings ≥ 4")
    t_wall = time.perf_counter()
    fn, _ = as_velocity(velocity)
    device = torch.device(device if device is not None else getattr(velocity, "device", "cpu"))
    blocked = obstacle_mask(grid, obstacles, device)
    xx, yy = (a.reshape(-1) for a in grid.mesh(dtype, device))
    angles = torch.arange(n_headings, dtype=dtype, device=device) * (2 * math.pi / n_headings)
    values = torch.full((n_steps + 1, *grid.shape), BIG_STEPS, dtype=dtype, device=device)
    free = torch.nonzero(~blocked.reshape(-1)).reshape(-1)
    for n in tqdm(range(n_steps - 1, -1, -1), desc="discrete DP", disable=not progress, leave=False):
        t = torch.full_like(xx, t0 + n * dt, dtype=torch.float64)
        u, v = _flow(fn, xx, yy, t)
        out = values[n].reshape(-1)
        for s in range(0, free.numel(), chunk_nodes):  # bounded memory: chunk_nodes × n_headings landings
            i = free[s : s + chunk_nodes]
            w, _ = _bellman(values[n + 1], grid, blocked, target, obstacles, xx[i], yy[i], u[i], v[i], dt, speed,
                            angles)
            # no trip from step n can take longer than the remaining (N − n) Δt: larger values are blends with
            # unreached nodes, so unreached themselves
            out[i] = torch.where(w > (n_steps - n) * dt + 1e-3, torch.full_like(w, BIG_STEPS), w)
    info = {"blocked": blocked, "wall_s": time.perf_counter() - t_wall, "n_headings": n_headings}
    return DiscreteValue(grid, target, tuple(obstacles), float(t0), float(dt), float(speed), values, angles, fn, info)
