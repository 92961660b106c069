"""The flows a task can name (`NavigationConfig.flow`), built with the channels the sensors need.

``"cylinder_re400"`` is the packaged lattice-Boltzmann wake (`envs.flow.field.FlowField`, bilinear in space and
linear periodic in time); ``"double_gyre"`` is the published version's second flow, evaluated exactly
(`envs.flow.analytic.DoubleGyre`, built for the task's swim speed: A = 2 U_swim / 3, ω = 20π U_swim / 3L).  A path
to a navrl HDF5 dataset (another Reynolds number, a finer grid) stands for a stored flow anywhere a name does, and
names or paths joined by commas (``"re200.h5,re400.h5"``) make a `FlowMixture`: one member per episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from ..flow.analytic import AnalyticFlow, DoubleGyre
from ..flow.field import FlowField
from ..flow.mixture import FlowMixture
from .config import NavigationConfig

__all__ = ["FLOWS", "Flow", "build_flow", "channel_scales", "velocity_scale"]

#: what the env, the planner and the figures sample: a stored `FlowField`, an exact `AnalyticFlow`, or a mixture
Flow = FlowField | AnalyticFlow | FlowMixture


def _cylinder(config: NavigationConfig, channels: Sequence[str], device, compile: bool) -> FlowField:
    return FlowField.load(None, channels=channels, area=config.area, device=device, compile=compile)


def _double_gyre(config: NavigationConfig, channels: Sequence[str], device, compile: bool) -> DoubleGyre:
    x0, x1, y0, y1 = config.area
    return DoubleGyre.for_swimmer(config.swim_speed, length=y1 - y0, channels=channels, device=device)


#: flow name -> builder(config, channels, device, compile)
FLOWS: dict[str, Callable[..., Flow]] = {"cylinder_re400": _cylinder, "double_gyre": _double_gyre}


def build_flow(
    config: NavigationConfig,
    channels: Sequence[str],
    flow: Flow | str | Path | None = None,
    device: torch.device | str = "cpu",
    compile: bool = False,
) -> Flow:
    """The flow of a task with `channels`: `flow` if given (an object, a `FLOWS` name or a dataset path), else the
    one the task names (`config.flow`).  Raises if the flow lacks a channel or does not cover the task's area."""
    channels = list(dict.fromkeys(channels))
    name = config.flow if flow is None else flow
    if isinstance(name, str | Path) and "," in str(name):
        members = [m.strip() for m in str(name).split(",") if m.strip()]
        mix = FlowMixture([build_flow(config, channels, m, device, compile) for m in members], members)
        mix.check_covers(config.area)
        return mix
    if isinstance(flow, FlowMixture):
        return flow.to(device)
    if isinstance(flow, FlowField | AnalyticFlow):
        missing = [c for c in channels if c not in flow.channels]
        if missing and isinstance(flow, AnalyticFlow):
            flow = flow.with_channels(tuple(flow.channels) + tuple(missing))
        elif missing:
            raise ValueError(f"the flow lacks channels {missing} needed by the sensors; load it with them")
        flow = flow.to(device)
    else:
        name = str(name)
        if name in FLOWS:
            flow = FLOWS[name](config, channels, device, compile)
        elif name.endswith((".h5", ".hdf5")) or Path(name).exists():
            flow = FlowField.load(name, channels=channels, area=config.area, device=device, compile=compile)
        else:
            raise ValueError(f"unknown flow {name!r}: name one of {', '.join(FLOWS)} or give a dataset path (.h5)")
    flow.check_covers(config.area)
    return flow


def velocity_scale(flow: Flow) -> float:
    """The velocity a flow's speeds are measured against: U∞ = 1 for a stored wake (its unit), the peak speed
    π A / L for the double gyre.  Sensor noise on u and v is given as a multiple of it."""
    if isinstance(flow, DoubleGyre):
        return float(torch.pi * flow.amplitude / flow.length)
    return 1.0


def channel_scales(flow: Flow, area: tuple[float, float, float, float] | None = None) -> dict[str, float]:
    """The scale each of a flow's channels is measured against, for noise given relative to it (`scaled_noise`):
    `velocity_scale` for u and v (U∞ for a stored wake); for every other channel (ω, p, the gradients) its RMS over
    `area` (default: the flow's whole domain) and one period — on the stored nodes inside the area for a
    `FlowField`, on a 128 × 128 × 32 lattice for an `AnalyticFlow`; a mixture's are its members' means."""
    if isinstance(flow, FlowMixture):  # the members' mean: one noise level for every member
        each = [channel_scales(f, area) for f in flow.flows]
        return {c: sum(e[c] for e in each) / len(each) for c in flow.channels}
    scales: dict[str, float] = {}
    for k, c in enumerate(flow.channels):
        if c in ("u", "v"):
            scales[c] = velocity_scale(flow)
        elif isinstance(flow, AnalyticFlow):
            scales[c] = flow.rms(c, area)
        else:
            x, y = flow.x_grid(), flow.y_grid()
            x0, x1, y0, y1 = area if area is not None else flow.bounds
            sx, sy = (x >= x0 - 1e-9) & (x <= x1 + 1e-9), (y >= y0 - 1e-9) & (y <= y1 + 1e-9)
            block = flow.data[:, sy.to(flow.device)][:, :, sx.to(flow.device), k].double()
            scales[c] = float(block.square().mean().sqrt())
    return scales
