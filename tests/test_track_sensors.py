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
