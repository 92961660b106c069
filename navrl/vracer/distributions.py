"""The spec's exploration noise: ``a = m + sigma * xi``, ``xi ~ N(0, 1)``, redrawn in ``U(-3, 3)`` if ``|xi| > 3``."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.distributions import Independent, Normal, constraints

__all__ = ["RedrawnNormal"]


class RedrawnNormal(Independent):
    """Diagonal Gaussian whose standard-normal noise is redrawn uniformly in ``±bound`` when it exceeds ``bound``.

    Usable as ``distribution_class`` of a TorchRL ``ProbabilisticActor`` (``in_keys=["loc", "scale"]``).  The
    deterministic sample (``ExplorationType.DETERMINISTIC``, used for evaluation) is the mean.  ``log_prob`` is the
    plain Gaussian density: ReF-ER's importance weights use the Gaussian densities of pi and mu, as smarties does;
    the redraw moves 0.27 % of the mass and is deliberately not part of the density.
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive}
    has_rsample = True

    def __init__(self, loc: Tensor, scale: Tensor, bound: float = 3.0, validate_args: bool | None = None):
        super().__init__(Normal(loc, scale, validate_args=validate_args), 1, validate_args=False)
        self.bound = float(bound)

    @property
    def loc(self) -> Tensor:
        return self.base_dist.loc

    @property
    def scale(self) -> Tensor:
        return self.base_dist.scale

    @property
    def deterministic_sample(self) -> Tensor:
        return self.base_dist.loc

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008 (torch convention)
        shape = self._extended_shape(sample_shape)
        loc = self.base_dist.loc
        xi = torch.randn(shape, dtype=loc.dtype, device=loc.device)
        redraw = torch.empty_like(xi).uniform_(-self.bound, self.bound)
        xi = torch.where(xi.abs() > self.bound, redraw, xi)
        return loc + self.base_dist.scale * xi

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        with torch.no_grad():
            return self.rsample(sample_shape)
