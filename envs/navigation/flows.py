"""The flows a task can name (`NavigationConfig.flow`), built with the channels the sensors need.

``"cylinder_re400"`` is the packaged lattice-Boltzmann wake (`envs.flow.field.FlowField`, bilinear in space and
linear periodic in time); ``"double_gyre"`` is the published version's second flow, evaluated exactly
(`envs.flow.analytic.DoubleGyre`, built for the task's swim speed: A = 2 U_swim / 3, ω = 20π U_swim / 3L).  Any
other wake of our solver is named by what makes it (``"cylinder_re100_n32_d-16_22_16"``: Re, cells per D, domain,
stored window; `envs.flow.wakes`) and generated into the wake cache the first time it is asked for.  A path to a
navrl HDF5 dataset stands for a stored flow anywhere a name does, and names or paths joined by commas
(``"cylinder_re200_n32_d-16_22_16,cylinder_re400"``) make a `FlowMixture`: one member per episode.

What a record says of a flow is `flow_name`: every member by its name, a path to our solver's wake by the wake's
name (read from the file), never where one machine kept it; `flow_checksums` says which file it was.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from ..flow.analytic import AnalyticFlow, DoubleGyre
from ..flow.field import FlowField
from ..flow.mixture import FlowMixture
from ..flow.wakes import (
    SHIPPED,
    WakeSpec,
    ensure_wake_file,
    flow_members,
    flow_name,
    member_name,
    wake_checksum,
    wake_file,
)
from .config import NavigationConfig

__all__ = ["FLOWS", "Flow", "build_flow", "channel_scales", "check_flow_checksums", "flow_checksums", "flow_members",
           "flow_name", "velocity_scale"]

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
        members = flow_members(name)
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
        name = str(name).strip()
        if name in FLOWS:
            flow = FLOWS[name](config, channels, device, compile)
        elif (spec := WakeSpec.parse(name)) is not None:  # a generated wake: from the cache, generated if missing
            flow = FlowField.load(ensure_wake_file(spec), channels=channels, area=config.area, device=device,
                                  compile=compile)
        elif name.endswith((".h5", ".hdf5")) or Path(name).exists():
            flow = FlowField.load(name, channels=channels, area=config.area, device=device, compile=compile)
        else:
            raise ValueError(f"unknown flow {name!r}: name one of {', '.join(FLOWS)}, a generated wake "
                             "(cylinder_re<Re>_n<cells per D>_d<x_min>_<x_max>_<half_height>[_w<x0>_<x1>_<y0>_<y1>], "
                             "e.g. cylinder_re100_n32_d-16_22_16) or give a dataset path (.h5)")
    flow.check_covers(config.area)
    return flow


def _member_file(member: str) -> Path | None:
    """The stored file a flow member is read from where it is there now (None for an analytic flow or a wake not
    generated yet)."""
    if member == SHIPPED:
        return wake_file(SHIPPED)
    if member in FLOWS:
        return None
    if (spec := WakeSpec.parse(member)) is not None:
        path = wake_file(spec)
    else:
        path = Path(member).expanduser()
    return path if path.is_file() else None


def flow_checksums(flow: str | Path) -> dict[str, str]:
    """{member's `flow_name`: `envs.flow.wakes.wake_checksum` of its file} for each stored member that is there (an
    analytic flow has none): what a policy file records beside the flow's name, to tell later whether a wake of
    that name is the one it was trained on."""
    out = {}
    for member in flow_members(flow):
        if (path := _member_file(member)) is not None:
            out[member_name(member)] = wake_checksum(path)
    return out


def check_flow_checksums(flow: str | Path, recorded: dict[str, str] | None, what: str = "the policy") -> list[str]:
    """Compare each member of `flow` that `recorded` (a policy's ``flow_sha256``) has a checksum for with its file,
    where the file is there: warn (`UserWarning`) for each that differs and return their names.  A wake generated
    on another CPU may differ in its last bits (its kernels round differently) and still be the same wake to the
    digits its validation reads; results on it then differ from the committed ones by that much."""
    import warnings

    differ = []
    for member in flow_members(flow):
        name = member_name(member)
        if not recorded or name not in recorded or (path := _member_file(member)) is None:
            continue
        now = wake_checksum(path)
        if now != recorded[name]:
            differ.append(name)
            warnings.warn(f"the flow {name} at {path} is not the file {what} was trained on: its fields' sha256 is "
                          f"{now[:16]}…, the recorded one {recorded[name][:16]}… (a wake regenerated on another "
                          "machine may differ in its last bits; results on it may then differ slightly from the "
                          "recorded ones)", UserWarning, stacklevel=2)
    return differ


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
