"""`FlowField`: periodic flow snapshots on a uniform grid, sampled in torch at batches of (x, y, t) points.

Sampling is bilinear in space and linear in time with periodic wrap-around of the phase, so a swimmer may start at
any phase and keep swimming past the end of the stored cycle. The whole sample is a handful of gathers and blends
with no Python loop over points; `compile=True` fuses them into one kernel with `torch.compile`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path

import h5py
import numpy as np
import torch

STORED_CHANNELS = ("u", "v", "omega", "p")
GRADIENT_CHANNELS = ("dudx", "dudy", "dvdx", "dvdy")
REQUIRED_ATTRS = ("format_version", "re", "u_inf", "x0", "y0", "dx", "dy", "dt_snapshot", "shedding_period")
#: attributes that must be finite numbers, and those of them that must also be positive
NUMERIC_ATTRS = ("re", "u_inf", "x0", "y0", "dx", "dy", "dt_snapshot", "shedding_period")
POSITIVE_ATTRS = ("re", "u_inf", "dx", "dy", "dt_snapshot", "shedding_period")
#: stored coordinates and times may differ from origin + index × spacing by this fraction of one spacing
COORDINATE_TOLERANCE = 1e-3
#: the load's physical checks of (u, v): the inflow column's median u within this fraction of U∞ ...
INFLOW_TOLERANCE = 0.2
#: ... and RMS ∇·(u, v) at most this fraction of the RMS velocity gradient (away from the cylinder's wall). The
#: shipped wake gives 0.021 (float16 storage and the LBM's weak compressibility); v with the wrong sign, u and v
#: swapped, or unrelated fields give ≈ 1.
MAX_RELATIVE_DIVERGENCE = 0.2
#: at most this many evenly spaced snapshots enter the divergence check (it is a consistency check, not validation)
DIVERGENCE_SNAPSHOTS = 8
DEFAULT_DATASET = "cylinder_re400.h5"


class FlowFieldError(ValueError):
    """A flow dataset that is missing, malformed, or does not fit the request."""


def default_dataset_path() -> Path:
    """The Re = 400 wake that ships inside the package."""
    return Path(str(resources.files("envs.flow.data").joinpath(DEFAULT_DATASET)))


def _sample_kernel(
    data: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    t: torch.Tensor,
    x0: float,
    y0: float,
    inv_dx: float,
    inv_dy: float,
    inv_dt: float,
) -> torch.Tensor:
    """Trilinear (bilinear space × linear periodic time) interpolation; data is (n_t, ny, nx, C)."""
    n_t, ny, nx, n_c = data.shape
    flat = data.view(-1, n_c)
    fx = ((x - x0) * inv_dx).clamp(0.0, nx - 1.0)
    fy = ((y - y0) * inv_dy).clamp(0.0, ny - 1.0)
    ix = fx.floor().clamp(max=nx - 2)
    iy = fy.floor().clamp(max=ny - 2)
    wx = (fx - ix).unsqueeze(-1)
    wy = (fy - iy).unsqueeze(-1)
    ft = torch.remainder(t * inv_dt, float(n_t))
    it = ft.floor()
    wt = (ft - it).unsqueeze(-1)
    it0 = it.long() % n_t
    it1 = (it0 + 1) % n_t
    base = iy.long() * nx + ix.long()
    plane = ny * nx

    def bilinear(offset: torch.Tensor) -> torch.Tensor:
        i00 = offset + base
        v00, v01 = flat[i00], flat[i00 + 1]
        v10, v11 = flat[i00 + nx], flat[i00 + nx + 1]
        return (v00 + wx * (v01 - v00)) + wy * ((v10 + wx * (v11 - v10)) - (v00 + wx * (v01 - v00)))

    a = bilinear(it0 * plane)
    b = bilinear(it1 * plane)
    return a + wt * (b - a)


_compiled_kernel: Callable | None = None


def _get_compiled_kernel() -> Callable:
    global _compiled_kernel
    if _compiled_kernel is None:
        _compiled_kernel = torch.compile(_sample_kernel)
    return _compiled_kernel


def write_dataset(
    path: str | Path,
    fields: dict[str, np.ndarray],
    x0: float,
    y0: float,
    dx: float,
    dy: float,
    dt_snapshot: float,
    attrs: dict,
    extra: dict[str, np.ndarray] | None = None,
    dtype: type = np.float16,
) -> Path:
    """Write flow snapshots in navrl's HDF5 layout (see docs/flow.md), atomically.

    `fields` maps names (u, v, omega, p) to (n_t, ny, nx) arrays; they are stored as `dtype` with gzip and shuffle,
    one chunk per snapshot. `attrs` must hold the REQUIRED_ATTRS other than the grid ones given here.
    """
    path = Path(path)
    shapes = {k: np.shape(a) for k, a in fields.items()}
    if len(set(shapes.values())) != 1:
        raise FlowFieldError(f"fields must share one shape, got {shapes}")
    n_t, ny, nx = next(iter(shapes.values()))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with h5py.File(tmp, "w") as h5:
        for name, a in fields.items():
            h5.create_dataset(
                name,
                data=np.asarray(a).astype(dtype),
                chunks=(1, ny, nx),
                compression="gzip",
                compression_opts=9,
                shuffle=True,
            )
        h5.create_dataset("x", data=x0 + np.arange(nx) * dx)
        h5.create_dataset("y", data=y0 + np.arange(ny) * dy)
        h5.create_dataset("t", data=np.arange(n_t) * dt_snapshot)
        for name, a in (extra or {}).items():
            h5.create_dataset(name, data=a)
        full = {
            "format": "navrl-flow",
            "format_version": 1,
            "n_periods": 1,
            **attrs,
            "x0": x0,
            "y0": y0,
            "dx": dx,
            "dy": dy,
            "dt_snapshot": dt_snapshot,
        }
        for k, v in full.items():
            h5.attrs[k] = v
    tmp.replace(path)
    return path


def channel_position(channels: Sequence[str], name: str) -> int:
    """The column of channel `name` in `channels`; a KeyError that lists what is loaded if it is not there."""
    try:
        return tuple(channels).index(name)
    except ValueError:
        raise KeyError(f"channel '{name}' not loaded; loaded: {tuple(channels)}") from None


def require_covers(bounds: Sequence[float], area: Sequence[float], what: str, tol: float) -> None:
    """Raise `FlowFieldError` unless the rectangle `bounds` contains `area` (both x_min, x_max, y_min, y_max);
    `what` starts the message (e.g. "the grid covers")."""
    bx0, bx1, by0, by1 = bounds
    ax0, ax1, ay0, ay1 = area
    if ax0 < bx0 - tol or ax1 > bx1 + tol or ay0 < by0 - tol or ay1 > by1 + tol:
        raise FlowFieldError(
            f"{what} x ∈ [{bx0:g}, {bx1:g}], y ∈ [{by0:g}, {by1:g}], "
            f"which does not contain the requested area x ∈ [{ax0:g}, {ax1:g}], y ∈ [{ay0:g}, {ay1:g}]"
        )


def _number(path: Path, attrs: dict, name: str) -> float:
    """Attribute `name` as a finite float, or a FlowFieldError that says what it is instead."""
    value = attrs[name]
    try:
        number = float(np.asarray(value).item())
    except (TypeError, ValueError):
        number = None
    if isinstance(value, str | bytes) or number is None or not math.isfinite(number):
        raise FlowFieldError(f"{path}: attribute '{name}' is {value!r}, not a finite number")
    if name in POSITIVE_ATTRS and number <= 0:
        raise FlowFieldError(f"{path}: attribute '{name}' is {number:g}; it must be positive")
    return number


def _check_axis(path: Path, h5: h5py.File, name: str, start: float, step: float, count: int, what: str) -> None:
    """A stored coordinate axis (x, y) or time axis (t), where present, must be start + k · step, k = 0 … count−1."""
    if name not in h5:
        return
    axis = np.asarray(h5[name][...], dtype=np.float64).reshape(-1)
    if axis.size != count:
        raise FlowFieldError(f"{path}: '{name}' holds {axis.size} {what}, the fields {count}")
    if count > 1 and not (np.diff(axis) > 0).all():
        raise FlowFieldError(f"{path}: '{name}' is not strictly increasing")
    want = start + np.arange(count) * step
    worst = int(np.abs(axis - want).argmax())
    if abs(axis[worst] - want[worst]) > COORDINATE_TOLERANCE * step:
        raise FlowFieldError(
            f"{path}: '{name}'[{worst}] = {axis[worst]:.6g} disagrees with the stored origin and spacing "
            f"({start:.6g} + {worst} × {step:.6g} = {want[worst]:.6g})"
        )


def velocity_consistency(u: np.ndarray, v: np.ndarray, x: np.ndarray, y: np.ndarray, dx: float, dy: float,
                         u_inf: float, wall_radius: float = 0.5) -> dict[str, float]:
    """Cheap physical consistency of stored velocities (n_t, ny, nx) with an incompressible wake of free stream
    `u_inf` along +x: the median u of the upstream-most column over U∞, and RMS ∇·(u, v) over the RMS velocity
    gradient ``sqrt(mean(u_x² + u_y² + v_x² + v_y²) / 2)`` at interior nodes more than two cells from the cylinder's
    wall (second-order central differences, at most `DIVERGENCE_SNAPSHOTS` snapshots)."""
    step = max(1, math.ceil(u.shape[0] / DIVERGENCE_SNAPSHOTS))
    us, vs = u[::step].astype(np.float32), v[::step].astype(np.float32)
    ux = (us[:, 1:-1, 2:] - us[:, 1:-1, :-2]) / (2 * dx)
    vx = (vs[:, 1:-1, 2:] - vs[:, 1:-1, :-2]) / (2 * dx)
    uy = (us[:, 2:, 1:-1] - us[:, :-2, 1:-1]) / (2 * dy)
    vy = (vs[:, 2:, 1:-1] - vs[:, :-2, 1:-1]) / (2 * dy)
    away = np.hypot(x[None, 1:-1], y[1:-1, None]) > wall_radius + 2 * max(dx, dy)
    div = (ux + vy)[:, away]
    grad = math.sqrt(float(sum(np.square(g[:, away], dtype=np.float64).mean() for g in (ux, uy, vx, vy))) / 2)
    rms_div = math.sqrt(float(np.square(div, dtype=np.float64).mean()))
    return {"inflow_u_over_u_inf": float(np.median(u[:, :, 0])) / u_inf,
            "relative_divergence": rms_div / grad if grad > 0 else 0.0}


def _check_velocity(path: Path, u: np.ndarray, v: np.ndarray, x0: float, y0: float, dx: float, dy: float,
                    attrs: dict) -> None:
    """Refuse velocities inconsistent with an incompressible wake of the stored free stream (see
    `velocity_consistency`); a message names which check failed, by how much, and the usual cause."""
    ny, nx = u.shape[1:]
    x, y = x0 + np.arange(nx) * dx, y0 + np.arange(ny) * dy
    res = velocity_consistency(u, v, x, y, dx, dy, float(attrs["u_inf"]), float(attrs.get("cylinder_radius", 0.5)))
    inflow = res["inflow_u_over_u_inf"]
    if abs(inflow - 1.0) > INFLOW_TOLERANCE:
        raise FlowFieldError(
            f"{path}: the free stream on the inflow side (x = {x0:g}) is {inflow:.3g} U∞ (u_inf = {attrs['u_inf']}), "
            f"not within {INFLOW_TOLERANCE:.0%} of U∞: velocities in other units (lattice units?), the wrong sign, "
            f"u and v swapped, or a wrong u_inf attribute"
        )
    if res["relative_divergence"] > MAX_RELATIVE_DIVERGENCE:
        raise FlowFieldError(
            f"{path}: RMS ∇·(u, v) is {res['relative_divergence']:.3g} of the RMS velocity gradient (at most "
            f"{MAX_RELATIVE_DIVERGENCE:g} for an incompressible flow): v with the wrong sign, u and v swapped, "
            f"a wrong dx/dy, or fields from different snapshots"
        )


class FlowField:
    """Time-periodic 2-D flow on a uniform grid, held as one (n_t, ny, nx, C) tensor on a device.

    Coordinates follow the dataset: lengths in D, time in D/U∞, cylinder at the origin, free stream along +x.
    """

    def __init__(
        self,
        data: torch.Tensor,
        channels: Sequence[str],
        x0: float,
        y0: float,
        dx: float,
        dy: float,
        dt: float,
        attrs: dict | None = None,
        compile: bool = False,
    ) -> None:
        if data.ndim != 4 or data.shape[-1] != len(channels):
            raise FlowFieldError(f"data must be (n_t, ny, nx, {len(channels)}), got {tuple(data.shape)}")
        if data.shape[1] < 2 or data.shape[2] < 2 or data.shape[0] < 1:
            raise FlowFieldError(f"need at least a 2 x 2 grid and one snapshot, got {tuple(data.shape)}")
        if min(dx, dy, dt) <= 0:
            raise FlowFieldError("grid spacing and snapshot interval must be positive")
        self.data = data.contiguous()
        self.channels = tuple(channels)
        self.x0, self.y0, self.dx, self.dy, self.dt = float(x0), float(y0), float(dx), float(dy), float(dt)
        self.attrs = dict(attrs or {})
        self.compile = compile

    # ----------------------------------------------------------------- construction
    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        channels: Sequence[str] = ("u", "v", "omega"),
        area: tuple[float, float, float, float] | None = None,
        device: torch.device | str = "cpu",
        compile: bool = False,
    ) -> FlowField:
        """Load a dataset (the packaged Re = 400 wake if `path` is None) and check it.

        `channels` may name stored fields (u, v, omega, p) and velocity gradients (dudx, dudy, dvdx, dvdy), which
        are computed here by second-order central differences. `area` (x_min, x_max, y_min, y_max), if given, must lie
        inside the grid (the navigation env passes its task's area; a flow knows no task).
        """
        path = Path(path) if path is not None else default_dataset_path()
        if not path.exists():
            from .wake_names import generation_hint  # the wake's own command when the file name says which wake it is

            raise FileNotFoundError(f"flow dataset {path} does not exist; {generation_hint(path)}")
        unknown = [c for c in channels if c not in STORED_CHANNELS + GRADIENT_CHANNELS]
        if unknown:
            raise FlowFieldError(f"unknown channels {unknown}; known: {STORED_CHANNELS + GRADIENT_CHANNELS}")
        try:
            h5 = h5py.File(path, "r")
        except OSError as e:
            raise FlowFieldError(f"{path} is not a readable HDF5 file: {e}") from e
        with h5:
            missing_attrs = [a for a in REQUIRED_ATTRS if a not in h5.attrs]
            if missing_attrs:
                raise FlowFieldError(f"{path}: missing attributes {missing_attrs}")
            attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in h5.attrs.items()}
            numbers = {name: _number(path, attrs, name) for name in NUMERIC_ATTRS}
            # u and v always: the swimmers are advected by them, and the physical checks below read them
            needed = {c for c in channels if c in STORED_CHANNELS} | {"u", "v"}
            missing = sorted(n for n in needed if n not in h5)
            if missing:
                raise FlowFieldError(f"{path}: missing datasets {missing} (has {sorted(h5.keys())})")
            arrays = {n: np.asarray(h5[n][...], dtype=np.float32) for n in sorted(needed)}
            shapes = {n: a.shape for n, a in arrays.items()}
            if len(set(shapes.values())) != 1 or len(next(iter(shapes.values()))) != 3:
                raise FlowFieldError(f"{path}: fields must share one (n_t, ny, nx) shape, got {shapes}")
            n_t, ny, nx = next(iter(shapes.values()))
            dx, dy, dt = numbers["dx"], numbers["dy"], numbers["dt_snapshot"]
            x0, y0 = numbers["x0"], numbers["y0"]
            _check_axis(path, h5, "x", x0, dx, nx, "x coordinates")
            _check_axis(path, h5, "y", y0, dy, ny, "y coordinates")
            _check_axis(path, h5, "t", float(h5["t"][0]) if "t" in h5 and h5["t"].size else 0.0, dt, n_t,
                        "snapshot times")
        for n, a in arrays.items():
            bad = ~np.isfinite(a)
            if bad.any():
                raise FlowFieldError(f"{path}: dataset '{n}' holds {int(bad.sum())} NaN/Inf values")
        period = numbers["shedding_period"] * int(attrs.get("n_periods", 1))
        if abs(n_t * dt - period) > 1e-6 * period:
            raise FlowFieldError(
                f"{path}: {n_t} snapshots × dt_snapshot {dt} = {n_t * dt} do not span the stored period {period}"
            )
        _check_velocity(path, arrays["u"], arrays["v"], x0, y0, dx, dy, attrs)
        field = {c: torch.from_numpy(arrays[c]) for c in channels if c in arrays}
        if any(c in GRADIENT_CHANNELS for c in channels):
            u, v = torch.from_numpy(arrays["u"]), torch.from_numpy(arrays["v"])
            grads = {
                "dudx": torch.gradient(u, spacing=dx, dim=2)[0],
                "dudy": torch.gradient(u, spacing=dy, dim=1)[0],
                "dvdx": torch.gradient(v, spacing=dx, dim=2)[0],
                "dvdy": torch.gradient(v, spacing=dy, dim=1)[0],
            }
            field.update({c: grads[c] for c in channels if c in grads})
        data = torch.stack([field[c] for c in channels], dim=-1)
        flow = cls(data.to(device), channels, x0, y0, dx, dy, dt, attrs=attrs, compile=compile)
        flow.attrs["path"] = str(path)
        if area is not None:
            flow.check_covers(area)
        return flow

    @classmethod
    def from_function(
        cls,
        fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], dict[str, torch.Tensor]],
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        shape: tuple[int, int],
        period: float,
        n_t: int,
        channels: Sequence[str] = ("u", "v", "omega"),
        device: torch.device | str = "cpu",
        compile: bool = False,
    ) -> FlowField:
        """Tabulate an analytic flow fn(x, y, t) -> {channel: tensor} on a grid; for tests and toy problems."""
        ny, nx = shape
        x = torch.linspace(*x_range, nx, dtype=torch.float64)
        y = torch.linspace(*y_range, ny, dtype=torch.float64)
        t = torch.arange(n_t, dtype=torch.float64) * (period / n_t)
        tt, yy, xx = torch.meshgrid(t, y, x, indexing="ij")
        values = fn(xx, yy, tt)
        data = torch.stack([values[c].to(torch.float32) for c in channels], dim=-1)
        dx = (x_range[1] - x_range[0]) / (nx - 1)
        dy = (y_range[1] - y_range[0]) / (ny - 1)
        attrs = {"shedding_period": period, "n_periods": 1}
        return cls(data.to(device), channels, x_range[0], y_range[0], dx, dy, period / n_t, attrs, compile)

    # ----------------------------------------------------------------- properties
    @property
    def n_t(self) -> int:
        return self.data.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape[1], self.data.shape[2]

    @property
    def period(self) -> float:
        """Length of the stored cycle in D/U∞; sampling wraps around it."""
        return self.n_t * self.dt

    @property
    def shedding_period(self) -> float:
        return float(self.attrs.get("shedding_period", self.period))

    @property
    def device(self) -> torch.device:
        return self.data.device

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        ny, nx = self.shape
        return self.x0, self.x0 + (nx - 1) * self.dx, self.y0, self.y0 + (ny - 1) * self.dy

    def x_grid(self) -> torch.Tensor:
        return self.x0 + torch.arange(self.shape[1], dtype=torch.float64) * self.dx

    def y_grid(self) -> torch.Tensor:
        return self.y0 + torch.arange(self.shape[0], dtype=torch.float64) * self.dy

    def channel_index(self, name: str) -> int:
        return channel_position(self.channels, name)

    def check_covers(self, area: tuple[float, float, float, float]) -> None:
        """Raise if the grid does not contain the rectangle (x_min, x_max, y_min, y_max)."""
        require_covers(self.bounds, area, "the grid covers", tol=1e-6)

    def to(self, device: torch.device | str) -> FlowField:
        """A copy on another device (the same object if already there)."""
        if torch.device(device) == self.device:
            return self
        return FlowField(
            self.data.to(device), self.channels, self.x0, self.y0, self.dx, self.dy, self.dt, self.attrs, self.compile
        )

    # ----------------------------------------------------------------- sampling
    def sample(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """All loaded channels at the points (x, y, t), any common shape S → (*S, C).

        Points outside the grid take the value at the nearest grid edge; time wraps around `period`.
        """
        if not (x.shape == y.shape == t.shape):
            x, y, t = torch.broadcast_tensors(x, y, t)
        shape = x.shape
        dtype = self.data.dtype
        if x.dim() != 1:
            x, y, t = x.reshape(-1), y.reshape(-1), t.reshape(-1)
        if x.dtype != dtype:
            x, y, t = x.to(dtype), y.to(dtype), t.to(dtype)
        kernel = _get_compiled_kernel() if self.compile else _sample_kernel
        out = kernel(self.data, x, y, t, self.x0, self.y0, 1.0 / self.dx, 1.0 / self.dy, 1.0 / self.dt)
        return out if len(shape) == 1 else out.view(*shape, len(self.channels))

    def sample_dict(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> dict[str, torch.Tensor]:
        """Like `sample`, as {channel: (*S,) tensor}."""
        values = self.sample(x, y, t)
        return {c: values[..., k] for k, c in enumerate(self.channels)}

    def snapshot(self, channel: str, t: float) -> torch.Tensor:
        """One channel on the whole grid at time t (linear in periodic time), (ny, nx); for plots."""
        k = self.channel_index(channel)
        ft = (t / self.dt) % self.n_t
        i0 = int(np.floor(ft)) % self.n_t
        w = ft - np.floor(ft)
        a, b = self.data[i0, ..., k], self.data[(i0 + 1) % self.n_t, ..., k]
        return a + w * (b - a)

    def __repr__(self) -> str:
        ny, nx = self.shape
        return (
            f"FlowField(channels={self.channels}, grid={nx}x{ny} at dx={self.dx:g}, n_t={self.n_t}, "
            f"period={self.period:.4f}, bounds={tuple(round(b, 4) for b in self.bounds)}, device={self.device})"
        )
