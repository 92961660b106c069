"""Oracle policy, environment-faithful Euler rollouts, continuous paths and the discrete DP, on analytic flows."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from navrl.planning.discrete import solve_discrete
from navrl.planning.geometry import Disk, Grid
from navrl.planning.oracle import OracleHeading, oracle_policy
from navrl.planning.rollout import HIT_OBSTACLE, LEFT_AREA, RUNNING, SUCCESS, euler_rollout, extract_path
from navrl.planning.time_to_reach import solve_time_to_reach
from navrl.planning.wake import sample_episodes

AREA = (-2.0, 4.0, -2.0, 3.0)
W = (0.3, 0.15)
F = 0.8
RHO = 1.0 / 12.0
DT = 0.3


pytestmark = pytest.mark.usefixtures("one_thread")


def current(x, y, t):
    return torch.full_like(x, W[0]), torch.full_like(x, W[1])


def disk_time(xs: float, ys: float, target: tuple[float, float]) -> float:
    """Continuous least time to the disk in the uniform current: first t with |d − w t| = F t + ρ."""
    dx, dy = target[0] - xs, target[1] - ys
    a = F * F - W[0] ** 2 - W[1] ** 2
    b = dx * W[0] + dy * W[1] + F * RHO
    c = dx * dx + dy * dy - RHO * RHO
    return (-b + math.sqrt(b * b + a * c)) / a


@pytest.fixture(scope="module")
def plans():
    grid = Grid.from_spacing(AREA, 0.05)
    return [solve_time_to_reach(current, Disk(tx, ty, RHO), grid, speed=F, steady=True, max_trip=10.0,
                                progress=False) for tx, ty in ((2.5, 2.0), (0.0, 2.2))]


def test_gradient_heading_is_the_analytic_optimal_heading(plans):
    """In a uniform current the optimal path is straight: ground velocity along d, so F h = d/T − w."""
    plan = plans[0]
    xs = torch.tensor([-1.0, 0.0, 1.5])
    ys = torch.tensor([-1.0, 0.5, -1.5])
    got = plan.heading(xs, ys, 0.0)
    for k in range(3):
        t = disk_time(float(xs[k]), float(ys[k]), plan.target.center)
        dx, dy = plan.target.x - float(xs[k]), plan.target.y - float(ys[k])
        # the reachable disk (centre x + w t, radius F t) first touches the target disk on the line of centres
        want = math.atan2(dy - W[1] * t, dx - W[0] * t)
        assert abs(math.remainder(float(got[k]) - want, 2 * math.pi)) < 0.02


def test_tensordict_policy_keys_shapes_and_routing(plans):
    policy = oracle_policy(plans, current, mode="gradient", capture_dt=None)
    b = 7
    pos = torch.tensor([[-1.0, -1.0]]).repeat(b, 1)
    targets = torch.tensor([[2.5, 2.0], [0.0, 2.2]])[torch.arange(b) % 2]
    td = TensorDict({"position": pos, "target": targets, "time": torch.zeros(b, 1)}, batch_size=[b])
    out = policy(td)
    assert out["action"].shape == (b, 1)
    one = OracleHeading(plans[:1], current, mode="gradient", capture_dt=None)
    two = OracleHeading(plans[1:], current, mode="gradient", capture_dt=None)
    a0, a1 = one(pos[:1], targets[:1], torch.zeros(1, 1)), two(pos[1:2], targets[1:2], torch.zeros(1, 1))
    assert torch.allclose(out["action"][0], a0[0]) and torch.allclose(out["action"][1], a1[0])
    assert not torch.allclose(a0, a1)  # different targets, different headings
    nested = TensorDict({"position": pos.view(7, 1, 2), "target": targets.view(7, 1, 2),
                         "time": torch.zeros(7, 1, 1)}, batch_size=[7, 1])
    assert policy(nested)["action"].shape == (7, 1, 1)
    with pytest.raises(ValueError, match="matches none"):
        policy(TensorDict({"position": pos, "target": targets + 0.5, "time": torch.zeros(b, 1)}, batch_size=[b]))
    with pytest.raises(ValueError, match="need the flow"):
        OracleHeading(plans, None, mode="lookahead")


@pytest.mark.parametrize("mode", ["gradient", "lookahead"])
def test_oracle_euler_rollouts_reach_the_target_near_the_discrete_optimum(plans, mode):
    """Uniform current: the discrete optimum is the first n with |d − nΔt w| < nΔt F + ρ (straight steps)."""
    plan = plans[0]
    g = torch.Generator().manual_seed(0)
    n = 64
    start = torch.stack([-1.5 + 2.5 * torch.rand(n, generator=g), -1.5 + 1.5 * torch.rand(n, generator=g)], -1)
    target = torch.tensor(plan.target.center).expand(n, 2)
    res = euler_rollout(OracleHeading([plan], current, mode=mode).heading, current, start, target, 0.0,
                        max_steps=100, area=AREA, obstacles=())
    assert bool(res.success.all())
    d = target - start
    steps = torch.arange(1, 101, dtype=torch.float64)
    gap = torch.linalg.vector_norm(d[:, None, :].double() - steps[None, :, None] * DT * torch.tensor(W), dim=-1)
    n_opt = torch.argmax((gap < steps * DT * F + RHO).int(), dim=1) + 1
    assert torch.all(res.steps >= n_opt)  # nothing beats the discrete optimum
    # the continuous heading aims at the disk without regard to where the steps fall; the lookahead does
    excess = float((res.steps - n_opt).float().mean())
    assert excess < (1.0 if mode == "gradient" else 0.3), excess


def test_euler_rollout_follows_the_task_rules():
    def flow(x, y, t):
        return torch.full_like(x, 1.0), torch.zeros_like(x)

    start = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [13.9, 0.0], [2.0, 5.9], [5.0, 2.05 - 0.3 * 1.8]])
    target = torch.tensor([[5.0, 2.05]]).expand(5, 2)

    def policy(p, tgt, t):  # swim along +x except the last swimmer, which swims to its target upward
        th = torch.zeros(p.shape[0])
        th[-1] = math.pi / 2
        return th

    def flow_last(x, y, t):
        u, v = flow(x, y, t)
        return torch.where(x == 5.0, torch.zeros_like(u), u), v

    res = euler_rollout(policy, flow_last, start, target, 0.0, max_steps=10, record=True)
    assert int(res.status[0]) == RUNNING and int(res.steps[0]) == 10  # 1 + 10 × 0.54 = 6.4: truncated
    assert int(res.status[1]) == HIT_OBSTACLE and int(res.steps[1]) == 1  # −1 + 0.54 = −0.46: in the cylinder
    assert int(res.status[2]) == LEFT_AREA and int(res.steps[2]) == 1
    assert int(res.status[3]) == RUNNING  # along the top edge, inside the area
    assert int(res.status[4]) == SUCCESS and int(res.steps[4]) == 2
    assert float(res.trip_time[4]) == pytest.approx(0.6) and math.isinf(float(res.trip_time[0]))
    assert res.positions.shape == (11, 5, 2)
    assert torch.allclose(res.positions[-1, 1], res.positions[2, 1])  # frozen after its terminal step


def test_continuous_path_is_straight_and_on_time(plans):
    plan = plans[0]
    start = torch.tensor([[-1.0, -1.0], [1.0, -1.5]])
    out = extract_path(plan, current, start, 0.0, dt=0.01)
    assert bool((out["status"] == SUCCESS).all())
    for k in range(2):
        ref = disk_time(float(start[k, 0]), float(start[k, 1]), plan.target.center)
        assert float(out["arrival"][k]) == pytest.approx(ref, rel=5e-3)
    p = out["path"][:, 0]
    p = p[: int(out["arrival"][0] / 0.01)]
    d = p - p[0]
    line = d[-1] / torch.linalg.vector_norm(d[-1])
    off = (d[:, 0] * line[1] - d[:, 1] * line[0]).abs().max()
    assert float(off) < 0.02


def test_discrete_dp_matches_the_uniform_current_discrete_optimum():
    grid = Grid.from_spacing(AREA, 0.05)
    tgt = Disk(2.5, 2.0, RHO)
    dp = solve_discrete(current, tgt, grid, t0=0.0, dt=DT, speed=F, n_steps=40, n_headings=64, progress=False)
    g = torch.Generator().manual_seed(2)
    n = 40
    start = torch.stack([-1.5 + 2.5 * torch.rand(n, generator=g), -1.5 + 1.5 * torch.rand(n, generator=g)], -1)
    d = torch.tensor(tgt.center) - start
    steps = torch.arange(1, 41, dtype=torch.float64)
    gap = torch.linalg.vector_norm(d[:, None, :].double() - steps[None, :, None] * DT * torch.tensor(W), dim=-1)
    n_opt = torch.argmax((gap < steps * DT * F + RHO).int(), dim=1) + 1
    got = dp.value(start[:, 0], start[:, 1], 0) / DT
    assert float((got.round() - n_opt).abs().max()) <= 1  # grid + heading quantisation: at most one step
    assert float((got.round() == n_opt).float().mean()) > 0.8
    res = euler_rollout(dp.policy, current, start, torch.tensor(tgt.center).expand(n, 2), 0.0, max_steps=39,
                        area=AREA, obstacles=())
    assert bool(res.success.all()) and torch.all(res.steps >= n_opt)


def test_episode_sampling_is_seeded_and_inside_the_disks():
    a = sample_episodes(3, 50, 4.47, seed=5)
    b = sample_episodes(3, 50, 4.47, seed=5)
    c = sample_episodes(3, 50, 4.47, seed=6)
    assert all(torch.equal(a[k], b[k]) for k in a) and not torch.equal(a["start"], c["start"])
    assert torch.all(torch.hypot(a["start"][:, 0] - 5.0, a["start"][:, 1] + 2.05) <= 2.0)
    assert torch.all(torch.hypot(a["targets"][:, 0] - 5.0, a["targets"][:, 1] - 2.05) <= 2.0)
    assert torch.all((a["phase"] >= 0) & (a["phase"] < 4.47))
    assert torch.equal(a["target"], a["targets"][a["plan"]])
