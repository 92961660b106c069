"""The fused V-RACER step (gather to Adam in one graph) is the eager step: same slots, losses, weights, Adam state,
memory and ReF-ER schedule, to float rounding; the same non-finite rules; checkpoints that either path resumes."""

import io

import pytest
import torch
from synthetic_episodes import episodes  # tests/ is on sys.path (pytest prepends it)

from navrl.vracer.learner import NonFiniteError, VRACERTrainer
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer

#: how far the two paths may drift apart over the steps below: each step's arithmetic is the same, but the two
#: associate sums differently (float32 rounding, ~1e-7 relative per op; torch's fused Adam kernel against its
#: formula in torch ops): the weights differ by ~1.5e-6 of their largest after 40 steps (measured), and rho
#: (an exponential of a log-density difference) amplifies that.  A wrong slot, lr or update is off by far more.
RTOL, ATOL = 1e-3, 1e-5
#: the losses are minibatch means of per-sample terms of order 1 and either sign, so that a 1e-6 relative change of
#: the weights moves a mean near zero by ~1e-5 absolute: their tolerance is absolute, on the scale of the terms
LOSS_ATOL = 1e-4


def _trainer(fused: bool, compile_graph: bool = True, on_nonfinite: str = "stop", lr: float = 1e-3,
             steps_per_graph: int = 4, ends_per_step: int = 16) -> VRACERTrainer:
    torch.manual_seed(3)
    ac = make_actor_critic(4, 1, output_init_scale=1.0)
    buffer = ReFERReplayBuffer(800, batch_size=32, max_episode_steps=40, block_size=8, seed=5, compile=False,
                               full_recompute_interval=15, far_recount_interval=7, value_network=ac.value,
                               obs_normalizer=ac.net.normalizer, eta=1e-2)
    buffer.extend(episodes(n_envs=8, steps=120, episode=40, obs_dim=4, behaviour=True))
    loss = VRACERLoss(ac.module)
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=lr, fused=True)
    trainer = VRACERTrainer(buffer, loss, optimizer, warmup_frames=0, lr_anneal=1e-2, on_nonfinite=on_nonfinite,
                            fused=False)
    if fused:
        from navrl.vracer.fused_step import FusedVRACERStep

        trainer._fused = FusedVRACERStep(loss, buffer, optimizer, compile=compile_graph,
                                         steps_per_graph=steps_per_graph, ends_per_step=ends_per_step)
    return trainer


def _assert_same(a: VRACERTrainer, b: VRACERTrainer) -> None:
    for (name, p), q in zip(a.loss.actor_critic.named_parameters(), b.loss.actor_critic.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=RTOL, atol=ATOL, msg=lambda m, name=name: f"{name}: {m}")
        sa, sb = a.optimizer.state[p], b.optimizer.state[q]
        assert float(sa["step"]) == float(sb["step"])
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(sa[key], sb[key], rtol=RTOL, atol=ATOL)
    sa, sb = a.buffer.storage, b.buffer.storage
    slots = sa.live_slots()
    for key, value in sa.replay_fields(slots).items():
        torch.testing.assert_close(value, sb.replay_fields(slots)[key], rtol=RTOL, atol=ATOL)
    assert a.buffer.gradient_steps == b.buffer.gradient_steps
    assert a.buffer.beta == pytest.approx(b.buffer.beta, rel=1e-6) and sa.far_count == sb.far_count
    assert a.optimizer.param_groups[0]["lr"] == pytest.approx(b.optimizer.param_groups[0]["lr"], rel=1e-7)


@pytest.mark.parametrize("compile_graph", [False, pytest.param(True, marks=[pytest.mark.slow, pytest.mark.inductor])])
@pytest.mark.numerics
def test_the_fused_step_is_the_eager_step(one_thread, compile_graph):
    eager, fused = _trainer(False), _trainer(True, compile_graph)
    for step in range(40):  # past two full recomputes (every 15 steps) and five far recounts
        e, f = eager.step(), fused.step()
        for key in ("loss_policy", "loss_value", "loss_kl", "importance_weight", "far_fraction", "kl", "value_error",
                    "policy_scale", "beta", "c_max"):
            torch.testing.assert_close(f[key], e[key].reshape(f[key].shape), rtol=RTOL, atol=LOSS_ATOL,
                                       msg=lambda m, key=key, step=step: f"step {step}, {key}: {m}")
    _assert_same(eager, fused)
    assert fused.steps_done == eager.steps_done == 40
    assert fused.diagnostics(f).keys() == eager.diagnostics(e).keys()


def _through_a_file(state: dict) -> dict:
    """A checkpoint as a resumed run reads it (an optimizer's load_state_dict would share the tensors otherwise)."""
    f = io.BytesIO()
    torch.save(state, f)
    f.seek(0)
    return torch.load(f, weights_only=False)


@pytest.mark.parametrize("compile_graph", [False, pytest.param(True, marks=[pytest.mark.slow, pytest.mark.inductor])])
@pytest.mark.numerics
def test_several_steps_per_graph_are_the_eager_steps(one_thread, compile_graph):
    """Batches of owed steps taken 4 to a graph (V(s_T) of sampled truncated ends, beta, c_max and the far count
    updated inside it), single steps where a periodic pass of the memory (every 7 and 15 steps here) would fall
    inside a graph: the same steps as the eager ones."""
    eager, fused = _trainer(False), _trainer(True, compile_graph)
    calls = []
    graph = fused._fused._graph
    fused._fused._graph = lambda ends: lambda *a: calls.append(len(a[6])) or graph(ends)(*a)
    for n in (13, 9, 18):  # 40 steps, as a run's batches owe them
        e, f = eager.take_steps(n), fused.take_steps(n)
    assert sum(calls) == 40 and calls.count(4) >= 5  # blocks of 4 did happen, around the periodic passes
    for key in ("loss_policy", "loss_value", "loss_kl", "beta", "c_max"):
        torch.testing.assert_close(f[key], e[key].reshape(f[key].shape), rtol=RTOL, atol=LOSS_ATOL)
    _assert_same(eager, fused)
    sa, sb = eager.buffer.storage, fused.buffer.storage
    torch.testing.assert_close(sa._ep_final_value, sb._ep_final_value, rtol=RTOL, atol=ATOL)  # V(s_T) refreshed
    assert not torch.equal(sa._ep_final_value, _trainer(False).buffer.storage._ep_final_value)


@pytest.mark.numerics
def test_minibatches_with_more_truncated_ends_than_the_graph_refreshes_take_the_every_row_graph(one_thread):
    """The graph refreshes V(s_T) on ``ends_per_step`` rows a minibatch; with one, the minibatches that sample no
    or one truncated end take it and those that sample two or more the graph that refreshes every row: both the
    eager steps (which refresh exactly the sampled ends)."""
    eager, fused = _trainer(False), _trainer(True, compile_graph=False, ends_per_step=1)
    seen, choose = [], fused._fused._ends

    def recorded(slots):  # which graph each call took, and the ends of its minibatches
        ends = choose(slots)
        seen.append((ends, fused.buffer.storage.truncated_ends(slots).sum(-1).tolist()))
        return ends

    fused._fused._ends = recorded
    for n in (13, 9, 18):
        eager.take_steps(n), fused.take_steps(n)
    counts = [c for _, per_step in seen for c in per_step]
    assert {0, 1} <= set(counts) and max(counts) >= 2  # the three cases happened
    assert all((ends == 1) == (max(per_step) <= 1) for ends, per_step in seen)
    assert {ends for ends, _ in seen} == {1, 32}
    _assert_same(eager, fused)
    torch.testing.assert_close(eager.buffer.storage._ep_final_value, fused.buffer.storage._ep_final_value,
                               rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("fraction", [0.0, 0.02, 0.3, 1.0])
def test_the_ends_a_graph_refreshes_come_first_in_row_order(fraction):
    """`ends_first` is the stable partition of a minibatch's rows, ends first: the first ``ends`` of
    ``sort(~truncated, stable=True)``, whatever the number of ends (none, a few, more than ``ends``, all)."""
    from navrl.vracer.fused_step import ends_first

    generator = torch.Generator().manual_seed(7)
    for _ in range(20):
        truncated = torch.rand(256, generator=generator) < fraction
        for ends in (1, 16, 256):
            expected = torch.sort(torch.logical_not(truncated).to(torch.uint8), stable=True).indices[:ends]
            assert torch.equal(ends_first(truncated, ends), expected)


def test_a_graph_of_steps_stops_where_the_eager_steps_stop(one_thread):
    """A learning rate that blows the weights up after the first step: the eager steps raise at step 1, and so
    does a graph of 4, having applied exactly the first step (nothing of the second, the memory included)."""
    eager = _trainer(False, lr=1e30)
    fused = _trainer(True, compile_graph=False, lr=1e30)
    for trainer in (eager, fused):
        with pytest.raises(NonFiniteError, match="at gradient step 1"):
            trainer.take_steps(4)
    assert eager.steps_done == fused.steps_done == 1 and eager.buffer.gradient_steps == fused.buffer.gradient_steps
    _assert_same(eager, fused)


@pytest.mark.numerics
def test_a_fused_run_resumes_eager_and_back(one_thread):
    """The fused step keeps torch's Adam state in the optimizer, so checkpoints are the eager step's."""
    fused = _trainer(True, compile_graph=False)
    for _ in range(10):
        fused.step()
    eager = _trainer(False)
    eager.load_state_dict(_through_a_file(fused.state_dict()))
    again = _trainer(True, compile_graph=False)
    again.load_state_dict(_through_a_file(eager.state_dict()))
    for _ in range(5):
        eager.step(), again.step()
    _assert_same(eager, again)


@pytest.mark.numerics
def test_a_fused_trainer_that_has_stepped_loads_a_checkpoint(one_thread):
    """The fused step keeps its views of the parameters and of Adam's state between calls; a checkpoint loaded
    after some steps replaces Adam's tensors, and the next steps start from the loaded ones, as eager steps do."""
    source = _trainer(False)
    for _ in range(6):
        source.step()
    checkpoint = source.state_dict()
    fused = _trainer(True, compile_graph=False)
    for _ in range(3):  # its views exist now
        fused.step()
    fused.load_state_dict(_through_a_file(checkpoint))
    eager = _trainer(False)
    eager.load_state_dict(_through_a_file(checkpoint))
    for _ in range(5):
        eager.step(), fused.step()
    _assert_same(eager, fused)


@pytest.mark.parametrize("on_nonfinite", ["stop", "skip"])
def test_a_non_finite_fused_step_applies_nothing(one_thread, on_nonfinite):
    trainer = _trainer(True, compile_graph=False, on_nonfinite=on_nonfinite)
    trainer.step()
    with torch.no_grad():
        trainer.loss.actor_critic.head.weight[0, 0] = float("nan")
    params = [p.detach().clone() for p in trainer.loss.actor_critic.parameters()]
    state = [{k: v.clone() for k, v in trainer.optimizer.state[p].items()}
             for p in trainer.loss.actor_critic.parameters()]
    replay = trainer.buffer.storage.replay_fields(trainer.buffer.storage.live_slots())
    steps = trainer.buffer.gradient_steps
    if on_nonfinite == "stop":
        with pytest.raises(NonFiniteError, match="non-finite loss at gradient step 1"):
            trainer.step()
    else:
        trainer.step()
        assert trainer.skipped_steps == 1 and trainer.steps_done == 2
    for p, before, s in zip(trainer.loss.actor_critic.parameters(), params, state, strict=True):
        torch.testing.assert_close(p.detach(), before, equal_nan=True, rtol=0, atol=0)
        for key, value in trainer.optimizer.state[p].items():
            torch.testing.assert_close(value, s[key], equal_nan=True, rtol=0, atol=0)
    after = trainer.buffer.storage.replay_fields(trainer.buffer.storage.live_slots())
    for key in replay:
        torch.testing.assert_close(after[key], replay[key], equal_nan=True, rtol=0, atol=0)
    assert trainer.buffer.gradient_steps == steps  # no ReF-ER update either


def test_the_fused_step_refuses_what_it_cannot_run():
    from navrl.vracer.fused_step import FusedVRACERStep

    trainer = _trainer(False)
    sgd = torch.optim.SGD(trainer.loss.actor_critic.parameters(), lr=0.1)
    with pytest.raises(ValueError, match="torch.optim.Adam"):
        FusedVRACERStep(trainer.loss, trainer.buffer, sgd)
    decay = torch.optim.Adam(trainer.loss.actor_critic.parameters(), lr=0.1, weight_decay=0.1)
    with pytest.raises(ValueError, match="weight_decay"):
        FusedVRACERStep(trainer.loss, trainer.buffer, decay)
    adam = torch.optim.Adam(trainer.loss.actor_critic.parameters(), lr=0.1)
    sampler, trainer.buffer._sampler = trainer.buffer._sampler, object()
    with pytest.raises(ValueError, match="DistinctUniformSampler"):
        FusedVRACERStep(trainer.loss, trainer.buffer, adam)
    trainer.buffer._sampler = sampler
    partial = torch.optim.Adam(list(trainer.loss.actor_critic.parameters())[:2], lr=0.1)
    with pytest.raises(ValueError, match="exactly the loss network's parameters"):
        FusedVRACERStep(trainer.loss, trainer.buffer, partial)


def test_a_graph_of_steps_never_straddles_a_periodic_pass():
    """The memory recounts its far steps every 7 steps and recomputes everything every 15 here: a 4-step graph is
    taken only when neither falls before its last step, and never for fewer than 4 owed steps."""
    trainer = _trainer(True, compile_graph=False)
    fused, schedule = trainer._fused, trainer.buffer.schedule
    taken = []
    for done in range(30):
        schedule.step = done
        taken.append(fused.block(10))
    blocked = [d for d, k in enumerate(taken) if k == 4]
    assert blocked and all(k in (1, 4) for k in taken)
    for d in blocked:  # no multiple of 7 or 15 among the counts after its first three steps
        assert not any(c % 7 == 0 or c % 15 == 0 for c in range(d + 1, d + 4))
    assert taken[0] == 4 and taken[4] == 1 and taken[3] == 4  # counts 1..4 fine; 5..8 holds 7
    schedule.step = 0
    assert fused.block(3) == 1
