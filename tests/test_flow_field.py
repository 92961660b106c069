"""FlowField: schema checks on real HDF5 files, sampling exactness, periodicity and convergence order."""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
import torch

from envs.flow.field import FlowField, FlowFieldError, default_dataset_path, write_dataset
from envs.navigation.config import NavigationConfig

NAVIGATION_AREA = NavigationConfig().area  # the task's area, defined once in the navigation config


def _attrs(period: float) -> dict:
    return {"re": 400.0, "u_inf": 1.0, "shedding_period": period}


def _wake_like(n_t, ny, nx, x0, y0, dx):
    """A uniform free stream U∞ = 1 plus a travelling divergence-free perturbation (stream function
    ψ = 0.1 sin(x − c t) sin(y)), with random ω and p: what the load's physical checks accept."""
    x = x0 + np.arange(nx) * dx
    y = y0 + np.arange(ny) * dx
    phase = 2 * np.pi * np.arange(n_t)[:, None, None] / n_t
    xx, yy = x[None, None, :] - phase, y[None, :, None]
    u = 1.0 + 0.1 * np.sin(xx) * np.cos(yy)  # ψ_y
    v = -0.1 * np.cos(xx) * np.sin(yy)  # −ψ_x
    rng = np.random.default_rng(0)
    return {"u": u, "v": v, **{k: rng.standard_normal((n_t, ny, nx)) for k in ("omega", "p")}}


def _write_small(path, n_t=6, ny=14, nx=18, x0=-2.5, y0=-6.5, dx=1.0, period=4.5, **overrides):
    fields = {k: a.astype(np.float32) for k, a in _wake_like(n_t, ny, nx, x0, y0, dx).items()}
    fields.update(overrides.pop("fields", {}))
    attrs = {**_attrs(period), **overrides.pop("attrs", {})}
    return write_dataset(path, fields, x0, y0, dx, dx, period / n_t, attrs, dtype=np.float32)


def test_round_trip_of_written_dataset(tmp_path):
    path = _write_small(tmp_path / "f.h5")
    flow = FlowField.load(path, channels=("u", "v", "omega", "p"))
    with h5py.File(path) as h5:
        u = np.asarray(h5["u"], dtype=np.float32)
    assert flow.shape == (14, 18) and flow.n_t == 6
    assert flow.period == pytest.approx(4.5)
    np.testing.assert_array_equal(flow.data[..., 0].numpy(), u)
    assert flow.bounds == pytest.approx((-2.5, 14.5, -6.5, 6.5))


def test_missing_file_says_how_to_generate(tmp_path):
    with pytest.raises(FileNotFoundError, match="python -m envs.flow.cfd"):
        FlowField.load(tmp_path / "nope.h5")


def test_not_hdf5(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("hello")
    with pytest.raises(FlowFieldError, match="not a readable HDF5"):
        FlowField.load(bad, area=None)


def test_missing_dataset_is_named(tmp_path):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path, "a") as h5:
        del h5["omega"]
    with pytest.raises(FlowFieldError, match="omega"):
        FlowField.load(path, area=None)
    # channels that do not need it still load
    FlowField.load(path, channels=("u", "v"), area=None)


def test_missing_attribute_is_named(tmp_path):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path, "a") as h5:
        del h5.attrs["dt_snapshot"]
    with pytest.raises(FlowFieldError, match="dt_snapshot"):
        FlowField.load(path, area=None)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_rejected(tmp_path, bad):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path, "a") as h5:
        v = h5["v"][...]
        v[2, 3, 4] = bad
        h5["v"][...] = v
    with pytest.raises(FlowFieldError, match="'v'.*NaN/Inf"):
        FlowField.load(path, area=None)


def test_grid_that_does_not_cover_the_area(tmp_path):
    path = _write_small(tmp_path / "f.h5", x0=0.0)  # starts downstream of the area's x = -2
    with pytest.raises(FlowFieldError, match="does not contain the requested area"):
        FlowField.load(path, area=NAVIGATION_AREA)


def test_inconsistent_period_rejected(tmp_path):
    path = _write_small(tmp_path / "f.h5", attrs={"shedding_period": 5.0})
    with pytest.raises(FlowFieldError, match="do not span"):
        FlowField.load(path, area=None)


def test_unknown_channel(tmp_path):
    path = _write_small(tmp_path / "f.h5")
    with pytest.raises(FlowFieldError, match="unknown channels"):
        FlowField.load(path, channels=("u", "speed"), area=None)


def _edit(path, **datasets):
    """Overwrite datasets (name -> array) or attributes (name -> value, with `attr_` prefix) of a written file."""
    with h5py.File(path, "a") as h5:
        for name, value in datasets.items():
            if name.startswith("attr_"):
                h5.attrs[name[5:]] = value
            else:
                del h5[name]
                h5.create_dataset(name, data=value)


def test_the_written_wake_like_fields_pass_the_physical_checks(tmp_path):
    """The positive case of the checks below: a consistent file loads (and so do the shipped and generated wakes,
    `test_packaged_dataset_is_valid`, `test_generated_wake_loads`)."""
    FlowField.load(_write_small(tmp_path / "f.h5"), area=None)


@pytest.mark.parametrize("axis, wrong, match", [
    ("x", lambda x: x + 0.5, r"'x'\[0\] = -2 disagrees with the stored origin and spacing"),
    ("y", lambda y: y * 1.01, "'y'.* disagrees with the stored origin and spacing"),
    ("x", lambda x: x[:-1], "'x' holds 17 x coordinates, the fields 18"),
])
def test_coordinates_that_disagree_with_origin_and_spacing_are_refused(tmp_path, axis, wrong, match):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path) as h5:
        values = h5[axis][...]
    _edit(path, **{axis: wrong(values)})
    with pytest.raises(FlowFieldError, match=match):
        FlowField.load(path, area=None)


@pytest.mark.parametrize("wrong, match", [
    (lambda t: t[::-1].copy(), "'t' is not strictly increasing"),
    (lambda t: t * 1.1, r"'t'\[5\] = .* disagrees with the stored origin and spacing"),
    (lambda t: np.concatenate([t[:2], t[3:4], t[2:3], t[4:]]), "'t' is not strictly increasing"),
])
def test_snapshot_times_out_of_order_or_off_the_interval_are_refused(tmp_path, wrong, match):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path) as h5:
        t = h5["t"][...]
    _edit(path, t=wrong(t))
    with pytest.raises(FlowFieldError, match=match):
        FlowField.load(path, area=None)


@pytest.mark.parametrize("name", ["re", "u_inf"])
@pytest.mark.parametrize("value, match", [
    (None, "missing attributes"), ("fast", "is 'fast', not a finite number"), (0.0, "it must be positive"),
    (-400.0, "it must be positive"), (np.nan, "not a finite number"),
])
def test_a_missing_non_numeric_or_non_positive_reynolds_number_or_free_stream_is_refused(tmp_path, name, value,
                                                                                         match):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path, "a") as h5:
        if value is None:
            del h5.attrs[name]
        else:
            h5.attrs[name] = value
    with pytest.raises(FlowFieldError, match=f"{name}.*{match}|{match}.*{name}"):
        FlowField.load(path, area=None)


@pytest.mark.parametrize("change, match", [
    (lambda f: {"u": 0.05 * f["u"], "v": 0.05 * f["v"]}, r"inflow side .* is 0.05 U∞"),  # lattice units
    (lambda f: {"u": -f["u"]}, r"inflow side .* is -1 U∞"),
    (lambda f: {"u": f["v"], "v": f["u"]}, r"inflow side"),
    (lambda f: {"v": -f["v"]}, r"∇·\(u, v\) is .* of the RMS velocity gradient"),
    (lambda f: {"v": np.roll(f["v"], 2, axis=0)}, r"∇·\(u, v\)"),  # v from other snapshots than u
])
def test_velocities_inconsistent_with_an_incompressible_wake_are_refused(tmp_path, change, match):
    path = _write_small(tmp_path / "f.h5")
    with h5py.File(path) as h5:
        fields = {k: h5[k][...] for k in ("u", "v")}
    _edit(path, **change(fields))
    with pytest.raises(FlowFieldError, match=match):
        FlowField.load(path, area=None)


def test_a_free_stream_attribute_that_disagrees_with_the_velocities_is_refused(tmp_path):
    path = _write_small(tmp_path / "f.h5", attrs={"u_inf": 20.0})  # e.g. the lattice speed's reciprocal
    with pytest.raises(FlowFieldError, match=r"is 0.05 U∞ \(u_inf = 20.0\)"):
        FlowField.load(path, area=None)


def _analytic(x, y, t, period=4.0):
    w = 2 * math.pi / period
    u = torch.sin(x) * torch.cos(y) * torch.cos(w * t) + 1.0
    v = -torch.cos(x) * torch.sin(y) * torch.cos(w * t)
    return {"u": u, "v": v, "omega": 2 * torch.sin(x) * torch.sin(y) * torch.cos(w * t)}


def _flow(nx, ny, n_t=32, compile=False):
    return FlowField.from_function(_analytic, (-2.0, 14.0), (-6.0, 6.0), (ny, nx), period=4.0, n_t=n_t, compile=compile)


@pytest.mark.numerics
def test_exact_on_grid_nodes_and_snapshot_times():
    flow = _flow(33, 25, n_t=8)
    xg, yg = flow.x_grid(), flow.y_grid()
    ti = torch.tensor([0, 3, 7])
    iy = torch.tensor([0, 11, 24])
    ix = torch.tensor([0, 17, 32])
    t = ti.double() * flow.dt
    got = flow.sample(xg[ix], yg[iy], t)
    want = flow.data[ti, iy, ix]
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


def test_time_is_periodic_and_linear_between_snapshots():
    flow = _flow(33, 25, n_t=8)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(100, generator=g) * 16 - 2
    y = torch.rand(100, generator=g) * 12 - 6
    t = torch.rand(100, generator=g) * 4
    a = flow.sample(x, y, t)
    torch.testing.assert_close(flow.sample(x, y, t + 3 * flow.period), a, atol=1e-4, rtol=0)
    torch.testing.assert_close(flow.sample(x, y, t - flow.period), a, atol=1e-4, rtol=0)
    # halfway between snapshots k and k+1 (wrapping from the last to the first) is their mean
    xg, yg = flow.x_grid()[5].expand(1), flow.y_grid()[7].expand(1)
    mid = flow.sample(xg, yg, torch.tensor([7.5 * flow.dt]))
    torch.testing.assert_close(mid[0], 0.5 * (flow.data[7, 7, 5] + flow.data[0, 7, 5]), atol=1e-5, rtol=0)


@pytest.mark.numerics
def test_bilinear_fields_are_reproduced_exactly():
    def fn(x, y, t):
        f = 0.3 + 0.2 * x - 0.1 * y + 0.05 * x * y
        return {"u": f, "v": -f, "omega": f * 0}

    flow = FlowField.from_function(fn, (-2.0, 14.0), (-6.0, 6.0), (13, 17), period=1.0, n_t=4)
    x = torch.linspace(-2, 14, 50)
    y = torch.linspace(-6, 6, 50)
    got = flow.sample(x, y, torch.zeros(50))[:, 0]
    torch.testing.assert_close(got, 0.3 + 0.2 * x - 0.1 * y + 0.05 * x * y, atol=1e-5, rtol=0)


def test_second_order_convergence_in_space():
    g = torch.Generator().manual_seed(2)
    x = torch.rand(2000, generator=g, dtype=torch.float64) * 15 - 1.5
    y = torch.rand(2000, generator=g, dtype=torch.float64) * 11 - 5.5
    t = torch.zeros(2000, dtype=torch.float64)
    exact = _analytic(x, y, t)["u"]
    errors = []
    for n in (41, 81, 161):
        flow = _flow(n, round((n - 1) * 12 / 16) + 1, n_t=4)
        errors.append((flow.sample(x, y, t)[:, 0].double() - exact).abs().max().item())
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(1.8 < p < 2.3 for p in orders), (errors, orders)


def test_points_outside_the_grid_are_clamped():
    flow = _flow(33, 25, n_t=4)
    inside = flow.sample(torch.tensor([14.0]), torch.tensor([6.0]), torch.tensor([0.0]))
    outside = flow.sample(torch.tensor([20.0]), torch.tensor([9.0]), torch.tensor([0.0]))
    torch.testing.assert_close(inside, outside)


def test_sample_keeps_batch_shape_and_dict_view():
    flow = _flow(33, 25, n_t=4)
    x = torch.zeros(3, 5)
    out = flow.sample(x, x, x)
    assert out.shape == (3, 5, 3)
    d = flow.sample_dict(x, x, x)
    assert set(d) == {"u", "v", "omega"} and d["u"].shape == (3, 5)


@pytest.mark.numerics
@pytest.mark.inductor
def test_compiled_kernel_matches_eager():
    eager, compiled = _flow(33, 25, n_t=8), _flow(33, 25, n_t=8, compile=True)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(4096, generator=g) * 16 - 2
    y = torch.rand(4096, generator=g) * 12 - 6
    t = torch.rand(4096, generator=g) * 40 - 10
    torch.testing.assert_close(compiled.sample(x, y, t), eager.sample(x, y, t), atol=1e-5, rtol=1e-5)


def test_gradient_channels_match_analytic_derivatives(tmp_path):
    nx, ny, n_t = 161, 121, 4
    x = np.linspace(-2.5, 14.5, nx)
    y = np.linspace(-6.5, 6.5, ny)
    xx, yy = np.meshgrid(x, y)
    # a free stream and a divergence-free perturbation: ψ = y + 0.5 sin(0.5 x) sin(0.3 y), u = ψ_y, v = −ψ_x
    u = np.broadcast_to(1.0 + 0.15 * np.sin(0.5 * xx) * np.cos(0.3 * yy), (n_t, ny, nx))
    v = np.broadcast_to(-0.25 * np.cos(0.5 * xx) * np.sin(0.3 * yy), (n_t, ny, nx))
    path = write_dataset(
        tmp_path / "g.h5",
        {"u": u, "v": v, "omega": u * 0},
        -2.5,
        -6.5,
        x[1] - x[0],
        y[1] - y[0],
        1.0,
        _attrs(4.0),
        dtype=np.float32,
    )
    flow = FlowField.load(path, channels=("dudx", "dudy", "dvdx", "dvdy"))
    px, py = torch.tensor([1.3, 7.7]), torch.tensor([-2.2, 3.1])
    got = flow.sample(px, py, torch.zeros(2)).double()
    want = torch.stack(
        [
            0.075 * torch.cos(0.5 * px) * torch.cos(0.3 * py),
            -0.045 * torch.sin(0.5 * px) * torch.sin(0.3 * py),
            0.125 * torch.sin(0.5 * px) * torch.sin(0.3 * py),
            -0.075 * torch.cos(0.5 * px) * torch.cos(0.3 * py),
        ],
        dim=-1,
    ).double()
    torch.testing.assert_close(got, want, atol=1e-3, rtol=0)


def test_packaged_dataset_is_valid():
    path = default_dataset_path()
    assert path.exists(), "the default dataset must ship with the package"
    assert path.stat().st_size <= 25 * 2**20
    flow = FlowField.load(channels=("u", "v", "omega", "p"))
    flow.check_covers(NAVIGATION_AREA)
    a = flow.attrs
    assert a["re"] == 400
    assert 0.213 <= a["strouhal"] <= 0.227
    assert flow.period == pytest.approx(a["shedding_period"] * a["n_periods"], rel=1e-9)
    assert torch.isfinite(flow.data).all()
    # free stream far upstream, zero velocity inside the cylinder
    far = flow.sample(torch.tensor([-2.0]), torch.tensor([5.5]), torch.tensor([0.0]))
    assert far[0, 0].item() == pytest.approx(1.0, abs=0.1)
    inside = flow.sample(torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([1.0]))
    assert abs(inside[0, 0].item()) < 1e-3 and abs(inside[0, 1].item()) < 1e-3
