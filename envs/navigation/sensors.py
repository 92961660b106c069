"""Sensors: small composable pieces that turn what a swimmer can sense into observation components.

A sensor set is a list of sensors whose outputs are concatenated. Add your own without touching the env:

    class Speed(Sensor):
        def __init__(self):
            super().__init__(name="speed", dim=1, channels=("u", "v"))
        def read(self, r):
            uv = r.current(self.channels)
            return uv.norm(dim=-1, keepdim=True)

    register_sensor_set("speed", [RelativePosition(), Speed()])
    env = NavigationEnv(sensors="speed")        # or sensors=[RelativePosition(), Speed()]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch


@dataclass
class SensorReading:
    """What the sensors may look at, for every swimmer in the batch at step n."""

    position: torch.Tensor  # (n, 2) X_n
    target: torch.Tensor  # (n, 2)
    time: torch.Tensor  # (n,) flow time t_n
    channels: tuple[str, ...]  # order of the columns below
    samples: torch.Tensor  # (n, C) flow channels at (X_n, t_n)
    previous_samples: torch.Tensor | None  # (n, C) at (X_{n-1}, t_{n-1}); at n = 0 at (X_0, t_0 − Δt)
    #: the swimmer's own track, kept for sensors with ``uses_track``: X_{n−1} (the start at n = 0), the heading
    #: θ_{n−1} it swam last (undefined at n = 0) and the steps n taken in the episode
    previous_position: torch.Tensor | None = None  # (n, 2)
    previous_heading: torch.Tensor | None = None  # (n,)
    steps: torch.Tensor | None = None  # (n,)
    _columns: dict = field(default_factory=dict, repr=False)

    def _index(self, channels: tuple[str, ...]) -> torch.Tensor:
        idx = self._columns.get(channels)
        if idx is None:
            missing = [c for c in channels if c not in self.channels]
            if missing:
                raise KeyError(f"sensor needs flow channels {missing}, the flow provides {self.channels}")
            idx = torch.tensor([self.channels.index(c) for c in channels], device=self.samples.device)
            self._columns[channels] = idx
        return idx

    def current(self, channels: tuple[str, ...]) -> torch.Tensor:
        return self.samples.index_select(-1, self._index(channels))

    def previous(self, channels: tuple[str, ...]) -> torch.Tensor:
        if self.previous_samples is None:
            raise RuntimeError("previous samples were not kept: the sensor must declare uses_previous=True")
        return self.previous_samples.index_select(-1, self._index(channels))


class Sensor:
    """Base class. `read` returns an (n, dim) tensor; `channels` are the flow quantities it needs.

    `noise` is the standard deviation of Gaussian noise the env adds to this sensor's output (0 = exact): one
    number for every output, or one per output (`scaled_noise` gives each flow channel its own, relative to the
    flow's scale of that channel). Each step draws fresh noise for every output, the previous-step readings of
    ``uses_previous`` sensors included (a sensor that re-reads ω_{n−1}, not one that remembers its noisy reading).
    """

    #: whether the sensor reads a position fix of the swimmer (Δx, Δy to the target, now or remembered): the
    #: outputs `fix_noise` perturbs
    reads_fix: bool = False

    def __init__(
        self,
        name: str,
        dim: int,
        channels: tuple[str, ...] = (),
        uses_previous: bool = False,
        noise: float = 0.0,
        labels: Sequence[str] | None = None,
        uses_track: bool = False,
    ) -> None:
        if dim < 1:
            raise ValueError("a sensor must produce at least one value")
        self.name, self.dim, self.channels = name, dim, tuple(channels)
        self.uses_previous, self.noise = uses_previous, _check_noise(noise, dim, name)
        self.uses_track = uses_track  # reads the reading's previous position, heading and step count
        self.labels = tuple(labels) if labels is not None else tuple(f"{name}[{i}]" for i in range(dim))

    @property
    def senses_flow(self) -> bool:
        return bool(self.channels)

    def read(self, reading: SensorReading) -> torch.Tensor:
        raise NotImplementedError

    @property
    def noisy(self) -> bool:
        return any(n > 0 for n in self.noise) if isinstance(self.noise, tuple) else self.noise > 0

    def with_noise(self, noise: float | Sequence[float]) -> Sensor:
        """A copy of this sensor with another noise level (one std, or one per output)."""
        clone = object.__new__(type(self))
        clone.__dict__.update(self.__dict__)
        clone.noise = _check_noise(noise, self.dim, self.name)
        return clone

    def __repr__(self) -> str:
        shown = ", ".join(f"{n:.3g}" for n in self.noise) if isinstance(self.noise, tuple) else f"{self.noise:g}"
        extra = f", noise={shown}" if self.noisy else ""
        return f"{type(self).__name__}({', '.join(self.labels)}{extra})"


def _check_noise(noise: float | Sequence[float], dim: int, name: str) -> float | tuple[float, ...]:
    if isinstance(noise, int | float):
        if noise < 0:
            raise ValueError("sensor noise must be non-negative")
        return float(noise)
    values = tuple(float(n) for n in noise)
    if len(values) != dim or any(n < 0 for n in values):
        raise ValueError(f"sensor {name!r}: noise needs {dim} non-negative stds (one per output), got {values}")
    return values


class RelativePosition(Sensor):
    """Δx, Δy = X_target − X_n: the letter's baseline cue, in every sensor set."""

    reads_fix = True

    def __init__(self, noise: float = 0.0) -> None:
        super().__init__("relative_position", 2, noise=noise, labels=("dx", "dy"))

    def read(self, reading: SensorReading) -> torch.Tensor:
        return reading.target - reading.position


class FlowProbe(Sensor):
    """Flow channels (u, v, omega, p, dudx, ...) at the swimmer, now or at the previous step."""

    def __init__(self, channels: Sequence[str], previous: bool = False, noise: float = 0.0) -> None:
        channels = tuple(channels)
        suffix = "_prev" if previous else ""
        super().__init__(
            "+".join(channels) + suffix,
            len(channels),
            channels,
            uses_previous=previous,
            noise=noise,
            labels=tuple(c + suffix for c in channels),
        )
        self.previous = previous

    def read(self, reading: SensorReading) -> torch.Tensor:
        return reading.previous(self.channels) if self.previous else reading.current(self.channels)


class PreviousFix(Sensor):
    """The swimmer's memory of its last step: the previous fix Δx, Δy = X_target − X_{n−1} and the heading it swam
    from there, (cos θ_{n−1}, sin θ_{n−1}).  With the current fix (`RelativePosition`) that is its own track, from
    which the forward-Euler step X_n = X_{n−1} + Δt (U_swim e(θ_{n−1}) + u(X_{n−1}, t_{n−1})) gives the flow it
    crossed exactly:  u(X_{n−1}, t_{n−1}) = (Δ_{n−1} − Δ_n) / Δt − U_swim e(θ_{n−1})  (`track_flow_estimate`).

    At n = 0 there is no previous step: the previous fix is the start and the heading's (cos, sin) is (0, 0), so that
    the estimate is exactly 0 there (the swimmer knows it has not moved yet).  ``noise`` (in D) applies to the fix,
    drawn afresh each step (as every sensor's); the heading is the swimmer's own command and stays exact."""

    reads_fix = True

    def __init__(self, noise: float = 0.0) -> None:
        noise = (noise, noise, 0.0, 0.0) if isinstance(noise, int | float) else noise
        super().__init__("previous_fix", 4, noise=noise, labels=("dx_prev", "dy_prev", "cos_prev", "sin_prev"),
                         uses_track=True)

    def read(self, reading: SensorReading) -> torch.Tensor:
        if reading.previous_position is None or reading.previous_heading is None or reading.steps is None:
            raise RuntimeError("the track was not kept: the sensor must declare uses_track=True")
        moved = (reading.steps > 0).to(reading.position.dtype).unsqueeze(-1)
        heading = reading.previous_heading.unsqueeze(-1)
        return torch.cat([reading.target - reading.previous_position,
                          moved * torch.cat([heading.cos(), heading.sin()], -1)], -1)

    def with_noise(self, noise: float | Sequence[float]) -> Sensor:
        """A copy with noise ``noise`` (D) on the previous fix; the heading stays exact."""
        return super().with_noise((noise, noise, 0.0, 0.0) if isinstance(noise, int | float) else noise)


def track_flow_estimate(observation: torch.Tensor, dt: float, swim_speed: float) -> torch.Tensor:
    """The flow velocity at the previous position, (u, v)(X_{n−1}, t_{n−1}), read off a ``track`` observation
    (its first six columns: Δx, Δy, Δx_prev, Δy_prev, cos θ_{n−1}, sin θ_{n−1}); 0 at n = 0.  What a glider does with
    two GPS fixes and its dead reckoning."""
    fix, previous, heading = observation[..., 0:2], observation[..., 2:4], observation[..., 4:6]
    return (previous - fix) / dt - swim_speed * heading


_SENSOR_SETS: dict[str, list[Sensor]] = {}


def register_sensor_set(name: str, sensors: Sequence[Sensor], overwrite: bool = False) -> None:
    """Make a sensor set available by name to `NavigationEnv(sensors=name)` and the gymnasium entry."""
    if name in _SENSOR_SETS and not overwrite:
        raise ValueError(f"sensor set '{name}' exists; pass overwrite=True to replace it")
    if not sensors:
        raise ValueError("a sensor set needs at least one sensor")
    _SENSOR_SETS[name] = list(sensors)


def sensor_set_names() -> list[str]:
    return sorted(_SENSOR_SETS)


def scaled_noise(sensors: Sequence[Sensor], sigma: float, scales: dict[str, float]) -> list[Sensor]:
    """The sensors with Gaussian noise of std σ × the flow's scale of each channel they read (`scales`, e.g.
    `envs.navigation.flows.channel_scales`: U∞ for u and v, the RMS vorticity for ω); sensors that read no flow
    (Δx, Δy) stay exact. A flow sensor must give one output per channel (as `FlowProbe` does)."""
    if sigma < 0:
        raise ValueError(f"sigma must be non-negative, got {sigma}")
    out = []
    for s in sensors:
        if not s.senses_flow:
            out.append(s)
            continue
        if s.dim != len(s.channels):
            raise ValueError(f"sensor {s.name!r} gives {s.dim} outputs from {len(s.channels)} channels: give its "
                             "noise explicitly (Sensor.with_noise) instead of per channel")
        missing = [c for c in s.channels if c not in scales]
        if missing:
            raise KeyError(f"no noise scale for channels {missing}; scales given for {sorted(scales)}")
        out.append(s.with_noise(tuple(sigma * scales[c] for c in s.channels)))
    return out


def fix_noise(sensors: Sequence[Sensor], sigma: float) -> list[Sensor]:
    """The sensors with Gaussian noise of std σ (in D, the task's length unit) on every position fix they read
    (`RelativePosition`'s Δx, Δy; `PreviousFix`'s remembered fix, not its heading); flow sensors stay as they are.
    A GPS-like fix error, where `scaled_noise` is a flow-probe error."""
    if sigma < 0:
        raise ValueError(f"sigma must be non-negative, got {sigma}")
    return [s.with_noise(sigma) if s.reads_fix else s for s in sensors]


def observation_dim(sensors: str | Sequence[Sensor]) -> int:
    """Size of a sensor set's observation (what a network's input and a memory's rows hold)."""
    return sum(s.dim for s in resolve_sensors(sensors))


def resolve_sensors(sensors: str | Sequence[Sensor], noise: float | None = None) -> list[Sensor]:
    """A sensor set by name or as a list; `noise`, if given, replaces the noise of every flow sensor."""
    if isinstance(sensors, str):
        if sensors not in _SENSOR_SETS:
            raise ValueError(f"unknown sensor set '{sensors}'; known: {sensor_set_names()}")
        resolved = list(_SENSOR_SETS[sensors])
    else:
        resolved = list(sensors)
        if not resolved or not all(isinstance(s, Sensor) for s in resolved):
            raise TypeError("sensors must be a registered name or a non-empty list of Sensor objects")
    if noise is not None:
        resolved = [s.with_noise(noise) if s.senses_flow else s for s in resolved]
    return resolved


register_sensor_set("flow_blind", [RelativePosition()])
register_sensor_set("vorticity", [RelativePosition(), FlowProbe(("omega",)), FlowProbe(("omega",), previous=True)])
register_sensor_set("velocity", [RelativePosition(), FlowProbe(("u", "v"))])
register_sensor_set("velocity_vorticity", [RelativePosition(), FlowProbe(("u", "v", "omega"))])
register_sensor_set(
    "velocity_gradient", [RelativePosition(), FlowProbe(("u", "v")), FlowProbe(("dudx", "dudy", "dvdx", "dvdy"))]
)
register_sensor_set("vorticity_only_now", [RelativePosition(), FlowProbe(("omega",))])
register_sensor_set("pressure", [RelativePosition(), FlowProbe(("p",))])
# memory instead of a flow sensor: the last fix and heading (the flow they imply: `track_flow_estimate`)
register_sensor_set("track", [RelativePosition(), PreviousFix()])
register_sensor_set("track_vorticity", [RelativePosition(), PreviousFix(), FlowProbe(("omega",)),
                                        FlowProbe(("omega",), previous=True)])
