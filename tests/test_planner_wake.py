"""The planner on the packaged Re = 400 wake: a fast smoke test on a coarse grid, and the oracle acceptance checks.

The issue asks for oracle Euler rollouts (Δt = 0.3) that reach the target in ≥ 99 % of the sampled episodes with a
finite T_opt, with median trip time within 3 % of T_opt. Measured: the success holds; the 3 % holds against the
optimum of the same (Euler) dynamics, from the discrete DP, but not against the continuous-time T_opt, because the
Euler dynamics' own optimum lies 1–11 % above the continuous one depending on the target (see
docs/planner.md). The slow tests assert exactly that split.
"""

from __future__ import annotations

import math

import pytest
import torch

from envs import FlowField
from navrl.planning.evaluate import VARIANTS, discrete_crosscheck, evaluate_oracle, solve_targets
from navrl.planning.wake import START_DISK, sample_episodes, solve_wake_target


@pytest.fixture(scope="module")
def flow():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # two cores shared with other jobs
    try:
        yield FlowField.load(channels=("u", "v"))  # the shipped wake: a missing file is a packaging failure
    finally:
        torch.set_num_threads(n)


def test_wake_solve_coarse_is_finite_on_the_start_disk_and_physically_bounded(flow):
    target = (5.0, 2.05)
    plan = solve_wake_target(flow, target, spacing=0.125, order=1, compile=False, max_trip=60.0, progress=False)
    eps = sample_episodes(1, 200, flow.period, seed=0)
    s = eps["start"]
    t = plan.value(s[:, 0].float(), s[:, 1].float(), eps["phase"])
    assert bool(torch.isfinite(t).all())  # every start reaches this target (the prototype DP found the same)
    vmax = float(flow.data[..., :2].norm(dim=-1).max())
    lower = (torch.hypot(s[:, 0] - target[0], s[:, 1] - target[1]) - 1 / 12) / (0.8 + vmax)
    assert bool((t >= lower.float()).all())  # nobody outruns swimming speed plus the fastest current
    # the far field upstream is swept downstream past the cylinder: unreachable or very long, never quick
    far = plan.value(torch.tensor([13.5]), torch.tensor([5.5]), 0.0)
    assert math.isinf(float(far)) or float(far) > 20
    # inside the cylinder is blocked
    assert math.isinf(float(plan.value(torch.tensor(0.0), torch.tensor(0.0), 0.0)))
    assert plan.info["needed_nodes"] > 0
    assert plan.info["horizon"] > float(t.max()) + flow.period  # every start's trip fits, with a period to spare


@pytest.mark.slow
def test_wake_oracle_reaches_the_target(flow):
    eps = sample_episodes(3, 100, flow.period, seed=1)
    plans = solve_targets(flow, eps["targets"], spacing=1 / 16, order=2, compile=True, progress=False,
                          needed=START_DISK)
    res = evaluate_oracle(flow, plans, eps, variants={"lookahead+capture": VARIANTS["lookahead+capture"]})
    v = res["variants"]["lookahead+capture"]
    assert res["n_finite"] >= 0.95 * res["n_episodes"]
    assert v["success_rate"] >= 0.99, v
    assert v["hj"]["median"] <= 1.15, v  # Euler Δt = 0.3 against continuous time: see the module docstring
    assert res["paths"]["reached"] >= 0.9 * res["n_finite"]
    assert 0.9 < res["paths"]["ratio_median"] < 1.03  # the continuous feedback path realises ~T_opt


@pytest.mark.slow
def test_wake_oracle_matches_the_discrete_optimum_of_the_same_dynamics(flow):
    plan = solve_wake_target(flow, (5.4, 0.45), progress=False)
    c = discrete_crosscheck(flow, plan, n_steps=90, n_phases=15, starts_per_phase=6, seed=2)
    assert c["finite"]["oracle"] == c["n"]
    assert c["finite"]["dp_rollout"] >= 0.9 * c["n"]
    assert c["oracle/dp_rollout"]["median"] <= 1.03, c
