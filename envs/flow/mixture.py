"""`FlowMixture`: several flows in one batch of swimmers, each swimmer in one of them, drawn at its reset.

What a policy trained over a family of wakes (several Reynolds numbers) sees: every episode takes place in one
member flow, drawn uniformly at reset, with its start phase drawn over that member's own period; nothing in the
observation says which member it is. Sampling groups the points by member (one masked sample per member, K small),
so there is no loop over swimmers.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .field import FlowFieldError

__all__ = ["FlowMixture"]


class FlowMixture:
    """K flows (`FlowField` or `AnalyticFlow`, the same channels) sampled per point by a member index."""

    def __init__(self, flows: Sequence, names: Sequence[str] | None = None) -> None:
        flows = list(flows)
        if len(flows) < 2:
            raise FlowFieldError("a flow mixture needs at least two flows")
        channels = tuple(flows[0].channels)
        for f in flows[1:]:
            if tuple(f.channels) != channels:
                raise FlowFieldError(f"every member must hold the same channels: {channels} vs {tuple(f.channels)}")
        devices = {f.device for f in flows}
        if len(devices) != 1:
            raise FlowFieldError(f"every member must be on one device, got {sorted(map(str, devices))}")
        self.flows = flows
        self.names = list(names) if names is not None else [str(f.attrs.get("path", i)) for i, f in enumerate(flows)]
        self.channels = channels
        self.periods = torch.tensor([f.shedding_period for f in flows], dtype=torch.float32, device=flows[0].device)
        self.attrs = {"members": self.names}

    @property
    def members(self) -> int:
        return len(self.flows)

    @property
    def device(self) -> torch.device:
        return self.flows[0].device

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Where every member is defined: the intersection of their bounds."""
        b = [f.bounds for f in self.flows]
        return max(x[0] for x in b), min(x[1] for x in b), max(x[2] for x in b), min(x[3] for x in b)

    @property
    def shedding_period(self) -> float:
        """The first member's period (pictures only: swimmers draw their phase over their own member's)."""
        return self.flows[0].shedding_period

    period = shedding_period

    def channel_index(self, name: str) -> int:
        return self.flows[0].channel_index(name)

    def check_covers(self, area: tuple[float, float, float, float]) -> None:
        for f in self.flows:
            f.check_covers(area)

    def to(self, device: torch.device | str) -> FlowMixture:
        if torch.device(device) == self.device:
            return self
        return FlowMixture([f.to(device) for f in self.flows], self.names)

    def sample(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor, which: torch.Tensor | None = None
               ) -> torch.Tensor:
        """The channels at points (x, y, t) of shape (S,), point i in member `which[i]` → (S, C)."""
        if which is None:
            raise TypeError("a FlowMixture samples per member: pass which= (one member index per point)")
        out = torch.empty(*x.shape, len(self.channels), dtype=torch.float32, device=x.device)
        for k, f in enumerate(self.flows):
            rows = (which == k).nonzero().squeeze(-1)
            out[rows] = f.sample(x[rows], y[rows], t[rows]).to(out.dtype)
        return out

    def snapshot(self, channel: str, t: float) -> torch.Tensor:
        """The first member's field (for pictures)."""
        return self.flows[0].snapshot(channel, t)

    def x_grid(self) -> torch.Tensor:
        return self.flows[0].x_grid()

    def y_grid(self) -> torch.Tensor:
        return self.flows[0].y_grid()

    def __repr__(self) -> str:
        return f"FlowMixture({', '.join(self.names)}; periods {[round(float(p), 4) for p in self.periods]})"
