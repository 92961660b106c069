"""D2Q9 lattice constants and the equilibrium distribution.

Velocity ordering (index: (cx, cy)):
0 rest, 1 (+1, 0), 2 (0, +1), 3 (-1, 0), 4 (0, -1), 5 (+1, +1), 6 (-1, +1), 7 (-1, -1), 8 (+1, -1).
"""

from __future__ import annotations

import torch

CX = (0, 1, 0, -1, 0, 1, -1, -1, 1)
CY = (0, 0, 1, 0, -1, 1, 1, -1, -1)
W = (4 / 9, 1 / 9, 1 / 9, 1 / 9, 1 / 9, 1 / 36, 1 / 36, 1 / 36, 1 / 36)
OPPOSITE = (0, 3, 4, 1, 2, 7, 8, 5, 6)
CS2 = 1.0 / 3.0

#: Populations moving up (+y), and their free-slip mirror images moving down (same cx).
UP = (2, 5, 6)
DOWN_MIRROR = (4, 8, 7)
#: Populations entering the domain through the inlet (cx > 0) and the outlet (cx < 0).
EAST = (1, 5, 8)
WEST = (3, 6, 7)


def lattice_vectors(device: torch.device | str, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(cx, cy, w) as (9, 1, 1) tensors, broadcastable against (9, ny, nx) populations."""
    cx = torch.tensor(CX, device=device, dtype=dtype).view(9, 1, 1)
    cy = torch.tensor(CY, device=device, dtype=dtype).view(9, 1, 1)
    w = torch.tensor(W, device=device, dtype=dtype).view(9, 1, 1)
    return cx, cy, w


def equilibrium(
    rho: torch.Tensor, ux: torch.Tensor, uy: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, w: torch.Tensor
) -> torch.Tensor:
    """Second-order Maxwell–Boltzmann equilibrium f_i^eq(rho, u) for every population."""
    cu = cx * ux + cy * uy
    usq = ux * ux + uy * uy
    return w * rho * (1.0 + 3.0 * cu + 4.5 * cu * cu - 1.5 * usq)
