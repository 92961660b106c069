"""The oracle: the optimal feedback heading of solved time-to-reach fields, for batches of swimmers.

A swimmer at X at time t heading for target k steers along −∇T_k(X, t) / |∇T_k| (mode "gradient", the textbook
feedback law of the HJ solution). Because the environment moves in Euler steps of Δt = 0.3 (0.24 D of swimming,
up to ~0.5 D of drift) past a target only 1/6 D across, two refinements that use the same full flow knowledge make
the oracle a fair yardstick on the discrete dynamics:

* capture: if one Euler step can land inside the target disk, take the heading that lands closest to its centre
  (the first case of the spec's discrete dynamic programme) — otherwise a continuous-time heading often steps
  over the disk and circles back;
* mode "lookahead": choose, among `n_headings` headings, the one whose Euler landing point has the least
  T(X_{n+1}, t + Δt) — one Bellman step of the discrete problem with the continuous T as the value function, which
  also accounts for the flow's variation over the step and for landings inside the cylinder or outside the area;
  next to the target the value is counted in whole steps (Δt if the following step can land in the disk, at
  least 2 Δt otherwise), a two-step endgame that stops the swimmer from hovering beside the disk; `depth=2`
  searches two Euler steps (n_headings × n_headings_2 heading pairs) before reading T.

Swimmers may head for different targets in one batch; each reads the solve whose target centre matches its own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule

from envs.navigation.config import NavigationConfig

from .geometry import point_blocked
from .interpolation import sample
from .time_to_reach import TimeToReach
from .velocity import as_velocity

MODES = ("gradient", "lookahead")


class OracleHeading(torch.nn.Module):
    """Heading θ (radians) of the time-optimal feedback for swimmers bound for any of the solved targets.

    plans: one `TimeToReach` per target, all on the same grid and time axis. velocity: the flow (FlowField or
    callable) — needed for capture and for "lookahead"; None restricts the oracle to the plain gradient heading.
    capture_dt: the environment's step for the capture rule (None turns it off). dt: the Euler step of the
    lookahead. depth: 1 or 2 Euler steps searched by "lookahead". match_tol: how far a swimmer's target may lie
    from a plan's target centre.
    """

    def __init__(
        self,
        plans: Sequence[TimeToReach],
        velocity=None,
        *,
        mode: str = "lookahead",
        capture_dt: float | None = NavigationConfig().dt,
        dt: float = NavigationConfig().dt,
        n_headings: int = 64,
        depth: int = 1,
        n_headings_2: int = 32,
        match_tol: float = 1e-4,
    ) -> None:
        super().__init__()
        plans = list(plans)
        if not plans:
            raise ValueError("the oracle needs at least one solved target")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if depth not in (1, 2):
            raise ValueError(f"lookahead depth must be 1 or 2, got {depth}")
        p0 = plans[0]
        for p in plans[1:]:
            if p.grid != p0.grid or p.axis != p0.axis or p.speed != p0.speed:
                raise ValueError("all plans must share one grid, time axis and swimmer speed")
        if velocity is None and (mode == "lookahead" or capture_dt is not None):
            raise ValueError("capture and lookahead need the flow: pass velocity (e.g. the FlowField)")
        self.grid, self.axis, self.speed = p0.grid, p0.axis, p0.speed
        self.mode, self.capture_dt, self.dt = mode, capture_dt, dt
        self.n_headings, self.match_tol, self.depth = n_headings, match_tol, depth
        self.radii = [p.target.radius for p in plans]
        self.obstacles = tuple(p0.obstacles)
        self.velocity = as_velocity(velocity)[0] if velocity is not None else None
        chan = slice(0, 1) if mode == "lookahead" else slice(1, 3)
        self.register_buffer("fields", torch.stack([p.fields()[..., chan] for p in plans]))
        self.register_buffer("targets", torch.tensor([p.target.center for p in plans], dtype=self.fields.dtype,
                                                     device=self.fields.device))
        self.register_buffer("radius", torch.tensor(self.radii, dtype=self.fields.dtype, device=self.fields.device))
        angles = torch.arange(n_headings, dtype=self.fields.dtype, device=self.fields.device)
        self.register_buffer("angles", angles * (2 * math.pi / n_headings))
        a2 = torch.arange(n_headings_2, dtype=self.fields.dtype, device=self.fields.device)
        self.register_buffer("angles2", a2 * (2 * math.pi / n_headings_2))

    # ------------------------------------------------------------------ helpers
    def plan_index(self, target: torch.Tensor) -> torch.Tensor:
        """Index of the plan whose target centre each swimmer's target matches; raises if one matches none."""
        d = torch.linalg.vector_norm(target.unsqueeze(-2) - self.targets.to(target.dtype), dim=-1)
        dmin, k = d.min(dim=-1)
        if dmin.numel() and float(dmin.max()) > self.match_tol:
            bad = target.reshape(-1, 2)[int(dmin.reshape(-1).argmax())].tolist()
            raise ValueError(f"target {bad} matches none of the solved targets {self.targets.tolist()}")
        return k

    def _flow(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u, v = self.velocity(x, y, t)
        return u.to(x.dtype), v.to(x.dtype)

    def heading(self, position: torch.Tensor, target: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """θ (*S) for position (*S, 2), target (*S, 2), absolute flow time (*S) or (*S, 1)."""
        dtype = self.fields.dtype
        position = position.to(dtype)
        target = torch.broadcast_to(target.to(dtype), position.shape)
        time = torch.as_tensor(time, device=position.device)
        if time.ndim == position.ndim and time.shape[-1] == 1:
            time = time.squeeze(-1)
        time = torch.broadcast_to(time, position.shape[:-1]).to(torch.float64)
        k = self.plan_index(target)
        x, y = position[..., 0], position[..., 1]
        naive = torch.atan2(target[..., 1] - y, target[..., 0] - x)
        if self.mode == "gradient":
            g = sample(self.fields, self.grid, self.axis, x, y, time, plan=k)
            ok = torch.hypot(g[..., 0], g[..., 1]) > 1e-6
            theta = torch.where(ok, torch.atan2(-g[..., 1], -g[..., 0]), naive)
            if self.capture_dt is None:
                return theta
            u, v = self._flow(x, y, time)
        else:
            u, v = self._flow(x, y, time)
            theta = self._lookahead(x, y, u, v, time, k, naive)
        if self.capture_dt is not None:
            px, py = x + self.capture_dt * u - target[..., 0], y + self.capture_dt * v - target[..., 1]
            miss = (torch.hypot(px, py) - self.speed * self.capture_dt).abs()
            theta = torch.where(miss < self.radius[k], torch.atan2(-py, -px), theta)
        return theta

    def _landing_values(self, lx, ly, tn, kk) -> torch.Tensor:
        """Whole-step value of landing at (lx, ly) at time tn: Δt if the next step can land in the target disk, else
        max(T, 2 Δt) — the continuous T (which may be < Δt next to the disk) would let the swimmer hover beside
        the disk, too close to land on it; +inf outside the area or inside an obstacle."""
        dt, f = self.dt, self.speed
        val = sample(self.fields, self.grid, self.axis, lx, ly, tn, plan=kk, skip_nonfinite=True, min_weight=0.5)
        val = val[..., 0]
        lu, lv = self._flow(lx, ly, tn)
        miss = (torch.hypot(self.targets[kk, 0] - lx - dt * lu, self.targets[kk, 1] - ly - dt * lv) - f * dt).abs()
        val = torch.where(miss < self.radius[kk], torch.full_like(val, dt), val.clamp_min(2 * dt))
        bad = ~self.grid.contains(lx, ly)
        if self.obstacles:
            bad |= point_blocked(lx, ly, self.obstacles)
        return torch.where(bad, torch.full_like(val, float("inf")), val), lu, lv, miss < self.radius[kk], bad

    def _lookahead(self, x, y, u, v, time, k, naive) -> torch.Tensor:
        dt, f = self.dt, self.speed
        # the env's Euler step (envs.navigation.dynamics.euler_step) regrouped for a fan of headings: drift once
        lx = (x + dt * u).unsqueeze(-1) + dt * f * torch.cos(self.angles)
        ly = (y + dt * v).unsqueeze(-1) + dt * f * torch.sin(self.angles)
        tn = (time + dt).unsqueeze(-1).expand(lx.shape)
        kk = k.unsqueeze(-1).expand(lx.shape)
        val, lu, lv, cap, bad = self._landing_values(lx, ly, tn, kk)
        if self.depth == 2:  # one more exact Euler step from every landing point before reading T
            a2 = self.angles2
            mx = (lx + dt * lu).unsqueeze(-1) + dt * f * torch.cos(a2)
            my = (ly + dt * lv).unsqueeze(-1) + dt * f * torch.sin(a2)
            val2, _, _, _, _ = self._landing_values(mx, my, (tn + dt).unsqueeze(-1).expand(mx.shape),
                                                    kk.unsqueeze(-1).expand(mx.shape))
            deeper = dt + val2.min(dim=-1).values
            val = torch.where(cap | bad, val, deeper)
        best, j = val.min(dim=-1)
        return torch.where(torch.isfinite(best), self.angles[j], naive)

    def forward(self, position: torch.Tensor, target: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """The TensorDict-facing call: action (*S, 1) = heading θ."""
        return self.heading(position, target, time).unsqueeze(-1)

    def policy_fn(self):
        """policy(position, target, time) -> θ, the signature `rollout.euler_rollout` takes."""
        return self.heading


def oracle_policy(
    plans: Sequence[TimeToReach],
    velocity=None,
    *,
    in_keys: Sequence[str] = ("position", "target", "time"),
    out_key: str = "action",
    **kwargs,
) -> TensorDictModule:
    """The oracle as a TensorDict policy: reads position [..., 2], target [..., 2], time [..., 1]; writes action
    [..., 1] = heading θ. Keyword arguments go to `OracleHeading` (mode, capture_dt, dt, n_headings, match_tol).
    """
    return TensorDictModule(OracleHeading(plans, velocity, **kwargs), in_keys=list(in_keys), out_keys=[out_key])
