"""The batched TorchRL navigation env: dynamics, rewards, episode ends, partial resets, seeding, sensors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs.flow.field import FlowField
from envs.navigation import (
    COLLISION,
    EXIT,
    NONE,
    TIMEOUT,
    FlowProbe,
    NavigationEnv,
    RelativePosition,
    Sensor,
    register_sensor_set,
    sensor_set_names,
)


def linear_flow(a=0.3, b=0.02, c=-0.1, d=0.01, w=0.0) -> FlowField:
    """u = a + b x, v = c + d y (bilinear, so sampling is exact); ω = w constant."""

    def fn(x, y, t):
        return {"u": a + b * x + 0 * t, "v": c + d * y + 0 * t, "omega": w + 0 * x, "p": 0 * x}

    return FlowField.from_function(
        fn, (-3.0, 15.0), (-7.0, 7.0), (57, 73), period=4.0, n_t=4, channels=("u", "v", "omega", "p")
    )


def still_flow() -> FlowField:
    return linear_flow(0.0, 0.0, 0.0, 0.0)


def fixed_reset(env, start, target, t0=0.0):
    n = env.batch_size[0]
    td = TensorDict(
        {
            "start": torch.as_tensor(start, dtype=torch.float32).reshape(n, 2),
            "target": torch.as_tensor(target, dtype=torch.float32).reshape(n, 2),
            "start_time": torch.full((n, 1), float(t0)),
        },
        batch_size=[n],
    )
    return env.reset(td)


def act(env, td, heading):
    td = td.clone()
    td["action"] = torch.as_tensor(heading, dtype=torch.float32).reshape(env.batch_size[0], 1)
    return env.step(td)


@pytest.mark.parametrize("sensors", ["flow_blind", "vorticity", "velocity", "velocity_vorticity", "velocity_gradient"])
def test_specs_hold_for_every_sensor_set(sensors):
    env = NavigationEnv(3, sensors=sensors, seed=0)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape[-1] == len(env.observation_labels)


def test_one_euler_step_matches_the_formula():
    env = NavigationEnv(2, sensors="velocity", flow=linear_flow())
    start = torch.tensor([[4.0, -2.0], [6.5, -1.0]])
    td = fixed_reset(env, start, [[5.0, 2.0], [5.0, 2.0]])
    theta = torch.tensor([0.7, -2.1])
    out = act(env, td, theta)["next"]
    u = 0.3 + 0.02 * start[:, 0]
    v = -0.1 + 0.01 * start[:, 1]
    want = start + 0.3 * torch.stack([0.8 * theta.cos() + u, 0.8 * theta.sin() + v], dim=-1)
    torch.testing.assert_close(out["position"], want)
    # the velocity sensor reads the flow at the new position
    new_u = 0.3 + 0.02 * want[:, 0]
    torch.testing.assert_close(out["observation"][:, 2], new_u)
    torch.testing.assert_close(out["observation"][:, :2], torch.tensor([[5.0, 2.0], [5.0, 2.0]]) - want)
    torch.testing.assert_close(out["time"].flatten(), torch.full((2,), 0.3))


def test_return_of_a_successful_episode_is_minus_trip_time_plus_constants():
    env = NavigationEnv(1, sensors="flow_blind", flow=still_flow())
    start, target = torch.tensor([4.0, -1.0]), torch.tensor([4.0 + 3.0, -1.0 + 4.0])  # 5 D away
    td = fixed_reset(env, start, target)
    total, steps = 0.0, 0
    heading = math.atan2(4.0, 3.0)
    while True:
        nxt = act(env, td, [heading])["next"]
        total += nxt["reward"].item()
        steps += 1
        td = nxt
        if nxt["done"].item():
            break
    assert nxt["success"].item() and nxt["terminated"].item() and not nxt["truncated"].item()
    t_f = nxt["trip_time"].item()
    assert t_f == pytest.approx(steps * 0.3)
    assert total == pytest.approx(-t_f + 10 * 5.0 / 0.8 + 200, abs=1e-4)


def test_literal_reward_differs_by_the_final_distance():
    env = NavigationEnv(1, sensors="flow_blind", flow=still_flow(), exact_total_reward=False)
    td = fixed_reset(env, [4.0, -1.0], [4.0, -1.0 + 0.24 * 3 + 0.05])  # lands 0.05 short after 3 steps
    total = 0.0
    for _ in range(3):
        td = act(env, td, [math.pi / 2])["next"]
        total += td["reward"].item()
    assert td["success"].item()
    assert total == pytest.approx(-0.9 + 10 * (0.77 - 0.05) / 0.8 + 200, abs=1e-4)


def test_each_way_an_episode_ends_sets_the_right_flags():
    env = NavigationEnv(4, sensors="flow_blind", flow=still_flow(), max_steps=5)
    start = [[5.0, 0.0], [13.9, 3.0], [1.0, 0.0], [5.0, -2.0]]
    target = [[5.0, 0.24], [5.0, 2.0], [5.0, 2.0], [9.0, -2.0]]
    headings = [math.pi / 2, 0.0, math.pi, math.pi]  # reach, exit right, hit the cylinder, swim away for 5 steps
    td = fixed_reset(env, start, target)
    for _ in range(5):
        td = act(env, td, headings)["next"]
    assert td["done"].all()
    torch.testing.assert_close(td["success"].flatten(), torch.tensor([True, False, False, False]))
    torch.testing.assert_close(td["failure"].flatten(), torch.tensor([NONE, EXIT, COLLISION, TIMEOUT]))
    # x = 1 → 0.76 → 0.52 → 0.28: the third swimmer enters the cylinder at its third step
    assert env.swimmers.steps.tolist() == [1, 1, 3, 5]
    out = act(env, td, headings)["next"]  # frozen: nothing moves, nothing is paid, the flags stay
    assert out["reward"].abs().sum() == 0
    assert out["terminated"].flatten().tolist() == [True, True, True, False]
    assert out["truncated"].flatten().tolist() == [False, False, False, True]
    torch.testing.assert_close(out["position"], td["position"])


def test_terminated_and_truncated_flags_at_the_final_step():
    env = NavigationEnv(2, sensors="flow_blind", flow=still_flow(), max_steps=3)
    td = fixed_reset(env, [[13.9, 3.0], [5.0, -2.0]], [[5.0, 2.0], [9.0, -2.0]])
    first = act(env, td, [0.0, math.pi])["next"]
    assert first["terminated"].flatten().tolist() == [True, False]
    td = act(env, first, [0.0, math.pi])["next"]
    last = act(env, td, [0.0, math.pi])["next"]
    assert last["truncated"].flatten().tolist() == [False, True]
    assert last["terminated"].flatten().tolist() == [True, False]  # the first stays ended, frozen


def test_partial_reset_leaves_running_swimmers_untouched():
    env = NavigationEnv(6, sensors="vorticity", seed=1)
    td = env.reset()
    for _ in range(3):
        td = act(env, td, torch.full((6,), 1.3))["next"]
    keep = torch.tensor([True, False, True, False, True, True])
    before = {k: td[k].clone() for k in ("position", "target", "time", "step_count", "observation")}
    reset_td = td.clone()
    reset_td["_reset"] = (~keep).unsqueeze(-1)
    after = env.reset(reset_td)
    for k, v in before.items():
        torch.testing.assert_close(after[k][keep], v[keep])
    assert (after["step_count"][~keep] == 0).all()
    assert not torch.equal(after["position"][~keep], before["position"][~keep])


def test_collector_style_auto_reset_restarts_only_finished_rows():
    env = NavigationEnv(64, sensors="velocity", seed=2)
    td = env.reset()
    policy_heading = torch.full((64, 1), math.pi / 2)
    seen_done = 0
    for _ in range(60):
        td["action"] = policy_heading
        out, td = env.step_and_maybe_reset(td)
        done = out["next", "done"].flatten()
        seen_done += int(done.sum())
        assert (td["step_count"].flatten()[done] == 0).all()
        assert (td["step_count"].flatten()[~done] == out["next", "step_count"].flatten()[~done]).all()
    assert seen_done > 0


def test_auto_reset_keeps_the_final_step_of_finished_episodes_intact():
    """The reset of finished rows must not rewrite the tensors of the step that ended them (a collector holds it)."""
    env = NavigationEnv(128, sensors="velocity", seed=5, max_steps=30)
    td = env.reset()
    ended = 0
    for _ in range(80):
        td["action"] = torch.full((128, 1), 0.5)
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        done = nxt["done"].flatten()
        if not done.any():
            continue
        ended += int(done.sum())
        flags = (nxt["terminated"] | nxt["truncated"]).flatten()
        assert flags[done].all()
        outcome_known = nxt["success"].flatten() | (nxt["failure"].flatten() > 0)
        assert outcome_known[done].all()
        assert (nxt["step_count"].flatten()[done] > 0).all()
        x, y = nxt["position"][done].unbind(-1)
        exited = nxt["failure"].flatten()[done] == EXIT
        outside = (x < -2) | (x > 14) | (y < -6) | (y > 6)
        assert torch.equal(exited, outside)
    assert ended > 50


def _rollout(seed, noise=None):
    env = NavigationEnv(16, sensors="velocity", sensor_noise=noise, seed=seed)
    td = env.reset()
    obs = []
    for _ in range(30):
        td["action"] = torch.atan2(td["observation"][:, 1:2], td["observation"][:, 0:1])
        out, td = env.step_and_maybe_reset(td)
        obs.append(out["next", "observation"])
    return torch.stack(obs)


@pytest.mark.numerics
def test_identical_seeds_give_identical_rollouts():
    torch.testing.assert_close(_rollout(7), _rollout(7), rtol=0, atol=0)
    torch.testing.assert_close(_rollout(7, noise=0.1), _rollout(7, noise=0.1), rtol=0, atol=0)
    assert not torch.equal(_rollout(7), _rollout(8))


def test_sensor_noise_perturbs_flow_sensors_only():
    env = NavigationEnv(256, sensors="velocity", sensor_noise=0.05, seed=0)
    td = env.reset()
    exact = torch.cat([td["target"] - td["position"], env.swimmers.samples[:, :2]], dim=-1)
    diff = td["observation"] - exact
    assert diff[:, :2].abs().max() == 0
    assert diff[:, 2:].std().item() == pytest.approx(0.05, rel=0.2)


@pytest.mark.parametrize(
    "bad, err",
    [
        (torch.full((3, 1), float("nan")), ValueError),
        (torch.tensor([[0.0], [float("inf")], [0.0]]), ValueError),
        (torch.zeros(3, 2), ValueError),
        (torch.zeros(4, 1), ValueError),
        (torch.zeros(3, 1, dtype=torch.int64), TypeError),
    ],
)
def test_bad_actions_raise_and_leave_the_state_alone(bad, err):
    env = NavigationEnv(3, sensors="velocity", seed=0)
    td = env.reset()
    before = env.swimmers.state_dict()
    td.set("action", bad) if bad.shape[0] == 3 else None
    with pytest.raises(err):
        if bad.shape[0] == 3:
            env._step(td)
        else:
            env._step(TensorDict({"action": bad}, batch_size=[]))
    after = env.swimmers.state_dict()
    for k in ("position", "steps", "terminated", "truncated"):
        torch.testing.assert_close(after[k], before[k])


def test_vorticity_sensor_reads_current_and_previous_values():
    env = NavigationEnv(5, sensors="vorticity", seed=3)
    td = env.reset()
    s = env.swimmers
    flow = env.flow
    w0 = flow.sample(s.position[:, 0], s.position[:, 1], s.time)[:, flow.channel_index("omega")]
    w_prev = flow.sample(s.position[:, 0], s.position[:, 1], s.time - 0.3)[:, flow.channel_index("omega")]
    torch.testing.assert_close(td["observation"][:, 2], w0)
    torch.testing.assert_close(td["observation"][:, 3], w_prev)
    nxt = act(env, td, torch.zeros(5))["next"]
    torch.testing.assert_close(nxt["observation"][:, 3], w0)


def test_a_user_sensor_set_plugs_in_without_editing_the_env():
    class Speed(Sensor):
        def __init__(self):
            super().__init__("speed", 1, channels=("u", "v"))

        def read(self, r):
            return r.current(self.channels).norm(dim=-1, keepdim=True)

    register_sensor_set("test_speed", [RelativePosition(), Speed()], overwrite=True)
    assert "test_speed" in sensor_set_names()
    env = NavigationEnv(4, sensors="test_speed", flow=linear_flow(), seed=0)
    td = env.reset()
    x, y = td["position"][:, 0], td["position"][:, 1]
    torch.testing.assert_close(td["observation"][:, 2], torch.hypot(0.3 + 0.02 * x, -0.1 + 0.01 * y))
    env2 = NavigationEnv(2, sensors=[RelativePosition(), FlowProbe(("omega",))], flow=linear_flow(w=0.7))
    assert torch.allclose(env2.reset()["observation"][:, 2], torch.tensor(0.7))
    with pytest.raises(ValueError, match="unknown sensor set"):
        NavigationEnv(2, sensors="no_such_set")


def test_random_episodes_follow_the_task():
    env = NavigationEnv(20000, sensors="flow_blind", seed=4)
    td = env.reset()
    start, target, t0 = td["position"], td["target"], td["time"].flatten()
    assert ((start - torch.tensor([5.0, -2.05])).norm(dim=-1) <= 2.0 + 1e-6).all()
    assert ((target - torch.tensor([5.0, 2.05])).norm(dim=-1) <= 2.0 + 1e-6).all()
    # uniform over the disk's area: half of the points lie within radius 2/√2
    frac = ((start - torch.tensor([5.0, -2.05])).norm(dim=-1) < 2.0 / math.sqrt(2)).float().mean().item()
    assert frac == pytest.approx(0.5, abs=0.02)
    assert t0.min() >= 0 and t0.max() < env.flow.shedding_period
    assert t0.mean().item() == pytest.approx(env.flow.shedding_period / 2, rel=0.03)
