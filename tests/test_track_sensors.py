"""The `track` sensor sets: a swimmer that remembers its last fix and heading knows the flow it crossed, exactly,
through the env's forward-Euler step: u(X_{n−1}, t_{n−1}) = (Δ_{n−1} − Δ_n) / Δt − U_swim e(θ_{n−1})."""

from __future__ import annotations

import math

import pytest
import torch

from envs.navigation import NavigationEnv, track_flow_estimate
from envs.navigation.sensors import resolve_sensors


@pytest.mark.parametrize("sensors", ["track", "track_vorticity"])
def test_the_track_recovers_the_flow_at_the_previous_position_through_the_env(sensors):
    """On the shipped wake, with random headings and episodes that end and restart inside the batch (the
    collector's auto-reset): at every step after the first of an episode the estimate is the flow the swimmer was
    advected by (sampled by the env at X_{n−1}, t_{n−1}), to float tolerance; at n = 0 it is exactly 0."""
    env = NavigationEnv(32, sensors=sensors, task="published", seed=3)
    cfg, swimmers = env.config, env.swimmers
    iu, iv = swimmers.flow.channel_index("u"), swimmers.flow.channel_index("v")
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    checked = restarted = 0
    for _ in range(120):
        crossed = swimmers.samples[:, [iu, iv]].clone()  # u, v at (X_n, t_n): what this step advects by
        td["action"] = math.pi * (2 * torch.rand(32, 1, generator=g) - 1)
        out, td = env.step_and_maybe_reset(td)
        done = out["next", "done"].flatten()
        moved = ~done  # the next observation of a finished swimmer is its new episode's first (n = 0)
        estimate = track_flow_estimate(td["observation"], cfg.dt, cfg.swim_speed)
        torch.testing.assert_close(estimate[moved], crossed[moved], rtol=0, atol=2e-5)
        assert (estimate[done] == 0).all()  # a new episode: no previous step yet
        # the terminal observation of a finished episode still holds its last step's flow
        last = track_flow_estimate(out["next", "observation"], cfg.dt, cfg.swim_speed)
        torch.testing.assert_close(last[done], crossed[done], rtol=0, atol=2e-5)
        checked += int(moved.sum())
        restarted += int(done.sum())
    assert checked > 1000 and restarted > 10
    first = track_flow_estimate(env.reset()["observation"], cfg.dt, cfg.swim_speed)
    assert (first == 0).all()


def test_track_observations_have_their_documented_columns():
    env = NavigationEnv(4, sensors="track_vorticity", seed=0)
    assert env.swimmers.labels == ["dx", "dy", "dx_prev", "dy_prev", "cos_prev", "sin_prev", "omega", "omega_prev"]
    td = env.reset()
    obs = td["observation"]
    torch.testing.assert_close(obs[:, 2:4], obs[:, 0:2])  # n = 0: the previous fix is the start
    assert (obs[:, 4:6] == 0).all()


def test_fix_noise_applies_to_both_fixes_and_not_to_the_heading():
    noisy = resolve_sensors("track", noise=0.1)  # noise given to every flow sensor: the track reads no flow
    assert all(not s.noisy for s in noisy)
    blind_fix = [s.with_noise(0.05) for s in resolve_sensors("track")]
    assert blind_fix[0].noise == 0.05 and blind_fix[1].noise == (0.05, 0.05, 0.0, 0.0)
    exact = NavigationEnv(64, sensors="track", seed=5)
    fuzzy = NavigationEnv(64, sensors=blind_fix, seed=5)
    a, b = exact.reset()["observation"], fuzzy.reset()["observation"]
    assert (a[:, 4:] == b[:, 4:]).all()  # the heading is the swimmer's own command
    spread = (a[:, :4] - b[:, :4]).std()
    assert 0.03 < float(spread) < 0.08



def test_a_track_swimmers_heading_field_is_drawn_after_one_step_of_its_own(tmp_path):
    """At n = 0 a track swimmer knows no flow; its heading field starts each grid swimmer at t − Δt, steps once with
    the policy, and draws the heading there at t: the positions are where that step took them (checked against
    the env stepped by hand), and the velocity swimmer's field stays on the grid."""
    import numpy as np
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from navrl.experiment.export import export_policy, load_policy
    from navrl.experiment.figures import heading_field
    from navrl.vracer.networks import make_actor_critic

    def policy(sensors: str, dim: int):
        config = NavigationEnv(1, sensors=sensors).config
        return load_policy(export_policy(tmp_path / f"{sensors}.pt", make_actor_critic(dim, 1).net, {}, sensors,
                                         config))[0], config

    torch.manual_seed(0)
    track, config = policy("track", 6)
    xx, yy, _ = heading_field(track, "track", t=1.2, shape=(3, 4))
    gx, gy, _ = heading_field(track, "track", t=1.2, shape=(3, 4), warmup_steps=0)
    env = NavigationEnv(12, sensors="track", config=config, compile_flow=False)
    grid = torch.tensor(np.column_stack([gx.ravel(), gy.ravel()]), dtype=torch.float32)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.reset(TensorDict({"start": grid, "target": torch.tensor((5.0, 2.05)).expand(12, 2).clone(),
                                   "start_time": torch.full((12, 1), 1.2 - config.dt)}, [12]))
        after = env.step(track(td))["next"]["position"]
    assert np.allclose(xx.ravel(), after[:, 0].numpy(), atol=1e-5)
    assert np.allclose(yy.ravel(), after[:, 1].numpy(), atol=1e-5)
    assert not np.allclose(xx, gx)
    velocity, _ = policy("velocity", 4)
    vx, vy, _ = heading_field(velocity, "velocity", t=1.2, shape=(3, 4))
    assert np.array_equal(vx, gx) and np.array_equal(vy, gy)
