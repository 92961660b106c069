"""A compact D2Q9 lattice-Boltzmann solver for 2-D flow past a circular cylinder, in PyTorch.

Choices, and why:
- Regularised BGK collision: at Re = 400 with lattice speed 0.05 and 32 cells per D, τ ≈ 0.512, where plain BGK is at
  the edge of stability; projecting the non-equilibrium part on its second-order Hermite moment removes the ghost
  modes that blow up and costs a few more flops per node.
- Interpolated (Bouzidi linear) bounce-back on the cylinder: a staircase wall biases C_d by 5–10 % at this resolution.
- Free-slip side walls (specular reflection), an equilibrium inlet at U∞, and an absorbing sponge before the outlet
  that relaxes populations towards the free stream: without it the vortex street reflects off the outlet and the
  shedding turns irregular.
- Everything is whole-array torch ops, so the same code runs on CPU or CUDA; `compile=True` fuses the collision into
  one kernel with `torch.compile` (the step is memory-bound, so fusion is the main lever).

Units: the solver works in lattice units internally; `fields()` returns flow-normalised quantities (lengths in D,
velocities in U∞, vorticity in U∞/D, pressure in ρ∞U∞² relative to the free stream) and `time` is in D/U∞.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from .lattice import CS2, CX, CY, DOWN_MIRROR, EAST, OPPOSITE, UP, WEST, W, equilibrium, lattice_vectors


@dataclass(frozen=True)
class CylinderConfig:
    """Geometry and physics of one simulation. Lengths in cylinder diameters D; the cylinder sits at (0, 0)."""

    re: float = 400.0
    diameter_cells: int = 32
    u_lattice: float = 0.05
    x_min: float = -8.0
    x_max: float = 22.0
    half_height: float = 8.0
    sponge_length: float = 5.0
    inlet_sponge_length: float = 2.0
    sponge_strength: float = 0.05
    omega_bulk: float = 1.0
    kick: float = 0.2

    def __post_init__(self) -> None:
        if self.re <= 0:
            raise ValueError(f"re must be positive, got {self.re}")
        if self.diameter_cells < 4:
            raise ValueError(f"diameter_cells must be >= 4, got {self.diameter_cells}")
        if not 0 < self.u_lattice <= 0.1:
            raise ValueError(
                f"u_lattice must be in (0, 0.1] to keep compressibility errors small, got {self.u_lattice}"
            )
        if not (self.x_min < -1.0 and self.x_max > self.sponge_length + 1.0):
            raise ValueError("the domain must extend at least 1 D upstream and beyond the sponge downstream")
        if self.half_height <= 1.0:
            raise ValueError(f"half_height must exceed 1 D, got {self.half_height}")
        for name in ("x_min", "x_max", "half_height"):
            cells = getattr(self, name) * self.diameter_cells
            if abs(cells - round(cells)) > 1e-9:
                raise ValueError(f"{name} * diameter_cells must be an integer so the cylinder centre is a node")

    @property
    def nu_lattice(self) -> float:
        return self.u_lattice * self.diameter_cells / self.re

    @property
    def tau(self) -> float:
        return self.nu_lattice / CS2 + 0.5

    @property
    def nx(self) -> int:
        return round((self.x_max - self.x_min) * self.diameter_cells) + 1

    @property
    def ny(self) -> int:
        return round(2 * self.half_height * self.diameter_cells) + 1

    @property
    def dx(self) -> float:
        """Node spacing in D."""
        return 1.0 / self.diameter_cells

    @property
    def dt(self) -> float:
        """Time per lattice step in D/U∞."""
        return self.u_lattice / self.diameter_cells

    @property
    def blockage(self) -> float:
        """D over the channel height between the free-slip walls (half a cell beyond the outer rows)."""
        return 1.0 / (2 * self.half_height + self.dx)

    def x_nodes(self) -> torch.Tensor:
        return self.x_min + torch.arange(self.nx, dtype=torch.float64) * self.dx

    def y_nodes(self) -> torch.Tensor:
        return -self.half_height + torch.arange(self.ny, dtype=torch.float64) * self.dx


def cylinder_links(cfg: CylinderConfig) -> tuple[torch.Tensor, list[dict]]:
    """Solid mask and the cylinder's boundary links, grouped by direction, computed once in float64.

    Each group holds, for the fluid nodes x_f whose neighbour x_f + c_i is solid: flat indices of x_f, x_f − c_i and
    x_f + c_i, and the Bouzidi weights from the wall fraction q along the link.
    """
    ny, nx = cfg.ny, cfg.nx
    x = cfg.x_nodes().view(1, nx)
    y = cfg.y_nodes().view(ny, 1)
    radius = 0.5
    # nodes exactly on the circle count as solid, so every wall fraction q lies in (0, 1]
    solid = (x * x + y * y) <= radius * radius * (1 + 1e-12)
    h = cfg.dx
    groups = []
    for i in range(1, 9):
        cx, cy = CX[i], CY[i]
        nb_solid = torch.roll(solid, shifts=(-cy, -cx), dims=(0, 1))
        iy, ix = torch.nonzero(nb_solid & ~solid, as_tuple=True)
        px, py = x[0, ix], y[iy, 0]
        dxw, dyw = cx * h, cy * h
        a = dxw * dxw + dyw * dyw
        b = 2 * (px * dxw + py * dyw)
        c = px * px + py * py - radius * radius
        # smallest root of |p + q·d| = R; the discriminant is ≥ 0 in exact arithmetic (the link crosses the wall)
        # but can round below zero when the solid end lies exactly on the circle and the link is tangent
        q = (-b - torch.sqrt((b * b - 4 * a * c).clamp_min(0.0))) / (2 * a)
        if not torch.isfinite(q).all() or (q <= 0).any() or (q > 1 + 1e-9).any():
            raise RuntimeError("cylinder wall fraction outside (0, 1]: grid too coarse for this geometry")
        if solid[iy - cy, ix - cx].any():
            raise RuntimeError("cylinder is too thin on this grid for interpolated bounce-back")
        small = q < 0.5
        zero = torch.zeros_like(q)
        groups.append(
            {
                "i": i,
                "io": OPPOSITE[i],
                "node": iy * nx + ix,
                "behind": (iy - cy) * nx + (ix - cx),
                "solid": (iy + cy) * nx + (ix + cx),
                "w_a": torch.where(small, 2 * q, 1 / (2 * q)),
                "w_b": torch.where(small, 1 - 2 * q, zero),
                "w_c": torch.where(small, zero, (2 * q - 1) / (2 * q)),
            }
        )
    return solid, groups


def _pull(padded: list[torch.Tensor], i: int, dy: int, dx: int, ny: int, nx: int) -> torch.Tensor:
    """Population i read from the neighbour at (−dy, −dx), through a one-cell zero frame (plain slices vectorise)."""
    return padded[i][1 - dy : 1 - dy + ny, 1 - dx : 1 - dx + nx]


def lbm_step(
    g: tuple[torch.Tensor, ...],
    omega: float,
    omega_bulk: float,
    u_in: float,
    sponge: torch.Tensor,
    fluid: torch.Tensor,
) -> tuple[torch.Tensor, ...]:
    """One stream–collide update of the post-collision populations g (nine (ny, nx) tensors).

    Pull streaming, then the boundary conditions as element-wise selections (so that everything fuses into one
    kernel that reads and writes each population once), then the regularised collision and the sponge:
    - free-slip walls: a population that would be pulled from beyond the top or bottom row is the mirror image of
      the population that left that row (specular reflection), read from the same row;
    - inlet (first column) and outlet (last column): incoming populations are the free-stream equilibrium;
    - cylinder: the populations pulled out of solid nodes were written there by `apply_cylinder_links`.
    """
    ny, nx = g[0].shape
    iy = torch.arange(ny, device=g[0].device).view(ny, 1)
    ix = torch.arange(nx, device=g[0].device).view(1, nx)
    top, bottom, inlet, outlet = iy == ny - 1, iy == 0, ix == 0, ix == nx - 1
    padded = [torch.nn.functional.pad(gi, (1, 1, 1, 1)) for gi in g]
    f = [_pull(padded, i, CY[i], CX[i], ny, nx) for i in range(9)]
    for up, down in zip(UP, DOWN_MIRROR, strict=True):
        cx = CX[up]
        f[down] = torch.where(top, _pull(padded, up, 0, cx, ny, nx), f[down])
        f[up] = torch.where(bottom, _pull(padded, down, 0, cx, ny, nx), f[up])
    feq_in = [W[i] * (1.0 + 3.0 * CX[i] * u_in + 4.5 * (CX[i] * u_in) ** 2 - 1.5 * u_in * u_in) for i in range(9)]
    for i in EAST:
        f[i] = torch.where(inlet, feq_in[i], f[i])
    for i in WEST:
        f[i] = torch.where(outlet, feq_in[i], f[i])

    rho = f[0] + f[1] + f[2] + f[3] + f[4] + f[5] + f[6] + f[7] + f[8]
    ux = (f[1] + f[5] + f[8] - f[3] - f[6] - f[7]) / rho
    uy = (f[2] + f[5] + f[6] - f[4] - f[7] - f[8]) / rho
    usq = 1.5 * (ux * ux + uy * uy)
    feq = []
    for i in range(9):
        cu = CX[i] * ux + CY[i] * uy
        feq.append(W[i] * rho * (1.0 + 3.0 * cu + 4.5 * cu * cu - usq))
    ne = [f[i] - feq[i] for i in range(9)]
    pxx = ne[1] + ne[3] + ne[5] + ne[6] + ne[7] + ne[8]
    pyy = ne[2] + ne[4] + ne[5] + ne[6] + ne[7] + ne[8]
    pxy = ne[5] - ne[6] + ne[7] - ne[8]
    # relax the deviatoric stress at the shear rate and its trace (bulk part) at omega_bulk: a large bulk
    # viscosity damps the acoustic waves of the start-up without touching the near-incompressible flow
    half_trace = 0.5 * (pxx + pyy)
    dxx = (1.0 - omega) * (pxx - half_trace) + (1.0 - omega_bulk) * half_trace
    dyy = (1.0 - omega) * (pyy - half_trace) + (1.0 - omega_bulk) * half_trace
    dxy = (1.0 - omega) * pxy
    out = []
    for i in range(9):
        hxx, hyy, hxy = CX[i] * CX[i] - CS2, CY[i] * CY[i] - CS2, 2.0 * CX[i] * CY[i]
        post = feq[i] + 4.5 * W[i] * (hxx * dxx + hyy * dyy + hxy * dxy)
        post = post + sponge * (feq_in[i] - post)
        out.append(torch.where(fluid, post, W[i]))
    return tuple(out)


def apply_cylinder_links(g: tuple[torch.Tensor, ...], links: list[dict]) -> torch.Tensor:
    """Interpolated bounce-back: write into each solid node the population it will stream into its fluid neighbour.

    For the link from fluid node x_f along c_i into the wall at fraction q (Bouzidi, linear), the value that must
    arrive at x_f along −c_i is  2q·g_i(x_f) + (1−2q)·g_i(x_f−c_i)  (q < ½)  or  g_i(x_f)/2q + (2q−1)/2q·g_ī(x_f)
    (q ≥ ½). Writing it into the solid node x_f + c_i lets the next pull stream deliver it. Returns the force on
    the cylinder (momentum exchange), in lattice units.
    """
    force = None
    for d in links:
        i, io = d["i"], d["io"]
        gi, gio = g[i].view(-1), g[io].view(-1)
        a, b, c = gi[d["node"]], gi[d["behind"]], gio[d["node"]]
        new = d["w_a"] * a + d["w_b"] * b + d["w_c"] * c
        gio.index_copy_(0, d["solid"], new)
        push = (a + new).sum()
        term = torch.stack([CX[i] * push, CY[i] * push])
        force = term if force is None else force + term
    return force


class CylinderFlowSolver:
    """Owns the lattice state of one simulation and advances it; records drag and lift at every step.

    The state is the nine post-collision populations, each a (ny, nx) tensor, with the cylinder's bounce-back values
    already written into the solid nodes next to the wall.
    """

    def __init__(
        self,
        config: CylinderConfig,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        compile: bool = False,
    ) -> None:
        self.config = config
        self.device = torch.device(device)
        self.dtype = dtype
        cfg = config
        self.omega = 1.0 / cfg.tau
        self.omega_bulk = cfg.omega_bulk
        solid, groups = cylinder_links(cfg)
        self.solid = solid.to(self.device)
        self.fluid = ~self.solid
        self.links = [
            {
                k: (v.to(self.device, dtype) if k.startswith("w_") else v.to(self.device)) if torch.is_tensor(v) else v
                for k, v in grp.items()
            }
            for grp in groups
        ]
        self.n_links = sum(int(grp["node"].numel()) for grp in groups)
        x = cfg.x_nodes().to(self.device)
        outlet = ((x - (cfg.x_max - cfg.sponge_length)) / cfg.sponge_length).clamp(0.0, 1.0)
        inlet = (((cfg.x_min + cfg.inlet_sponge_length) - x) / cfg.inlet_sponge_length).clamp(0.0, 1.0)
        self.sponge = (cfg.sponge_strength * (outlet**2 + inlet**2)).to(dtype).view(1, cfg.nx)
        self.steps = 0
        self.g = self._initial_state()
        self._step_fn = torch.compile(self._step, dynamic=False) if compile else self._step

    def _initial_state(self) -> tuple[torch.Tensor, ...]:
        """Potential flow around the cylinder, with its Bernoulli pressure, plus a small asymmetric kick.

        Starting from the potential solution instead of a uniform stream avoids the strong acoustic pulse of an
        impulsive start, which otherwise rings between the walls for tens of D/U∞ and shows up in the lift; the
        kick (a transverse velocity blob off the axis behind the cylinder) breaks the symmetry so that shedding
        starts early instead of by round-off.
        """
        cfg = self.config
        x = cfg.x_nodes().to(self.device, torch.float64).view(1, -1)
        y = cfg.y_nodes().to(self.device, torch.float64).view(-1, 1)
        r2 = (x * x + y * y).clamp_min(0.25)
        a2 = 0.25  # R² for R = 1/2
        ux = 1.0 - a2 * (x * x - y * y) / (r2 * r2)
        uy = -2.0 * a2 * x * y / (r2 * r2)
        uy = uy + cfg.kick * torch.exp(-((x - 1.5) ** 2 + (y - 0.25) ** 2))
        rho = 1.0 + 3.0 * 0.5 * cfg.u_lattice**2 * (1.0 - ux * ux - uy * uy)
        zero = torch.zeros_like(ux)
        ux = torch.where(self.solid, zero, ux * cfg.u_lattice).to(self.dtype)
        uy = torch.where(self.solid, zero, uy * cfg.u_lattice).to(self.dtype)
        rho = torch.where(self.solid, torch.ones_like(rho), rho).to(self.dtype)
        cx, cy, w = lattice_vectors(self.device, self.dtype)
        g = tuple(p.contiguous() for p in equilibrium(rho, ux, uy, cx, cy, w).unbind(0))
        apply_cylinder_links(g, self.links)
        return g

    def _step(self, g: tuple[torch.Tensor, ...]) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        new = lbm_step(g, self.omega, self.omega_bulk, self.config.u_lattice, self.sponge, self.fluid)
        force = apply_cylinder_links(new, self.links)
        return new, force

    @property
    def time(self) -> float:
        """Simulated time in D/U∞."""
        return self.steps * self.config.dt

    def state_dict(self) -> dict:
        return {"config": asdict(self.config), "g": torch.stack(self.g).cpu(), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        if state["config"] != asdict(self.config):
            raise ValueError("the checkpoint was written for a different CylinderConfig")
        self.g = tuple(p.contiguous() for p in state["g"].to(self.device, self.dtype).unbind(0))
        self.steps = int(state["steps"])

    @torch.no_grad()
    def run(self, n_steps: int) -> torch.Tensor:
        """Advance n_steps; returns the drag and lift coefficients (C_d, C_l) after each step, (n_steps, 2) float64."""
        cfg = self.config
        forces = torch.empty(n_steps, 2, device=self.device, dtype=self.dtype)
        g = self.g
        for k in range(n_steps):
            g, forces[k] = self._step_fn(g)
        self.g = g
        self.steps += n_steps
        scale = 0.5 * cfg.u_lattice**2 * cfg.diameter_cells
        return (forces / scale).to(torch.float64).cpu()

    @torch.no_grad()
    def macroscopic(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rho, ux, uy) in lattice units on the (ny, nx) grid, zero velocity inside the cylinder.

        Collision conserves mass and momentum, so the moments of the post-collision state are those of the flow at
        the current time (the sponge, which does not, lies outside any stored window).
        """
        g = self.g
        rho = sum(g)
        ux = (g[1] + g[5] + g[8] - g[3] - g[6] - g[7]) / rho
        uy = (g[2] + g[5] + g[6] - g[4] - g[7] - g[8]) / rho
        zero = torch.zeros_like(ux)
        return rho, torch.where(self.solid, zero, ux), torch.where(self.solid, zero, uy)

    @torch.no_grad()
    def fields(self) -> dict[str, torch.Tensor]:
        """u, v (U∞), ω (U∞/D, second-order central differences) and p (ρ∞U∞², relative to ρ = 1) on the grid."""
        cfg = self.config
        rho, ux, uy = self.macroscopic()
        u = ux / cfg.u_lattice
        v = uy / cfg.u_lattice
        dvdx = torch.gradient(v, spacing=cfg.dx, dim=1)[0]
        dudy = torch.gradient(u, spacing=cfg.dx, dim=0)[0]
        p = torch.where(self.solid, torch.zeros_like(rho), CS2 * (rho - 1.0) / cfg.u_lattice**2)
        return {"u": u, "v": v, "omega": dvdx - dudy, "p": p}

    def mlups(self, seconds: float, n_steps: int) -> float:
        """Million lattice-node updates per second for n_steps taking `seconds`."""
        return self.config.nx * self.config.ny * n_steps / seconds / 1e6


def strouhal_reference(re: float) -> float:
    """Henderson's (1997) 2-D fit St(Re) = 0.2850 − 1.3897/√Re + 1.8061/Re."""
    return 0.2850 - 1.3897 / math.sqrt(re) + 1.8061 / re
