"""Batched space-time interpolation of stored planner fields: bilinear in space, linear (optionally periodic) in time.

One gather of the eight surrounding nodes per query point, with an optional leading "plan" axis so that swimmers
heading for different targets read different solves in the same call. Nodes whose value is not finite (unreachable,
blocked) can be dropped from the blend and the remaining weights renormalised, which keeps T finite right next to
the cylinder or the edge of the reachable set.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .geometry import Grid


@dataclass(frozen=True)
class TimeAxis:
    """Snapshot times t_k = t0 + k dt, k < n; periodic with period n·dt, or clamped at both ends."""

    t0: float
    dt: float
    n: int
    periodic: bool

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError("a time axis needs at least one snapshot")
        if self.n > 1 and self.dt <= 0:
            raise ValueError("snapshot spacing must be positive")

    @property
    def period(self) -> float | None:
        return self.n * self.dt if self.periodic else None

    def times(self) -> torch.Tensor:
        return self.t0 + torch.arange(self.n, dtype=torch.float64) * self.dt

    def bracket(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(k0, k1, w): t lies between snapshots k0 and k1 with weight w on k1."""
        if self.n == 1:
            z = torch.zeros(t.shape, dtype=torch.long, device=t.device)
            return z, z, torch.zeros_like(t)
        f = (t - self.t0) / self.dt
        if self.periodic:
            f = torch.remainder(f, float(self.n))
            k0 = f.floor()
            w = f - k0
            k0 = k0.long() % self.n
            return k0, (k0 + 1) % self.n, w
        f = f.clamp(0.0, self.n - 1.0)
        k0 = f.floor().clamp(max=self.n - 2)
        return k0.long(), k0.long() + 1, f - k0


def grid_cell(grid: Grid, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat index of the lower-left node of each point's cell and the fractional offsets (wx, wy) in it; points
    outside the grid are clamped to its edge cells."""
    ny, nx = grid.shape
    fx = ((x - grid.x_min) / grid.dx).clamp(0.0, nx - 1.0)
    fy = ((y - grid.y_min) / grid.dy).clamp(0.0, ny - 1.0)
    ix = fx.floor().clamp(max=nx - 2)
    iy = fy.floor().clamp(max=ny - 2)
    return iy.long() * nx + ix.long(), fx - ix, fy - iy


def corner_weights(
    grid: Grid, axis: TimeAxis, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices into a (n, ny, nx) block and weights of the 8 space-time corners, each (*S, 8).

    Points outside the grid take the edge values (the callers decide separately whether a point is allowed).
    """
    ny, nx = grid.shape
    base, wx, wy = grid_cell(grid, x, y)
    k0, k1, wt = axis.bracket(t)
    plane = ny * nx
    offs = torch.tensor([0, 1, nx, nx + 1], device=x.device)
    sp = base.unsqueeze(-1) + offs  # (*S, 4)
    idx = torch.cat([sp + (k0 * plane).unsqueeze(-1), sp + (k1 * plane).unsqueeze(-1)], dim=-1)
    ws = torch.stack([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], dim=-1)
    w = torch.cat([ws * (1 - wt).unsqueeze(-1), ws * wt.unsqueeze(-1)], dim=-1)
    return idx, w


def sample(
    fields: torch.Tensor,
    grid: Grid,
    axis: TimeAxis,
    x: torch.Tensor,
    y: torch.Tensor,
    t: torch.Tensor,
    plan: torch.Tensor | None = None,
    skip_nonfinite: bool = False,
    min_weight: float = 1e-9,
) -> torch.Tensor:
    """Interpolate `fields` (P, n, ny, nx, C) at points (*S); `plan` (*S) picks the leading index (default 0).

    With `skip_nonfinite`, corners whose channel-0 value is not finite are left out and the rest renormalised;
    a point with no finite corner gets +inf in every channel.
    """
    x, y, t = torch.broadcast_tensors(x, y, t)
    n_plan, n, ny, nx, n_c = fields.shape
    if n != axis.n or (ny, nx) != grid.shape:
        raise ValueError(f"fields {tuple(fields.shape)} do not match the grid {grid.shape} and {axis.n} snapshots")
    dtype = fields.dtype
    idx, w = corner_weights(grid, axis, x.to(dtype), y.to(dtype), t.to(torch.float64))
    w = w.to(dtype)
    if plan is not None:
        plan = torch.broadcast_to(plan, x.shape)
        if plan.numel() and (int(plan.min()) < 0 or int(plan.max()) >= n_plan):
            raise IndexError(f"plan index out of range [0, {n_plan})")
        idx = idx + (plan.long() * (n * ny * nx)).unsqueeze(-1)
    vals = fields.reshape(-1, n_c)[idx]  # (*S, 8, C)
    if not skip_nonfinite:
        return (vals * w.unsqueeze(-1)).sum(-2)
    ok = torch.isfinite(vals[..., 0])
    w = torch.where(ok, w, torch.zeros_like(w))
    tot = w.sum(-1, keepdim=True)
    vals = torch.where(ok.unsqueeze(-1), vals, torch.zeros_like(vals))
    out = (vals * w.unsqueeze(-1)).sum(-2) / tot.clamp_min(1e-12)
    return torch.where(tot >= min_weight, out, torch.full_like(out, float("inf")))
