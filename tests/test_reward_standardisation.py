"""smarties' reward standardisation (rewards centred and scaled, ``(r - mu) / sigma``) and the rest of the 2020
preset: the moments' update against its formula, the buffer's schedule of it, and every implementation of the
gradient step (eager, the fused graph, stacked runs) holding the memory's Retrace targets to the centred rewards.

The targets are checked against a backward loop written here from the stored fields, with the rewards transformed
by the formula in this file (not by `learner_reward`): a step that scaled without centring, or centred with stale
moments, leaves targets that this loop does not reproduce."""

from __future__ import annotations

import math
from functools import partial

import pytest
import torch
from synthetic_episodes import episodes, naive_retrace_targets  # tests/ is on sys.path (pytest prepends it)

from navrl.experiment.config import VRACERConfig, parse_args, smarties_2020, smarties_memory
from navrl.experiment.factories import observation_dim
from navrl.vracer.arena import ArenaEpisodeStorage, MemoryArena
from navrl.vracer.learner import VRACERTrainer
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import actor_critic_modules, make_actor_critic
from navrl.vracer.refer import vracer_terms
from navrl.vracer.replay import ReFERReplayBuffer, smarties_moments_update
from navrl.vracer.stacked_learner import StackedVRACER

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numerics]

OBS = 4
#: a reward offset far from zero, as on the navigation task (the initial policy's mean reward is about -4.4): with
#: a mean of zero, centring would change nothing and the test could not tell the formulas apart
OFFSET = -4.0


def _batch(seed: int = 0, n_envs: int = 8, steps: int = 120):
    data = episodes(n_envs=n_envs, steps=steps, episode=40, obs_dim=OBS, seed=seed, behaviour=True)
    data.set(("next", "reward"), 2.5 * data.get(("next", "reward")) + OFFSET)
    return data


def _buffer(value=None, normalizer=None, **kw) -> ReFERReplayBuffer:
    args = dict(batch_size=32, max_episode_steps=40, block_size=8, seed=5, compile=False, full_recompute_interval=6,
                far_recount_interval=4, value_network=value, obs_normalizer=normalizer, eta=1e-2,
                standardisation="smarties", lr=0.05, lr_anneal=1e-2)
    return ReFERReplayBuffer(800, **{**args, **kw})




def _assert_targets_are_centred(storage) -> None:
    assert abs(storage.reward_shift) > 1.0, "the test needs rewards whose mean is far from 0"
    for episode in range(storage.num_episodes):
        slots, q = naive_retrace_targets(storage, episode)
        torch.testing.assert_close(storage.targets(slots).double(), q, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------ the formula
def test_the_moments_update_is_smarties_formula():
    g = torch.Generator().manual_seed(0)
    x = (3.0 * torch.randn(5000, generator=g, dtype=torch.float64) - 2.0)
    first, second = float(x.mean()), float(x.square().mean())
    # rate 1: the data's exact mean and (population) std, whatever came before
    mean, std = smarties_moments_update(7.0, 0.1, first, second, 1.0)
    assert mean == pytest.approx(float(x.mean()), rel=1e-12)
    assert std == pytest.approx(float(x.std(correction=0)), rel=1e-12)
    # a small rate: the mean moves by w E[x - m]; the std by w (sqrt(var about the new mean) - std)
    w, m0, s0 = 1e-3, 0.5, 2.0
    mean, std = smarties_moments_update(m0, s0, first, second, w)
    m1 = m0 + w * float((x - m0).mean())
    assert mean == pytest.approx(m1, rel=1e-12)
    assert std == pytest.approx(s0 + w * (math.sqrt(float((x - m1).square().mean())) - s0), rel=1e-10)


def test_the_penalty_smarties_weighs_the_kl_by_one_minus_beta_over_beta():
    g = torch.Generator().manual_seed(1)
    args = [torch.randn(16, generator=g), 0.1 * torch.randn(16, 1, generator=g), torch.rand(16, 1, generator=g) + 0.5,
            torch.randn(16, 1, generator=g), 0.1 * torch.randn(16, 1, generator=g),
            torch.rand(16, 1, generator=g) + 0.5, torch.randn(16, generator=g)]
    beta, c_max = torch.tensor([0.2]), torch.tensor([1.7])
    paper = vracer_terms(*args, beta, c_max, "current_behavior", "paper")
    smarties = vracer_terms(*args, beta, c_max, "current_behavior", "smarties")
    torch.testing.assert_close(smarties["kl"], paper["divergence"] * (0.8 / 0.2))
    torch.testing.assert_close(paper["kl"], paper["divergence"] * 0.8)
    for key in ("policy", "value"):  # the RL terms do not change
        torch.testing.assert_close(smarties[key], paper[key])
    with pytest.raises(ValueError, match="penalty"):
        vracer_terms(*args, beta, c_max, "current_behavior", "smarties_2019")


# ------------------------------------------------------------------------------------------------ the memory
def _value_net():
    torch.manual_seed(0)
    return make_actor_critic(OBS, 1)


def test_the_first_full_memory_sets_exact_moments_then_they_move_at_min_1_10_lr():
    ac = _value_net()
    buffer = _buffer(ac.value, ac.net.normalizer)
    buffer.extend(_batch())
    storage = buffer.storage
    rewards = storage.rows(storage.live_slots())["reward"].double().flatten()
    buffer.start_training()
    assert storage.reward_shift == pytest.approx(float(rewards.mean()), rel=1e-6)
    assert 1.0 / storage.reward_scale == pytest.approx(float(rewards.std(correction=0)), rel=1e-6)
    # a later pass moves them at min(1, 10 lr_k), lr_k = lr / (1 + A k): 0.5 at k = 0 here, so less than all the way
    mean0, std0 = storage.reward_shift, 1.0 / storage.reward_scale
    buffer.extend(_batch(seed=1))  # new episodes with other rewards, some older ones evicted
    rewards = storage.rows(storage.live_slots())["reward"].double()
    buffer.schedule.step = 10
    rate = min(1.0, 10 * 0.05 / (1 + 1e-2 * 10))
    assert buffer.statistics_rate() == pytest.approx(rate)
    expected = smarties_moments_update(mean0, std0, float(rewards.mean()), float(rewards.square().mean()), rate)
    buffer.refresh_statistics()
    assert storage.reward_shift == pytest.approx(expected[0], rel=1e-6)
    assert 1.0 / storage.reward_scale == pytest.approx(expected[1], rel=1e-6)
    assert storage.reward_shift != pytest.approx(float(rewards.mean()), rel=1e-3)  # moved, not reset
    _assert_targets_are_centred(storage)


def test_the_default_memory_scales_by_the_rms_and_shifts_nothing():
    ac = _value_net()
    buffer = _buffer(ac.value, ac.net.normalizer, standardisation="rms")
    buffer.extend(_batch())
    buffer.start_training()
    rewards = buffer.storage.rows(buffer.storage.live_slots())["reward"].double()
    assert buffer.storage.reward_shift == 0.0
    assert buffer.storage.reward_scale == pytest.approx(1.0 / math.sqrt(float(rewards.square().mean())), rel=1e-6)


def test_terminal_timeouts_store_no_bootstrap():
    ac = _value_net()
    buffer = _buffer(ac.value, ac.net.normalizer, bootstrap_timeouts=False)
    buffer.extend(_batch())
    storage = buffer.storage
    infos = [storage.episode_info(e) for e in range(storage.num_episodes)]
    assert infos and not any(i["truncated"] for i in infos) and all(i["final_value"] == 0.0 for i in infos)
    bootstrapped = _buffer(ac.value, ac.net.normalizer)
    bootstrapped.extend(_batch())
    assert any(bootstrapped.storage.episode_info(e)["truncated"] for e in range(bootstrapped.storage.num_episodes))


# ------------------------------------------------------------------------------------------------ each step
def _single_trainer(fused: bool, compile_graph: bool = False) -> VRACERTrainer:
    torch.manual_seed(3)
    ac = make_actor_critic(OBS, 1, output_init_scale=1.0)
    buffer = _buffer(ac.value, ac.net.normalizer, beta=1e-2)
    buffer.extend(_batch())
    loss = VRACERLoss(ac.module, kl_direction="current_behavior", penalty="smarties")
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=0.05, fused=True)
    trainer = VRACERTrainer(buffer, loss, optimizer, warmup_frames=0, lr_anneal=1e-2)
    if fused:
        from navrl.vracer.fused_step import FusedVRACERStep

        trainer._fused = FusedVRACERStep(loss, buffer, optimizer, compile=compile_graph, steps_per_graph=2)
    return trainer


@pytest.mark.parametrize(("fused", "compile_graph"), [
    (False, False), (True, False), pytest.param(True, True, marks=[pytest.mark.slow, pytest.mark.inductor])],
    ids=["eager", "fused_graph", "fused_graph_compiled"])
def test_a_single_runs_step_keeps_the_targets_on_centred_rewards(fused, compile_graph):
    trainer = _single_trainer(fused, compile_graph)
    shifts = set()
    for i in range(5):  # 15 steps: past two periodic passes (every 6), which move the moments
        trainer.buffer.extend(_batch(seed=10 + i, n_envs=2, steps=40))  # new rewards to move them towards
        trainer.take_steps(3)
        shifts.add(round(trainer.buffer.storage.reward_shift, 9))
        _assert_targets_are_centred(trainer.buffer.storage)
    assert len(shifts) > 1
    assert trainer.buffer.gradient_steps == 15


def test_the_fused_graph_is_the_eager_step_with_the_smarties_options():
    eager, fused = _single_trainer(False), _single_trainer(True)
    for i in range(7):
        for trainer in (eager, fused):
            trainer.buffer.extend(_batch(seed=10 + i, n_envs=2, steps=40))
        e, f = eager.take_steps(2), fused.take_steps(2)
        for key in ("loss_policy", "loss_value", "loss_kl", "beta"):
            torch.testing.assert_close(f[key], e[key].reshape(f[key].shape), rtol=1e-3, atol=1e-4)
    se, sf = eager.buffer.storage, fused.buffer.storage
    slots = se.live_slots()
    # norm-wise (a target near 0 is a difference of larger terms): the two paths associate sums differently
    assert float((sf.targets(slots) - se.targets(slots)).abs().max()) <= 1e-4 * float(se.targets(slots).abs().max())
    assert sf.reward_shift == pytest.approx(se.reward_shift, rel=1e-6)


def test_stacked_runs_step_keeps_each_memorys_targets_on_its_centred_rewards():
    torch.manual_seed(4)
    nets = [make_actor_critic(OBS, 1, output_init_scale=1.0).module for _ in range(2)]
    loss = VRACERLoss(nets, kl_direction="current_behavior", penalty="smarties")
    arena = MemoryArena(2)
    buffers = []
    for k in range(2):
        _, value, _ = actor_critic_modules(loss.stack.run_view(k))
        buffer = _buffer(value, loss.stack.normalizer(k), beta=1e-2, seed=k,
                         storage_cls=partial(ArenaEpisodeStorage, arena=arena, run=k))
        buffer.extend(_batch(seed=k))
        buffers.append(buffer)
    learner = StackedVRACER(loss, buffers, arena, batch_size=32, lr=0.05, lr_anneal=1e-2)
    for i in range(14):
        if i % 5 == 0:
            for k, buffer in enumerate(buffers):
                buffer.extend(_batch(seed=20 + 2 * i + k, n_envs=2, steps=40))
        learner.step([0, 1])
    learner.step([1])  # one run alone: the per-slot moments of the other are not used
    for buffer in buffers:
        _assert_targets_are_centred(buffer.storage)
    assert buffers[0].storage.reward_shift != buffers[1].storage.reward_shift
    assert [b.gradient_steps for b in buffers] == [14, 15]


# ------------------------------------------------------------------------------------------------ the preset
def test_the_preset_is_smarties_2020_defaults_for_the_sensor_set():
    assert smarties_memory(2) == 28_377 and smarties_memory(4) == 36_635  # floor(2^14 sqrt(dim S + dim A))
    blind = parse_args(VRACERConfig(sensors="flow_blind"), ["--smarties-2020"])
    assert (blind.memory_size, blind.warmup_frames) == (28_377, 28_377)
    assert blind.clip == pytest.approx(math.sqrt(0.5)) and not blind.anneal_clip
    assert (blind.lr, blind.frames_per_gradient_step, blind.batch_size, blind.gamma) == (1e-4, 1.0, 256, 0.995)
    assert (blind.initial_beta, blind.penalty, blind.kl_direction, blind.standardisation) == (
        1e-4, "smarties", "current_behavior", "smarties")
    assert blind.beta_rate == pytest.approx(0.1 * 256 / 28_377)
    velocity = parse_args(VRACERConfig(), ["--smarties-2020"])
    assert velocity.memory_size == 36_635
    # explicit flags still win; the two presets exclude each other
    assert parse_args(VRACERConfig(), ["--smarties-2020", "--standardisation", "rms"]).standardisation == "rms"
    with pytest.raises(SystemExit):
        parse_args(VRACERConfig(), ["--smarties-2020", "--letter-vracer"])
    assert smarties_2020("vorticity")["memory_size"] == smarties_memory(observation_dim("vorticity")) == 36_635
