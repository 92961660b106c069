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
    return {"re": 400.0, "shedding_period": period}


def _write_small(path, n_t=6, ny=14, nx=18, x0=-2.5, y0=-6.5, dx=1.0, period=4.5, **overrides):
    rng = np.random.default_rng(0)
    fields = {k: rng.standard_normal((n_t, ny, nx)).astype(np.float32) for k in ("u", "v", "omega", "p")}
    fields.update(overrides.pop("fields", {}))
    attrs = {**_attrs(period), **overrides.pop("attrs", {})}
    return write_dataset(path, fields, x0, y0, dx, dx, period / n_t, attrs)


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


def _analytic(x, y, t, period=4.0):
    w = 2 * math.pi / period
    u = torch.sin(x) * torch.cos(y) * torch.cos(w * t) + 1.0
    v = -torch.cos(x) * torch.sin(y) * torch.cos(w * t)
    return {"u": u, "v": v, "omega": 2 * torch.sin(x) * torch.sin(y) * torch.cos(w * t)}


def _flow(nx, ny, n_t=32, compile=False):
    return FlowField.from_function(_analytic, (-2.0, 14.0), (-6.0, 6.0), (ny, nx), period=4.0, n_t=n_t, compile=compile)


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
    u = np.broadcast_to(np.sin(0.5 * xx) * np.cos(0.5 * yy), (n_t, ny, nx))
    v = np.broadcast_to(np.cos(0.5 * xx) * np.sin(0.3 * yy), (n_t, ny, nx))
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
            0.5 * torch.cos(0.5 * px) * torch.cos(0.5 * py),
            -0.5 * torch.sin(0.5 * px) * torch.sin(0.5 * py),
            -0.5 * torch.sin(0.5 * px) * torch.sin(0.3 * py),
            0.3 * torch.cos(0.5 * px) * torch.cos(0.3 * py),
        ],
        dim=-1,
    ).double()
    torch.testing.assert_close(got, want, atol=3e-3, rtol=0)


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
