"""Stacked SAC (`recipes/sac/sac_learner.py`): a stacked step is K single steps, its runs' checkpoints are single
runs', and `train_sac.py --seeds` trains and resumes a stack end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from envs.navigation import task_preset

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes" / "sac"))

from sac_factories import TRANSITION_KEYS, SACConfig  # noqa: E402
from sac_learner import SACLearner, StackedSACGroup  # noqa: E402

from navrl.experiment.factories import make_env  # noqa: E402
from navrl.vracer.learner import NonFiniteError  # noqa: E402

SMALL = {"hidden": (16, 16), "envs_per_worker": 4, "batch_size": 32, "init_random_frames": 0, "workers": 0,
         "task": "published", "sensors": "velocity"}


def group_of(seeds, randomness="same", names=None) -> StackedSACGroup:
    configs = [SACConfig(seed=s, name=(names[k] if names else ""), **SMALL) for k, s in enumerate(seeds)]
    group = StackedSACGroup(configs, task_preset("published"), randomness=randomness)
    for k, m in enumerate(group.members):
        with torch.no_grad():
            data = make_env("velocity", 8, k, task="published").rollout(12, m.policy, break_when_any_done=False)
        m.buffer.extend(data.reshape(-1).select(*TRANSITION_KEYS))
    return group


def replay(learner: SACLearner, batches: list) -> None:
    """The learner's memory hands out exactly `batches`, in order (the sampling is not what is compared)."""
    it = iter(batches)
    learner.buffer.sample = lambda *a, **k: next(it).clone()


@pytest.mark.numerics
def test_randn_draws_what_the_normal_distribution_draws():
    """The stacked step swaps Normal's in-place noise for torch.randn (vmap refuses the former): the same numbers."""
    from torch.distributions.utils import _standard_normal

    torch.manual_seed(3)
    a = _standard_normal((256, 1), dtype=torch.float32, device=torch.device("cpu"))
    torch.manual_seed(3)
    b = torch.randn((256, 1))
    assert torch.equal(a, b)


@pytest.mark.numerics
def test_a_stacked_step_is_k_single_steps_on_the_same_minibatches_and_noise():
    group = group_of([0, 1, 2])
    singles = [SACLearner(SACConfig(seed=s, **SMALL), task_preset("published")) for s in (0, 1, 2)]  # built alike
    torch.testing.assert_close(singles[2].net.mlp[0].weight, group.members[2].net.mlp[0].weight, rtol=0, atol=0)
    batches = [[m.buffer.sample() for _ in range(6)] for m in group.members]
    for m, s, b in zip(group.members, singles, batches, strict=True):
        replay(m, b)
        replay(s, b)
    steps = [[0, 1, 2], [0, 2], [0, 1, 2], [1], [0, 1, 2], [0, 1, 2]]  # who owes a step (a frozen or late run skips)
    initial = [group._own[k].detach().clone() for k in range(3)]
    for i, runs in enumerate(steps):
        torch.manual_seed(100 + i)
        group._learning.state = torch.get_rng_state()  # the stack draws from its learning stream: this one
        out = group.step(runs)
        for j, k in enumerate(runs):
            torch.manual_seed(100 + i)  # randomness="same": each run gets the noise a single run draws
            singles[k].step()
            for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
                torch.testing.assert_close(out[key][j], singles[k]._last[key], rtol=1e-4, atol=1e-5)
    group.after_steps()
    for k, s in enumerate(singles):
        mine, theirs = group._own[k], TensorDict.from_module(s.loss, as_module=False)
        compared = 0
        for key, value in theirs.items(include_nested=True, leaves_only=True):
            start = initial[k].get(key)
            # what the steps changed, stacked and single (every trained leaf and every target moved)
            torch.testing.assert_close(mine.get(key) - start, value - start, rtol=1e-3, atol=1e-7,
                                       msg=lambda m, key=key: f"{key}: {m}")
            top = key if isinstance(key, str) else key[0]
            if top in ("actor_network_params", "qvalue_network_params", "target_qvalue_network_params",
                       "log_alpha") and "normalizer" not in key:
                assert (value - start).abs().max() > 1e-6, f"{key} did not move"
                compared += 1
        assert compared == 19  # 6 actor tensors, 6 critic, 6 target, log alpha
        # its actor (what its collector acts with) is the stacked slice
        torch.testing.assert_close(group.members[k].net.mlp[0].weight, s.net.mlp[0].weight, rtol=1e-4, atol=1e-6)


def test_runs_draw_their_own_noise():
    """randomness="different": two runs with the same weights and minibatch get different sampled actions."""
    group = group_of([0, 0], randomness="different", names=["a", "b"])
    batch = group.members[0].buffer.sample()
    for m in group.members:
        replay(m, [batch])
    out = group.step([0, 1])
    assert out["loss_actor"][0] != out["loss_actor"][1]


@pytest.mark.numerics
def test_a_stacked_runs_checkpoint_is_a_single_runs():
    group = group_of([0, 1])
    for _ in range(3):
        group.step([0, 1])
    group.after_steps()
    member = group.members[1]
    member.steps_done = 3
    checkpoint = {"policy": member.policy_payload(), "learner": member.state_dict()}
    # a single run resumes from it: every tensor of its loss, every Adam moment and step count
    single = SACLearner(SACConfig(seed=1, **SMALL), task_preset("published"))
    single.load(checkpoint)
    stacked = group.params[1]
    for key, value in TensorDict.from_module(single.loss, as_module=False).items(include_nested=True,
                                                                                  leaves_only=True):
        assert torch.equal(value, stacked.get(key)), key
    params = [p for g in single.optimizer.param_groups for p in g["params"]]
    assert len(params) == len(group.optimizer.params) == 13
    for j, p in enumerate(params):
        state = single.optimizer.state[p]
        assert torch.equal(state["exp_avg"], group.optimizer.exp_avg[j][1])
        assert torch.equal(state["exp_avg_sq"], group.optimizer.exp_avg_sq[j][1])
        assert float(state["step"]) == 3.0
    # and so does a run of another stack, beside a run that took no step
    other = group_of([5, 1])
    other.members[1].load(checkpoint)
    for key, value in stacked.items(include_nested=True, leaves_only=True):
        assert torch.equal(other.params[1].get(key), value), key
    for j in range(13):
        assert torch.equal(other.optimizer.exp_avg_sq[j][1], group.optimizer.exp_avg_sq[j][1])
    assert float(other.optimizer.steps[1, 0]) == 3.0 and float(other.optimizer.steps[0, 0]) == 0.0
    # the stack's learning stream comes back with the checkpoint's RNG state
    state = group.rng_state(1)
    other.set_rng_state(1, state)
    assert torch.equal(other._learning.state, group._learning.state)


def test_the_learning_stream_is_the_seeds_and_leaves_the_process_alone():
    a, b, c = group_of([0, 1]), group_of([0, 1]), group_of([0, 2])
    assert torch.equal(a._learning.state, b._learning.state) and not torch.equal(a._learning.state,
                                                                                c._learning.state)
    outer = torch.get_rng_state()
    out_a, out_b = a.step([0, 1]), b.step([0, 1])  # randomness="same" aside, the same draws: the same step
    assert torch.equal(torch.get_rng_state(), outer)
    assert torch.equal(out_a["loss_actor"], out_b["loss_actor"])


def test_a_non_finite_step_names_the_run_and_applies_nothing():
    group = group_of([0, 1])
    batch = group.members[1].buffer.sample()
    batch["next", "reward"][0] = float("nan")
    replay(group.members[1], [batch])
    before = group.params.get("log_alpha").detach().clone()
    with pytest.raises(NonFiniteError, match="sac_velocity_seed1") as err:
        group.step([0, 1])
    assert err.value.stacked
    assert torch.equal(group.params.get("log_alpha"), before)


def test_train_sac_seeds_trains_a_stack_end_to_end_and_resumes(tmp_path):
    tiny = ["--task", "published", "--sensors", "flow_blind", "--episodes", "24", "--envs-per-worker", "8",
            "--frames-per-batch", "128", "--init-random-frames", "256", "--batch-size", "32", "--hidden", "16", "16",
            "--utd-ratio", "0.25", "--eval-every", "100000", "--final-eval-episodes", "16", "--no-progress",
            "--threads", "1", "--out-dir", str(tmp_path)]
    cmd = [sys.executable, str(ROOT / "recipes/sac/train_sac.py"), *tiny, "--seeds", "3", "4"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summaries = {}
    for seed in (3, 4):
        run = tmp_path / f"sac_flow_blind_seed{seed}"
        assert (run / "policy.pt").exists() and (run / "checkpoint.pt").exists()
        summaries[seed] = json.loads((run / "summary.json").read_text())
        assert summaries[seed]["stacked_runs"] == 2
        assert summaries[seed]["gradient_steps"] > 0
    # more episodes: each run resumes from its checkpoint, stacked
    more = subprocess.run([*cmd, "--resume", "--episodes", "40"], env=env, capture_output=True, text=True,
                          timeout=600)
    assert more.returncode == 0, more.stderr[-3000:]
    for seed in (3, 4):
        after = json.loads((tmp_path / f"sac_flow_blind_seed{seed}" / "summary.json").read_text())
        assert after["episodes"] >= 40 and after["gradient_steps"] > summaries[seed]["gradient_steps"]


def test_seeds_refuses_what_a_stack_cannot_do_in_one_line():
    """Each refusal is one ``error:`` line (SystemExit's message, no traceback), before any run directory exists."""
    from navrl.experiment.config import parse_seeds_args

    for argv, says in ((["--seeds", "1", "1"], "twice"), (["--seeds", "1", "2", "--name", "x"], "--name"),
                       (["--seeds", "1", "2", "--seed", "3"], "--seed and --seeds"),
                       (["--seeds", "1", "2", "--on-nonfinite", "skip"], "error: --seeds: stacked runs step"),
                       (["--seeds", "1", "2", "--device", "cuda"], "error: --seeds: stacked runs train on the CPU")):
        with pytest.raises(SystemExit) as err:
            parse_seeds_args(SACConfig(), argv)
        assert str(err.value.code).startswith("error:") and says in str(err.value.code), err.value.code
    assert [c.seed for c in parse_seeds_args(SACConfig(), ["--seeds", "4", "2"])] == [4, 2]
    assert [c.workers for c in parse_seeds_args(SACConfig(), ["--seeds", "4", "2", "--workers", "3"])] == [0, 0]
