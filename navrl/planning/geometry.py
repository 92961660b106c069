"""Planning geometry: the uniform node grid the solvers work on, disks (targets, cylinder), obstacle masks.

Nodes sit on both edges of the area, so a grid built from the navigation area and the flow dataset's spacing
coincides with the dataset's own nodes and the solver sees exactly the velocities the environment samples there.
Nothing here knows the navigation task's numbers: `wake` builds the task's grid and disks from its
`NavigationConfig`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

Area = tuple[float, float, float, float]
"""(x_min, x_max, y_min, y_max) in D."""

MaskFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""mask(x, y) -> bool tensor of the same shape, True where the point is blocked."""


@dataclass(frozen=True)
class Grid:
    """A uniform node grid over a rectangle, nodes on both edges; arrays are indexed [iy, ix]."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise ValueError(f"empty grid area x ∈ [{self.x_min}, {self.x_max}], y ∈ [{self.y_min}, {self.y_max}]")
        if self.nx < 3 or self.ny < 3:
            raise ValueError(f"a grid needs at least 3 x 3 nodes, got {self.nx} x {self.ny}")

    @classmethod
    def from_spacing(cls, area: Area, spacing: float) -> Grid:
        """The grid over `area` whose spacing is `spacing` (rounded so that nodes land on both edges)."""
        if spacing <= 0:
            raise ValueError(f"grid spacing must be positive, got {spacing}")
        x0, x1, y0, y1 = area
        nx = int(round((x1 - x0) / spacing)) + 1
        ny = int(round((y1 - y0) / spacing)) + 1
        return cls(float(x0), float(x1), float(y0), float(y1), nx, ny)

    @property
    def area(self) -> Area:
        return self.x_min, self.x_max, self.y_min, self.y_max

    @property
    def dx(self) -> float:
        return (self.x_max - self.x_min) / (self.nx - 1)

    @property
    def dy(self) -> float:
        return (self.y_max - self.y_min) / (self.ny - 1)

    @property
    def shape(self) -> tuple[int, int]:
        return self.ny, self.nx

    def axes(self, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
        x = torch.linspace(self.x_min, self.x_max, self.nx, dtype=torch.float64).to(device=device, dtype=dtype)
        y = torch.linspace(self.y_min, self.y_max, self.ny, dtype=torch.float64).to(device=device, dtype=dtype)
        return x, y

    def mesh(self, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
        """Node coordinates (X, Y), each (ny, nx)."""
        x, y = self.axes(dtype, device)
        yy, xx = torch.meshgrid(y, x, indexing="ij")
        return xx, yy

    def contains(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """True inside the closed rectangle (leaving it is a failure in the environment)."""
        return (x >= self.x_min) & (x <= self.x_max) & (y >= self.y_min) & (y <= self.y_max)


@dataclass(frozen=True)
class Disk:
    """A disk: a target (radius ≥ 0; 0 is a point target) or a circular obstacle."""

    x: float
    y: float
    radius: float

    def __post_init__(self) -> None:
        if self.radius < 0:
            raise ValueError(f"disk radius must be non-negative, got {self.radius}")

    @property
    def center(self) -> tuple[float, float]:
        return self.x, self.y

    def distance(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Distance of (x, y) from the centre."""
        return torch.hypot(x - self.x, y - self.y)

    def contains(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Strictly inside, as the environment tests both success (‖X − target‖ < r) and collision (‖X‖ < 0.5)."""
        return self.distance(x, y) < self.radius


Obstacle = Disk | MaskFn


def obstacle_mask(grid: Grid, obstacles: Sequence[Obstacle], device: torch.device | str = "cpu") -> torch.Tensor:
    """Bool (ny, nx) mask of blocked nodes (inside any obstacle)."""
    xx, yy = grid.mesh(torch.float64, device)
    mask = torch.zeros(grid.shape, dtype=torch.bool, device=device)
    for ob in obstacles:
        m = ob.contains(xx, yy) if isinstance(ob, Disk) else ob(xx, yy)
        if not isinstance(m, torch.Tensor) or m.shape != mask.shape:
            raise ValueError(f"obstacle {ob!r} must return a bool mask of shape {tuple(mask.shape)}")
        mask |= m.to(device=device, dtype=torch.bool)
    return mask


def point_blocked(x: torch.Tensor, y: torch.Tensor, obstacles: Sequence[Obstacle]) -> torch.Tensor:
    """True where (x, y) lies inside any obstacle; for rollouts and landing checks."""
    out = torch.zeros(x.shape, dtype=torch.bool, device=x.device)
    for ob in obstacles:
        out |= ob.contains(x, y) if isinstance(ob, Disk) else ob(x, y).to(torch.bool)
    return out
