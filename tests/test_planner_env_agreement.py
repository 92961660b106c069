"""The planner's Euler rollout and the environment are one set of dynamics.

Given the same start, target, start time, flow and heading sequence, `navrl.planning.euler_rollout` in float32
and `NavigationEnv` agree bit for bit: positions after every step, step counts and outcomes. Exact, not
to a tolerance, because both call the same functions (`envs.navigation.dynamics`: `euler_step`, `judge_step`,
`flow_time`) on the same float32 numbers, and the planner reads the env's own `FlowField` at the same points and
times (the env's cached sample at X_n is the sample the planner takes at X_n). The planner's float64 path (its
default for float64 starts) is the precise one and is not what this file checks.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict

from envs.navigation import COLLISION, EXIT, NONE, TIMEOUT, NavigationEnv, task_preset
from envs.navigation.dynamics import Outcome
from navrl.planning import HIT_OBSTACLE, LEFT_AREA, RUNNING, SUCCESS, euler_rollout
from navrl.planning.wake import START_DISK, TARGET_DISK, draw_disk, sample_episodes, start_disk_of

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numerics]

B = 48  # 16 aiming at the target, 16 random headings, 8 swimming into the cylinder, 8 swimming upstream


@pytest.fixture(scope="module")
def flow():
    return NavigationEnv(1, sensors="velocity").flow  # the shipped wake: missing is a packaging failure


def env_rollout(env: NavigationEnv, start, target, t0, seed: int):
    """Step the env to the end of every episode; the headings it was given and its positions after every step."""
    td = env.reset(TensorDict({"start": start, "target": target, "start_time": t0.unsqueeze(-1)}, batch_size=[B]))
    s = env.swimmers
    g = torch.Generator().manual_seed(seed)
    positions, headings = [td["position"].clone()], []
    while not bool(s.done.all()):
        pos, tgt = td["position"], td["target"]
        theta = torch.rand(B, generator=g) * (2 * math.pi)  # rows 16..31: random
        # rows 0..15 aim at the target from the point the flow drifts them to in one step
        aim = tgt - pos - env.config.dt * s.samples[:, [s.flow.channel_index("u"), s.flow.channel_index("v")]]
        theta[:16] = torch.atan2(aim[:16, 1], aim[:16, 0])
        theta[32:40] = 0.0  # downstream, from just upstream of the cylinder
        theta[40:] = math.pi  # upstream, against the free stream: out of time or swept out
        headings.append(theta)
        td = env.step(td.set("action", theta.unsqueeze(-1)))["next"].exclude(
            "reward", "done", "terminated", "truncated"
        )
        positions.append(td["position"].clone())
    return torch.stack(positions), torch.stack(headings)


@pytest.mark.parametrize("task, arrival", [("letter", "step_end"), ("published", "segment")])
def test_planner_rollout_and_env_agree_bit_for_bit(flow, task, arrival):
    config = task_preset(task, arrival=arrival, max_steps=150)
    env = NavigationEnv(B, sensors="velocity", flow=flow, config=config, seed=7)
    env.reset()  # the env's own draws for the first 32 rows
    s = env.swimmers
    start, target, t0 = s.start.clone(), s.target.clone(), s.t0.clone()
    start[8:16] = torch.stack([torch.linspace(-1.8, -0.5, 8), torch.linspace(3.0, 5.5, 8)], -1)
    target[8:16] = start[8:16] + torch.tensor([3.0, 0.6])  # downstream in the free stream: these arrive
    start[32:40] = torch.stack([torch.full((8,), -1.6), torch.linspace(-0.35, 0.35, 8)], -1)
    start[40:] = torch.stack([torch.linspace(-1.5, 3.0, 8), torch.full((8,), 5.0)], -1)
    positions, headings = env_rollout(env, start, target, t0, seed=11)

    calls = itertools.count()
    res = euler_rollout(lambda p, tgt, t: headings[next(calls)], flow, start, target, t0, config=config, record=True)

    assert res.positions.dtype == torch.float32
    assert torch.equal(res.positions, positions)  # every step of every swimmer, frozen after its end
    assert torch.equal(res.steps, s.steps)
    # one code set: the env's failure (TIMEOUT where the planner stops at the step limit, still RUNNING) and success
    want = torch.where(s.success, SUCCESS, torch.where(s.failure == TIMEOUT, RUNNING, s.failure))
    assert torch.equal(res.status.long(), want)
    assert torch.equal(res.success, s.success)
    assert torch.equal(s.failure[s.success], torch.full_like(s.failure[s.success], NONE))
    outcomes = set(res.status.tolist())
    assert outcomes == {SUCCESS, LEFT_AREA, HIT_OBSTACLE, RUNNING}, outcomes  # every rule was exercised
    assert set(s.failure.tolist()) == {NONE, EXIT, COLLISION, TIMEOUT}
    # steps × Δt: float64 on the planner's side, float32 in the env, so equal to float32 rounding only
    torch.testing.assert_close(res.trip_time[s.success].float(), s.trip_time[s.success])


def test_planner_and_env_draw_disks_alike():
    """The planner's episode starts are the env's own draws (float32, widened), for the same generator state."""
    env = NavigationEnv(20, sensors="flow_blind", seed=3)
    env.reset()
    g = torch.Generator().manual_seed(3)
    assert torch.equal(draw_disk(START_DISK, 20, g).float(), env.swimmers.start)
    assert torch.equal(draw_disk(TARGET_DISK, 20, g).float(), env.swimmers.target)
    assert start_disk_of(env.config) == START_DISK
    eps = sample_episodes(2, 10, 4.0, seed=3)
    assert eps["start"].dtype == torch.float64 and torch.equal(eps["start"].float().double(), eps["start"])


def test_outcome_codes_are_one_enum():
    assert (NONE, EXIT, COLLISION, TIMEOUT) == (0, 1, 2, 3)  # the env's stored failure codes keep their values
    assert (RUNNING, LEFT_AREA, HIT_OBSTACLE, SUCCESS) == (
        Outcome.NONE,
        Outcome.EXIT,
        Outcome.COLLISION,
        Outcome.SUCCESS,
    )
    assert len(set(Outcome)) == 5
