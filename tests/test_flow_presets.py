"""The task independent of the cylinder: flow presets, the analytic double gyre, the cylinder's recorded episodes."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import pytest
import torch
from cylinder_episodes import ATOL, RECORD, RTOL, rollout  # tests/ is on sys.path (pytest prepends it)
from torchrl.envs.utils import check_env_specs

import envs  # noqa: F401  (registers the gymnasium ids)
from envs.flow.analytic import ANALYTIC_CHANNELS, DoubleGyre
from envs.flow.field import FlowFieldError
from envs.navigation import TASKS, NavigationEnv, task_preset
from envs.navigation.flows import build_flow, velocity_scale


@pytest.mark.numerics
@pytest.mark.parametrize("case", json.loads(RECORD.read_text()))
def test_cylinder_presets_give_the_recorded_episodes(case):
    """Rollouts of the cylinder presets reproduce the record written from the env before the task took its flow as
    a parameter (commit 63390f3): every finished episode's step, swimmer, outcome and length exactly; the per-step
    means of reward, position, observation and time to RTOL = 1e-4, ATOL = 1e-5 (tests/cylinder_episodes.py says
    why that tolerance holds on any CPU)."""
    task, sensors = case.split("/")
    want, got = json.loads(RECORD.read_text())[case], rollout(task, sensors)
    assert got["finished_episodes"] == want["finished_episodes"]
    assert got["episodes"] == want["episodes"]
    for key, ref in want["means"].items():
        torch.testing.assert_close(torch.tensor(got["means"][key], dtype=torch.float64),
                                   torch.tensor(ref, dtype=torch.float64), rtol=RTOL, atol=ATOL, msg=key)


def _points(n=4000, length=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, generator=g, dtype=torch.float64) * 2 * length).requires_grad_()
    y = (torch.rand(n, generator=g, dtype=torch.float64) * length).requires_grad_()
    t = torch.rand(n, generator=g, dtype=torch.float64) * 3.0
    return x, y, t


@pytest.mark.parametrize("length", [1.0, 2.5])
def test_double_gyre_velocity_is_the_stream_function_curl_and_divergence_free(length):
    gyre = DoubleGyre.for_swimmer(1.3, length=length, channels=ANALYTIC_CHANNELS)
    x, y, t = _points(length=length)
    d = gyre.evaluate(x, y, t)
    # ψ = A sin(π f) sin(π y/L), f = a (x/L)² + b x/L, a = ε sin ωt, b = 1 − 2ε sin ωt: u = −ψ_y, v = ψ_x
    s = torch.sin(gyre.frequency * t)
    a, b = gyre.epsilon * s, 1 - 2 * gyre.epsilon * s
    f = a * (x / length) ** 2 + b * x / length
    psi = gyre.amplitude * torch.sin(math.pi * f) * torch.sin(math.pi * y / length)
    psi_x, psi_y = torch.autograd.grad(psi.sum(), (x, y))
    torch.testing.assert_close(d["u"], -psi_y, rtol=0, atol=1e-13)
    torch.testing.assert_close(d["v"], psi_x, rtol=0, atol=1e-13)
    u_x, u_y = torch.autograd.grad(d["u"].sum(), (x, y), retain_graph=True)
    v_x, v_y = torch.autograd.grad(d["v"].sum(), (x, y), retain_graph=True)
    for name, exact in (("dudx", u_x), ("dudy", u_y), ("dvdx", v_x), ("dvdy", v_y), ("omega", v_x - u_y)):
        torch.testing.assert_close(d[name], exact, rtol=0, atol=1e-12)
    assert float((d["dudx"] + d["dvdy"]).detach().abs().max()) < 1e-12  # divergence-free to round-off


def test_double_gyre_matches_the_published_numbers_and_its_walls_are_streamlines():
    gyre = DoubleGyre.for_swimmer(1.0)
    assert gyre.amplitude == pytest.approx(2 / 3) and gyre.epsilon == 0.3
    assert gyre.frequency == pytest.approx(20 * math.pi / 3) and gyre.period == pytest.approx(0.3)
    assert gyre.bounds == (0.0, 2.0, 0.0, 1.0)
    s = torch.linspace(0, 1, 101, dtype=torch.float64)
    t = torch.full_like(s, 0.07)
    walls = ((torch.zeros_like(s), s, "u"), (2 + 0 * s, s, "u"), (2 * s, 0 * s, "v"), (2 * s, 1 + 0 * s, "v"))
    for x, y, normal in walls:
        assert float(gyre.evaluate(x, y, t)[normal].abs().max()) < 1e-12
    # float32 points are evaluated in float32 (the env's state) and agree with float64 to float32 precision
    x, y, t = (c.detach() for c in _points(256))
    torch.testing.assert_close(gyre.sample(x.float(), y.float(), t.float()), gyre.sample(x, y, t).float(),
                               rtol=1e-4, atol=1e-5)
    assert velocity_scale(gyre) == pytest.approx(math.pi * 2 / 3)


def test_gyre_task_env_gymnasium_and_errors():
    cfg = TASKS["double_gyre"]
    assert cfg.flow == "double_gyre" and cfg.success_radius == pytest.approx(1 / 50) and cfg.cylinder_radius == 0
    env = NavigationEnv(16, sensors="velocity_gradient", task="double_gyre", seed=3)
    assert isinstance(env.flow, DoubleGyre)
    check_env_specs(env)
    td = env.rollout(50, break_when_any_done=False)
    assert td["next", "observation"].shape == (16, 50, 8) and torch.isfinite(td["next", "observation"]).all()
    # the observed velocity is the formula at the swimmer (exact, no grid)
    pos, time = td["next", "position"][:, -1], td["next", "time"][:, -1, 0]
    exact = env.flow.sample(pos[:, 0], pos[:, 1], time)
    torch.testing.assert_close(td["next", "observation"][:, -1, 2:4], exact[:, :2])
    g = gym.make("navrl/DoubleGyre-v0", sensors="vorticity")
    obs, _ = g.reset(seed=0)
    assert obs.shape == (4,) and -1.5 <= obs[0] <= -0.5  # Δx from the right gyre to the left one
    g.step([0.0])
    with pytest.raises(ValueError, match="unknown flow"):
        build_flow(cfg, ("u", "v"), "no_such_flow")
    with pytest.raises(FlowFieldError, match="does not contain"):
        NavigationEnv(2, sensors="velocity", flow=DoubleGyre.for_swimmer(1.0), task="letter")
    with pytest.raises(FlowFieldError, match="no channels"):
        DoubleGyre.for_swimmer(1.0, channels=("u", "v", "p"))


@pytest.mark.numerics
def test_a_dataset_path_is_a_flow_and_the_cylinder_flow_name_loads_the_packaged_wake():
    from envs.flow.field import default_dataset_path

    by_name = NavigationEnv(8, sensors="velocity", task="published", seed=1)
    path_task = task_preset("published", flow=str(default_dataset_path()))
    by_path = NavigationEnv(8, sensors="velocity", config=path_task, seed=1)
    torch.manual_seed(0)
    a = by_name.rollout(20, break_when_any_done=False)
    torch.manual_seed(0)
    b = by_path.rollout(20, break_when_any_done=False)
    assert torch.equal(a["next", "observation"], b["next", "observation"])


def test_a_flow_mixture_puts_each_episode_in_one_member():
    """Two uniform streams (u = +0.2 with period 2, u = −0.2 with period 5): each swimmer senses and is carried by
    the member drawn at its reset, its phase drawn over that member's period, and members are drawn evenly."""
    from envs.flow.field import FlowField
    from envs.flow.mixture import FlowMixture

    def stream(u0, period):
        return FlowField.from_function(lambda x, y, t: {"u": u0 + 0 * x, "v": 0 * x, "omega": 0 * x},
                                       (-3.0, 15.0), (-7.0, 7.0), (15, 19), period, 8)

    mix = FlowMixture([stream(0.2, 2.0), stream(-0.2, 5.0)], ["east", "west"])
    env = NavigationEnv(512, sensors="velocity", task="published", flow=mix, seed=0)
    td = env.reset()
    which = env.swimmers.which
    assert 200 < int(which.sum()) < 312  # about half in each member
    torch.testing.assert_close(td["observation"][:, 2], torch.where(which == 0, 0.2, -0.2))
    t0 = td["time"].reshape(-1)
    assert float(t0[which == 0].max()) < 2.0 and float(t0[which == 1].max()) > 2.5
    before = td["position"].clone()
    td["action"] = torch.full((512, 1), math.pi / 2)  # swim north: x moves only with the stream
    nxt = env.step(td)["next"]
    moved = nxt["position"][:, 0] - before[:, 0]
    torch.testing.assert_close(moved, torch.where(which == 0, 0.2, -0.2) * env.config.dt, atol=1e-5, rtol=0)
    with pytest.raises(TypeError, match="which="):
        mix.sample(torch.zeros(2), torch.zeros(2), torch.zeros(2))
    with pytest.raises(FlowFieldError, match="at least two"):
        FlowMixture([stream(0.2, 2.0)])


def test_comma_joined_datasets_build_a_mixture(tmp_path):
    import numpy as np

    from envs.flow.field import write_dataset
    from envs.flow.mixture import FlowMixture

    paths = []
    for i, (u0, period) in enumerate(((0.2, 2.0), (0.3, 5.0))):
        shape = (4, 29, 37)  # n_t, ny, nx on x ∈ [-3, 15], y ∈ [-7, 7] at spacing 0.5
        fields = {"u": np.full(shape, u0), "v": np.zeros(shape), "omega": np.zeros(shape), "p": np.zeros(shape)}
        paths.append(write_dataset(tmp_path / f"s{i}.h5", fields, -3.0, -7.0, 0.5, 0.5, period / 4,
                                   {"re": 100.0 * (i + 1), "u_inf": u0, "shedding_period": period}))
    task = task_preset("published", flow=f"{paths[0]},{paths[1]}")
    env = NavigationEnv(64, sensors="velocity", config=task, seed=0)
    assert isinstance(env.flow, FlowMixture) and env.flow.members == 2
    obs = env.reset()["observation"][:, 2]
    assert {round(v, 3) for v in obs.tolist()} == {0.2, 0.3}  # float16 storage: 0.2 to 3 decimals


def test_planner_on_the_analytic_gyre():
    """The planner takes the gyre (a velocity callable with a period) and its task: every start is reachable, T is
    at least the distance over the fastest possible speed, and its oracle arrives through the env's Euler steps."""
    from navrl.experiment.evaluation import evaluate
    from navrl.planning import oracle_policy, sample_episodes
    from navrl.planning.evaluate import solve_targets, t_opt

    task = task_preset("double_gyre")
    gyre = build_flow(task, ("u", "v"))
    eps = sample_episodes(1, 24, gyre.period, seed=3, config=task)
    plans = solve_targets(gyre, eps["targets"], config=task, spacing=1 / 32, compile=False, progress=False)
    topt = t_opt(plans, eps)
    assert torch.isfinite(topt).all()
    fastest = task.swim_speed + math.pi * gyre.amplitude * (1 + 2 * gyre.epsilon)  # |u_swim| + max |u_flow|
    lower = ((eps["start"] - eps["target"]).norm(dim=-1) - task.success_radius) / fastest
    assert (topt >= lower - 1e-9).all()
    oracle = oracle_policy(plans, gyre, dt=task.dt, capture_dt=task.dt)
    env = NavigationEnv(24, sensors="velocity", config=task)
    fixed = {"start": eps["start"], "target": eps["target"], "start_time": eps["phase"]}
    res = evaluate(env, oracle, 24, seed=0, fixed=fixed)
    assert res.success_rate > 0.9
    assert float((res.trip_time[res.success] / topt[res.success]).median()) < 1.15
