"""The time-to-reach solver on problems with known answers (spec: shared/spec/planner.md, "Validate ...").

Default resolution for these checks: Δx = 0.05 D with the second-order scheme; each case must be within 1 %.
"""

from __future__ import annotations

import math

import pytest
import torch

from navrl.planning.analytic import (
    GAUSSIAN_VORTEX_GLOBAL,
    azimuthal_vortex,
    betts_linear_shear,
    gaussian_vortex,
    solid_body_rotation,
    uniform_current,
)
from navrl.planning.geometry import Disk, Grid
from navrl.planning.rollout import extract_path
from navrl.planning.scheme import eno2_diffs, first_order_diffs, min_directional_derivative, pad_with
from navrl.planning.time_to_reach import TimeToReach, solve_time_to_reach, uniform_current_arrival

H = 0.05  # default test resolution
TOL = 0.01


pytestmark = pytest.mark.usefixtures("one_thread")


def solve_case(case, h: float = H, order: int = 2, obstacles=(), needed=True) -> TimeToReach:
    grid = Grid.from_spacing(case.area, h)
    need = None
    if needed:
        xx, yy = grid.mesh(torch.float64)
        need = torch.zeros(grid.shape, dtype=torch.bool)
        for xs, ys in case.starts:
            need |= torch.hypot(xx - xs, yy - ys) <= 2 * h
    return solve_time_to_reach(case.velocity, case.target, grid, obstacles, speed=case.speed, steady=case.steady,
                               period=case.period, max_trip=case.max_trip, order=order, n_store=16, needed=need,
                               progress=False)


def rel_errors(plan: TimeToReach, case, t: float = 0.0) -> list[float]:
    out = []
    for xs, ys in case.starts:
        ref = case.reference(xs, ys)
        val = float(plan.value(torch.tensor(xs), torch.tensor(ys), t))
        out.append((val - ref) / ref)
    return out


@pytest.fixture(scope="module")
def uniform_solves():
    case = uniform_current()
    return case, solve_case(case, 0.1), solve_case(case, H)


@pytest.fixture(scope="module")
def betts_solves():
    case = betts_linear_shear()
    return case, solve_case(case, 0.1), solve_case(case, H)


# ----------------------------------------------------------------------------- the numerical Hamiltonian
def test_min_directional_derivative_is_the_exact_minimum_over_headings():
    g = torch.Generator().manual_seed(0)
    n = 2000
    u, v = 2 * torch.randn(n, generator=g, dtype=torch.float64), 2 * torch.randn(n, generator=g, dtype=torch.float64)
    d = [3 * torch.randn(n, generator=g, dtype=torch.float64) for _ in range(4)]
    speed = 0.8
    got = min_directional_derivative(u, v, speed, *d)
    th = torch.linspace(0, 2 * math.pi, 20001, dtype=torch.float64)[:-1]
    cx = u[:, None] + speed * torch.cos(th)
    cy = v[:, None] + speed * torch.sin(th)
    up = cx * torch.where(cx > 0, d[0][:, None], d[1][:, None]) + cy * torch.where(cy > 0, d[2][:, None], d[3][:, None])
    brute = up.min(dim=1).values
    assert torch.all(got <= brute + 1e-9)  # every candidate is a real heading's value
    # ... and the candidates contain the minimiser: the brute force can only miss it by a sampling step times the
    # bracket's slope in θ (the minimum may sit on a kink where the upwind side switches)
    slope = speed * sum(x.abs() for x in d)
    assert torch.all(brute - got <= slope * (th[1] - th[0]))
    assert float((brute - got).median()) < 1e-6


def test_scheme_differences_are_exact_on_linear_and_quadratic_data():
    grid = Grid.from_spacing((0.0, 1.0, 0.0, 1.0), 0.1)
    xx, yy = grid.mesh(torch.float64)
    lin = 2.0 * xx - 3.0 * yy
    for diffs in (first_order_diffs(pad_with(lin, 1, 0.0), 1, grid.dx, grid.dy), eno2_diffs(pad_with(lin, 2, 0.0),
                                                                                             grid.dx, grid.dy)):
        inner = (slice(2, -2), slice(2, -2))
        for d, exact in zip(diffs, (2.0, 2.0, -3.0, -3.0), strict=True):
            assert torch.allclose(d[inner], torch.full_like(d[inner], exact))
    quad = xx**2
    dxp, dxm, _, _ = eno2_diffs(pad_with(quad, 2, 0.0), grid.dx, grid.dy)
    inner = (slice(2, -2), slice(2, -2))
    assert torch.allclose(dxp[inner], 2 * xx[inner], atol=1e-9)  # second order: exact on quadratics
    assert torch.allclose(dxm[inner], 2 * xx[inner], atol=1e-9)


def test_uniform_current_arrival_matches_brute_force():
    g = torch.Generator().manual_seed(1)
    d = 3 * torch.randn(500, 2, generator=g, dtype=torch.float64)
    w = 0.7 * torch.randn(500, 2, generator=g, dtype=torch.float64)
    speed, radius = 0.8, 0.1
    t = uniform_current_arrival(d[:, 0], d[:, 1], w[:, 0], w[:, 1], speed, radius)
    ts = torch.linspace(0, 60, 600001, dtype=torch.float64)
    for k in range(0, 500, 25):
        gap = torch.hypot(d[k, 0] - w[k, 0] * ts, d[k, 1] - w[k, 1] * ts) - (speed * ts + radius)
        hit = torch.nonzero(gap <= 0)
        if hit.numel() == 0:
            assert math.isinf(float(t[k])) or float(t[k]) > 60
        else:
            assert abs(float(t[k]) - float(ts[hit[0, 0]])) < 2e-4


# ----------------------------------------------------------------------------- cases with known answers
def test_uniform_current_closed_form(uniform_solves):
    case, _, fine = uniform_solves
    errs = rel_errors(fine, case)
    assert max(abs(e) for e in errs) < TOL, errs


def test_betts_linear_shear(betts_solves):
    case, _, fine = betts_solves
    (err,) = rel_errors(fine, case)
    assert abs(err) < TOL, err
    # the feedback path realises the optimum: its arrival time is that of a real trajectory
    path = extract_path(fine, case.velocity, torch.tensor([case.starts[0]]), 0.0, dt=0.005, max_time=8.0)
    assert float(path["arrival"][0]) == pytest.approx(case.reference(*case.starts[0]), rel=TOL)


def test_gaussian_vortex_global_and_published_local_optimum():
    case = gaussian_vortex()
    plan = solve_case(case)
    val = float(plan.value(torch.tensor(-2.0), torch.tensor(0.0), 0.0))
    assert abs(val / GAUSSIAN_VORTEX_GLOBAL - 1) < TOL, val
    # a thin wall from the vortex centre to the top edge forbids the route over the top; what is left is the
    # route below the vortex, whose optimum is Bryson & Ho's published t_f = 3.682
    def wall(x, y):
        return (x.abs() < 0.06) & (y > 0.0)

    val_below = float(solve_case(case, obstacles=(wall,)).value(torch.tensor(-2.0), torch.tensor(0.0), 0.0))
    assert abs(val_below / case.extra["published_local"] - 1) < TOL, val_below


def test_azimuthal_vortex_radial_time_at_every_phase():
    case = azimuthal_vortex()
    plan = solve_case(case)
    assert plan.period == pytest.approx(case.period)
    for t in (0.0, 0.5, 1.3):
        errs = rel_errors(plan, case, t)
        assert max(abs(e) for e in errs) < TOL, (t, errs)


def test_solid_body_rotation():
    case = solid_body_rotation()
    errs = rel_errors(solve_case(case), case)
    assert max(abs(e) for e in errs) < TOL, errs


def test_grid_refinement_reduces_the_error(betts_solves, uniform_solves):
    for case, coarse, fine in (betts_solves, uniform_solves):
        e_coarse = max(abs(x) for x in rel_errors(coarse, case))
        e_fine = max(abs(x) for x in rel_errors(fine, case))
        assert e_fine < 0.75 * e_coarse, (case.name, e_coarse, e_fine)


def test_first_order_scheme_is_less_accurate_but_within_bounds(uniform_solves):
    case, _, fine = uniform_solves
    e1 = max(abs(x) for x in rel_errors(solve_case(case, order=1), case))
    e2 = max(abs(x) for x in rel_errors(fine, case))
    assert e2 < e1 < 0.05


# ----------------------------------------------------------------------------- obstacles, targets, bookkeeping
def test_wall_is_walked_around_not_through():
    """Still water, a wall x ∈ [−0.05, 0.05], y ≥ −1: the shortest way from (−1, 0) to (1, 0) rounds its end."""
    grid = Grid.from_spacing((-2.0, 2.0, -2.0, 2.0), H)

    def still(x, y, t):
        return torch.zeros_like(x), torch.zeros_like(x)

    def wall(x, y):
        return (x.abs() <= 0.05) & (y >= -1.0)

    plan = solve_time_to_reach(still, Disk(1.0, 0.0, 0.0), grid, (wall,), speed=1.0, steady=True, max_trip=8.0,
                               progress=False)
    val = float(plan.value(torch.tensor(-1.0), torch.tensor(0.0), 0.0))
    # on the grid the wall's edge lies somewhere between its blocked nodes and the first free ones, so the answer
    # lies between the path around the thin wall and the path around the wall grown by one cell
    thin = 2 * math.hypot(0.95, 1.0) + 0.1
    thick = 2 * math.hypot(0.95 - H, 1.0 + H) + 0.1 + 2 * H
    assert thin < val < thick * 1.01
    assert math.isinf(float(plan.value(torch.tensor(0.0), torch.tensor(0.5), 0.0)))  # inside the wall


def test_disk_target_and_area_edges():
    """Radius > 0: T = (r − ρ)/F in still water; a current faster than the swimmer sweeps the far side out."""
    grid = Grid.from_spacing((-2.0, 2.0, -2.0, 2.0), H)

    def still(x, y, t):
        return torch.zeros_like(x), torch.zeros_like(x)

    plan = solve_time_to_reach(still, Disk(0.0, 0.0, 0.5), grid, speed=0.8, steady=True, max_trip=6.0,
                               progress=False)
    val = plan.value(torch.tensor([1.5, 0.0, 1.0]), torch.tensor([0.0, -1.2, 1.0]), 0.0)
    ref = (torch.tensor([1.5, 1.2, math.sqrt(2)]) - 0.5) / 0.8
    assert torch.allclose(val, ref, rtol=TOL)
    assert float(plan.value(torch.tensor(0.2), torch.tensor(0.1), 0.0)) == 0.0

    def fast(x, y, t):
        return torch.full_like(x, 1.0), torch.zeros_like(x)

    swept = solve_time_to_reach(fast, Disk(0.0, 0.0, 0.1), grid, speed=0.8, steady=True, max_trip=6.0,
                                progress=False)
    assert math.isinf(float(swept.value(torch.tensor(1.0), torch.tensor(0.0), 0.0)))  # downstream: never
    assert float(swept.value(torch.tensor(-1.0), torch.tensor(0.0), 0.0)) == pytest.approx(0.9 / 1.8, rel=TOL)


def test_periodic_solve_stores_one_period_and_wraps(tmp_path):
    case = azimuthal_vortex()
    plan = solve_case(case, h=0.1)
    assert plan.values.shape[0] == 16 and plan.period == pytest.approx(2.0)
    x, y = torch.tensor([1.0, -0.5]), torch.tensor([0.3, 0.8])
    assert torch.allclose(plan.value(x, y, 0.37), plan.value(x, y, 0.37 + 3 * 2.0))
    path = tmp_path / "plan.pt"
    plan.save(path)
    back = TimeToReach.load(path)
    assert torch.equal(back.values, plan.values) and back.grid == plan.grid and back.axis == plan.axis
    gx, gy = back.gradient(x, y, 0.2)
    assert torch.all(torch.isfinite(gx)) and torch.all(torch.isfinite(gy))


def test_bad_inputs_are_refused():
    case = uniform_current()
    grid = Grid.from_spacing(case.area, 0.1)
    with pytest.raises(ValueError, match="order"):
        solve_time_to_reach(case.velocity, case.target, grid, steady=True, order=3, progress=False)
    with pytest.raises(ValueError, match="outside the grid"):
        solve_time_to_reach(case.velocity, Disk(10.0, 0.0, 0.1), grid, steady=True, progress=False)
    with pytest.raises(ValueError, match="window"):
        solve_time_to_reach(case.velocity, case.target, grid, progress=False)  # neither steady nor periodic
    with pytest.raises(ValueError, match="blocked"):
        solve_time_to_reach(case.velocity, case.target, grid, (lambda x, y: torch.ones_like(x, dtype=torch.bool),),
                            steady=True, progress=False)
    with pytest.raises(TypeError):
        solve_time_to_reach(42, case.target, grid, steady=True, progress=False)
    with pytest.raises(ValueError, match="NaN"):
        solve_time_to_reach(lambda x, y, t: (x * float("nan"), y), case.target, grid, steady=True, progress=False)


def test_finite_window_mode_matches_steady_solution():
    """A non-periodic callable over an explicit window gives the same T as the steady solve of the same flow."""
    case = uniform_current()
    grid = Grid.from_spacing(case.area, 0.1)
    steady = solve_time_to_reach(case.velocity, case.target, grid, speed=case.speed, steady=True, max_trip=6.0,
                                 progress=False)
    window = solve_time_to_reach(case.velocity, case.target, grid, speed=case.speed, window=1.0, n_store=3,
                                 max_trip=6.0, progress=False)
    assert window.values.shape[0] == 3 and window.period is None
    x, y = torch.tensor([2.0, -1.0]), torch.tensor([1.5, 2.5])
    for t in (0.0, 0.5, 1.0):
        assert torch.allclose(window.value(x, y, t), steady.value(x, y, 0.0), rtol=2e-3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_same_answer_on_cuda():
    case = betts_linear_shear()
    cpu = solve_case(case, 0.1)
    grid = Grid.from_spacing(case.area, 0.1)
    gpu = solve_time_to_reach(case.velocity, case.target, grid, speed=case.speed, steady=True,
                              max_trip=case.max_trip, device="cuda", progress=False)
    v = float(gpu.value(torch.tensor(3.5, device="cuda"), torch.tensor(-1.8, device="cuda"), 0.0))
    assert v == pytest.approx(float(cpu.value(torch.tensor(3.5), torch.tensor(-1.8), 0.0)), rel=1e-3)
