"""Hand-written policies as TensorDict modules: the letter's naive baseline."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn


class NaiveHeading(nn.Module):
    """θ = atan2(Δy, Δx): always swim straight at the target."""

    def forward(self, position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        d = target - position
        return torch.atan2(d[..., 1:2], d[..., 0:1])


def naive_policy() -> TensorDictModule:
    """The naive baseline as a policy for `NavigationEnv` (reads "position" and "target")."""
    return TensorDictModule(NaiveHeading(), in_keys=["position", "target"], out_keys=["action"])
