"""Analytic flows: velocity fields given by a formula and evaluated exactly at every point, with no grid.

An `AnalyticFlow` samples like a `FlowField` (`sample(x, y, t) -> (*S, C)` over its `channels`, `channel_index`,
`shedding_period`, `bounds`, `check_covers`, `to`, `snapshot` for pictures), so `SwimmerBatch`, both envs, the
renderer and the figures take either.  Sensors that need ω or the velocity gradients get them from the formula's
own derivatives, not from finite differences.  It is also a planner velocity source: `flow(x, y, t) -> (u, v)`
with a `period`.

`DoubleGyre` is the unsteady double gyre of Shadden, Lekien & Marsden (Physica D 212, 2005), the published study's
second flow (see docs/flow.md, "The double gyre").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .field import GRADIENT_CHANNELS, FlowFieldError, channel_position, require_covers

#: what an analytic flow can give: the velocity, the vorticity and the four velocity gradients (no pressure)
ANALYTIC_CHANNELS = ("u", "v", "omega", *GRADIENT_CHANNELS)


class AnalyticFlow:
    """Base class: subclasses implement `evaluate(x, y, t) -> {channel: tensor}` for every `ANALYTIC_CHANNELS` name.

    `bounds` is the rectangle the formula describes (where `check_covers` accepts an area); `display_cells` sets the
    resolution of `snapshot`, `x_grid` and `y_grid`, which only pictures use.  Time-periodic with `period`.
    """

    def __init__(
        self,
        channels: Sequence[str],
        bounds: tuple[float, float, float, float],
        period: float,
        device: torch.device | str = "cpu",
        display_cells: int = 200,
        attrs: dict | None = None,
    ) -> None:
        unknown = [c for c in channels if c not in ANALYTIC_CHANNELS]
        if unknown:
            raise FlowFieldError(f"an analytic flow has no channels {unknown}; it has {ANALYTIC_CHANNELS}")
        if period <= 0:
            raise FlowFieldError(f"period must be positive, got {period}")
        self.channels = tuple(channels)
        self._bounds = tuple(float(b) for b in bounds)
        self._period = float(period)
        self._device = torch.device(device)
        self.display_cells = int(display_cells)
        self.attrs = {"shedding_period": self._period, **(attrs or {})}

    # ----------------------------------------------------------------- the formula
    def evaluate(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    # ----------------------------------------------------------------- FlowField's interface
    @property
    def period(self) -> float:
        return self._period

    @property
    def shedding_period(self) -> float:
        return self._period

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self._bounds  # type: ignore[return-value]

    @property
    def n_t(self) -> int:
        """Time samples per period a planner tabulates the velocity at (the formula itself has no time grid)."""
        return 64

    @property
    def shape(self) -> tuple[int, int]:
        x0, x1, y0, y1 = self._bounds
        nx = self.display_cells + 1
        return max(2, round(nx * (y1 - y0) / (x1 - x0))), nx

    @property
    def dx(self) -> float:
        return (self._bounds[1] - self._bounds[0]) / (self.shape[1] - 1)

    @property
    def dy(self) -> float:
        return (self._bounds[3] - self._bounds[2]) / (self.shape[0] - 1)

    def x_grid(self) -> torch.Tensor:
        return torch.linspace(self._bounds[0], self._bounds[1], self.shape[1], dtype=torch.float64)

    def y_grid(self) -> torch.Tensor:
        return torch.linspace(self._bounds[2], self._bounds[3], self.shape[0], dtype=torch.float64)

    def channel_index(self, name: str) -> int:
        return channel_position(self.channels, name)

    def check_covers(self, area: tuple[float, float, float, float]) -> None:
        """Raise if the formula's domain does not contain the rectangle (x_min, x_max, y_min, y_max)."""
        require_covers(self._bounds, area, f"{type(self).__name__} is defined on", tol=1e-9)

    def with_channels(self, channels: Sequence[str]) -> AnalyticFlow:
        """A copy that samples `channels` (the formula is the same)."""
        clone = object.__new__(type(self))
        clone.__dict__.update(self.__dict__)
        AnalyticFlow.__init__(clone, channels, self._bounds, self._period, self._device, self.display_cells,
                              self.attrs)
        return clone

    def to(self, device: torch.device | str) -> AnalyticFlow:
        """The same flow evaluated on another device (self if already there)."""
        if torch.device(device) == self._device:
            return self
        clone = object.__new__(type(self))
        clone.__dict__.update(self.__dict__)
        clone._device = torch.device(device)
        return clone

    def sample(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The loaded channels at the points (x, y, t), any common shape S → (*S, C), in the points' dtype (float32
        points are evaluated in float32, as the env's state is)."""
        x, y, t = torch.broadcast_tensors(x, y, t)
        values = self.evaluate(x, y, t)
        return torch.stack([values[c] for c in self.channels], dim=-1)

    def sample_dict(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> dict[str, torch.Tensor]:
        values = self.sample(x, y, t)
        return {c: values[..., k] for k, c in enumerate(self.channels)}

    def snapshot(self, channel: str, t: float) -> torch.Tensor:
        """One channel on the display grid at time t, (ny, nx) float32; for plots."""
        yy, xx = torch.meshgrid(self.y_grid(), self.x_grid(), indexing="ij")
        return self.evaluate(xx, yy, torch.full_like(xx, float(t)))[channel].to(torch.float32).to(self._device)

    def __call__(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """V(x, y, t) -> (u, v): a planner's velocity source."""
        x, y, t = torch.broadcast_tensors(x, y, t)
        values = self.evaluate(x, y, t)
        return values["u"], values["v"]

    def rms(self, channel: str, area: tuple[float, float, float, float] | None = None, n: int = 128,
            n_t: int = 32) -> float:
        """Root-mean-square of a channel over `area` (default: the domain) and one period, on an n × n × n_t
        lattice of cell centres: the scale sensor noise on that channel is given in."""
        x0, x1, y0, y1 = area if area is not None else self._bounds
        cx = x0 + (torch.arange(n, dtype=torch.float64) + 0.5) * (x1 - x0) / n
        cy = y0 + (torch.arange(n, dtype=torch.float64) + 0.5) * (y1 - y0) / n
        ct = (torch.arange(n_t, dtype=torch.float64) + 0.5) * self._period / n_t
        tt, yy, xx = torch.meshgrid(ct, cy, cx, indexing="ij")
        return float(self.evaluate(xx, yy, tt)[channel].square().mean().sqrt())

    def __repr__(self) -> str:
        return f"{type(self).__name__}(channels={self.channels}, bounds={self._bounds}, period={self._period:.4g})"


class DoubleGyre(AnalyticFlow):
    """The unsteady double gyre on x ∈ [0, 2L], y ∈ [0, L] (Shadden, Lekien & Marsden 2005).

    ψ(x, y, t) = A sin(π f) sin(π y/L) with f(x, t) = a(t) x²/L + b(t) x, a = ε sin ωt, b = 1 − 2ε sin ωt
    (lengths scaled by L so f runs over [0, 2] on the domain); u = −∂ψ/∂y, v = ∂ψ/∂x:

        u = −(π A / L) sin(π f) cos(π y/L),      v = (π A / L) cos(π f) sin(π y/L) ∂f/∂x,

    ω = ∂v/∂x − ∂u/∂y and the four gradients follow by differentiating these once more (below, exactly).  The walls
    y = 0, L and x = 0, 2L are streamlines (no normal flow).  The published study's values (docs/flow.md):
    A = 2 U_swim / 3, ε = 0.3, ω = 20π U_swim / (3 L), L = 1: `DoubleGyre.for_swimmer(U_swim)`.
    """

    def __init__(
        self,
        amplitude: float,
        epsilon: float,
        frequency: float,
        length: float = 1.0,
        channels: Sequence[str] = ("u", "v", "omega"),
        device: torch.device | str = "cpu",
        display_cells: int = 200,
    ) -> None:
        if length <= 0 or frequency <= 0:
            raise FlowFieldError("the gyre's length L and angular frequency ω must be positive")
        self.amplitude, self.epsilon, self.frequency, self.length = (float(amplitude), float(epsilon),
                                                                     float(frequency), float(length))
        attrs = {"flow": "double_gyre", "A": self.amplitude, "epsilon": self.epsilon, "omega": self.frequency,
                 "L": self.length}
        super().__init__(channels, (0.0, 2 * length, 0.0, length), 2 * math.pi / frequency, device, display_cells,
                         attrs)

    @classmethod
    def for_swimmer(cls, swim_speed: float, length: float = 1.0, **kwargs) -> DoubleGyre:
        """The published study's gyre for a swimmer of speed U_swim: A = 2 U_swim / 3, ε = 0.3, ω = 20π U_swim / (3L).

        The flow's peak speed π A / L·(…) is about π·2/3 ≈ 2.1 U_swim: the swimmer cannot beat the gyre head on."""
        return cls(2.0 * swim_speed / 3.0, 0.3, 20.0 * math.pi * swim_speed / (3.0 * length), length, **kwargs)

    def evaluate(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> dict[str, torch.Tensor]:
        A, eps, om, L = self.amplitude, self.epsilon, self.frequency, self.length
        s = torch.sin(om * t)
        a, b = eps * s, 1.0 - 2.0 * eps * s
        xs, ys = x / L, y / L
        f = a * xs * xs + b * xs
        g = 2.0 * a * xs + b  # ∂f/∂(x/L); ∂f/∂x = g / L
        pf, py = math.pi * f, math.pi * ys
        sf, cf, sy, cy = torch.sin(pf), torch.cos(pf), torch.sin(py), torch.cos(py)
        k = math.pi * A / L
        u = -k * sf * cy
        v = k * cf * sy * g
        dudx = -(k * math.pi / L) * cf * g * cy
        dudy = (k * math.pi / L) * sf * sy
        dvdx = (k / L) * sy * (2.0 * a * cf - math.pi * sf * g * g)
        dvdy = (k * math.pi / L) * cf * cy * g
        return {"u": u, "v": v, "omega": dvdx - dudy, "dudx": dudx, "dudy": dudy, "dvdx": dvdx, "dvdy": dvdy}
