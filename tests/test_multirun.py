"""Stacked multi-run training equals separate runs: the whole loop (2 runs vs `train` twice, equal and unequal
budgets, resuming a single run's checkpoint inside a stack) and its pieces (stacked Adam, the vmapped loss).

What is equal, and how (docs/testing.md, "What is equal bit for bit"):

* **Exactly, on any CPU**: everything discrete — the episodes each run collects and their outcomes, frame and
  gradient-step counts, the replay memory's indices and flags, RNG states, resumes.
* **To a stated tolerance**: the floats. A stacked run computes its networks through `vmap` on ``[K, B]``
  batches, which take other GEMM kernels than a single run's ``[B]`` batches (and which kernels depends on the
  CPU's instruction set: bit-for-bit agreement seen on one Intel machine failed on an AMD EPYC with AVX-512). A
  reordered float32 sum of ``n`` terms differs by at most ``~n·eps`` of its terms' magnitudes, so one loss
  evaluation (``n = B = 64``) agrees to ``LOSS_RTOL = B·eps ≈ 7.6e-6`` of each tensor's largest element; over a
  short training run the difference is carried forward through ~1,000 Adam steps and the memory's Retrace
  targets, measured at ≤ 1.2e-5 of each tensor's largest element (the whole checkpoint, AVX-512 and ATen's
  default kernels alike), and compared to ``RUN_RTOL = 1e-4``.  The comparison is norm-wise per tensor
  (``max|a − b| ≤ rtol · max|b|``), not element-wise: an element that is a small difference of large terms
  carries the rounding of the large ones.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.config import VRACERConfig, task_of
from navrl.experiment.factories import make_vracer_learner
from navrl.experiment.single_run import train
from navrl.experiment.stacked_runs import StackedVRACERGroup, check_stackable, train_many
from navrl.vracer.learner import NonFiniteError
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import ActorCriticNet
from navrl.vracer.stacked_adam import StackedAdam
from navrl.vracer.stacked_net import StackedActorCritic

TINY = dict(workers=0, envs_per_worker=16, frames_per_batch=128, warmup_frames=600, batch_size=64, memory_size=4096,
            eval_every=60, eval_episodes=32, final_eval_episodes=64, checkpoint_every=40, compile=False,
            progress=False)


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numerics]


#: float32 rounding of one loss evaluation over a batch of 64 (see the module docstring)
LOSS_RTOL = 64 * torch.finfo(torch.float32).eps
#: the floats of two short training runs whose networks ran through different kernels (see the module docstring)
RUN_RTOL = 1e-4


def assert_same(a, b, where: str = "", rtol: float = 0.0) -> None:
    """Recursive equality of checkpoint or summary contents: integers, booleans, strings and the NaN placeholders
    (values not recorded) exactly; floats exactly at ``rtol = 0``, else norm-wise, ``max|a − b| ≤ rtol · max|b|``
    per tensor (``|a − b| ≤ rtol · |b|`` for a Python float)."""
    if isinstance(a, dict):
        assert set(a) == set(b), f"{where}: keys {sorted(set(a) ^ set(b))}"
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}", rtol)
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]", rtol)
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        if not a.is_floating_point():
            assert torch.equal(a, b), where
        elif rtol == 0.0:  # bit for bit, NaN placeholders included
            torch.testing.assert_close(a, b, rtol=0.0, atol=0.0, equal_nan=True, msg=lambda m: f"{where}: {m}")
        else:
            assert torch.equal(a.isnan(), b.isnan()), f"{where}: NaN placeholders differ"
            finite = ~b.isnan()
            if finite.any():
                x, y = a[finite].double(), b[finite].double()
                diff, scale = (x - y).abs().max().item(), y.abs().max().item()
                assert diff <= rtol * scale, f"{where}: max|a - b| = {diff:.3g} > {rtol:g} * max|b| = {scale:.3g}"
    elif isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            assert math.isnan(a) and math.isnan(b), f"{where}: {a!r} != {b!r}"
        else:
            assert abs(a - b) <= rtol * abs(b), f"{where}: {a!r} != {b!r} (rtol {rtol:g})"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def compare_runs(single_dir: Path, stacked_dir: Path, cfg: VRACERConfig) -> None:
    """A stacked run against the same run alone: what is discrete exactly, the floats to `RUN_RTOL`."""
    a = load_checkpoint(single_dir / cfg.run_name / "checkpoint.pt", kind="training")
    b = load_checkpoint(stacked_dir / cfg.run_name / "checkpoint.pt", kind="training")
    assert b["stacked"] and "stacked" not in a
    for key in ("record", "policy", "learner", "rng", "resumes"):
        assert_same(a[key], b[key], f"{cfg.run_name}/{key}", RUN_RTOL)
    sa = json.loads((single_dir / cfg.run_name / "summary.json").read_text())
    sb = json.loads((stacked_dir / cfg.run_name / "summary.json").read_text())
    for key in ("episodes", "frames", "gradient_steps", "evaluation"):
        assert_same(sa[key], sb[key], key, RUN_RTOL)


def run_both(tmp_path: Path, configs: list[VRACERConfig]) -> tuple[Path, Path, list[dict]]:
    single, stacked = tmp_path / "single", tmp_path / "stacked"
    for cfg in configs:
        train(dataclasses.replace(cfg, out_dir=str(single)))
    summaries = train_many([dataclasses.replace(cfg, out_dir=str(stacked)) for cfg in configs])
    return single, stacked, summaries


def test_two_stacked_runs_equal_two_separate_runs(tmp_path):
    """The acceptance test: a 2-run batch equals 2 separate short `train(cfg)` runs (workers = 0): the same
    episodes, outcomes and counts exactly, the floats to `RUN_RTOL`."""
    configs = [VRACERConfig(sensors="velocity", seed=s, episodes=120, **TINY) for s in (0, 1)]
    single, stacked, summaries = run_both(tmp_path, configs)
    for cfg, summary in zip(configs, summaries, strict=True):
        compare_runs(single, stacked, cfg)
        assert summary["episodes"] >= 120 and summary["gradient_steps"] > 1000 and summary["stacked_runs"] == 2
    # the seeds really are different runs, and the periodic evaluations and checkpoints happened in both
    a, b = (load_checkpoint(stacked / c.run_name / "checkpoint.pt")["policy"]["net"]["head.weight"] for c in configs)
    assert not torch.equal(a, b)
    for cfg in configs:
        run = stacked / cfg.run_name
        assert (run / "policy.pt").exists() and (run / "trajectories.png").exists()
        assert any((stacked / "tensorboard" / cfg.run_name).iterdir())


def test_runs_with_different_budgets_freeze_at_their_own(tmp_path):
    """A run that reaches its budget freezes (no more episodes or steps) while the other goes on; both still
    equal their separate runs."""
    configs = [VRACERConfig(sensors="flow_blind", seed=s, episodes=n, **TINY) for s, n in ((2, 40), (3, 140))]
    single, stacked, summaries = run_both(tmp_path, configs)
    for cfg in configs:
        compare_runs(single, stacked, cfg)
    short, long = summaries
    assert 40 <= short["episodes"] < 140 <= long["episodes"]
    assert short["gradient_steps"] < long["gradient_steps"] / 2


def test_a_single_runs_checkpoint_resumes_inside_a_stack(tmp_path):
    """Checkpoints are per run and in `train`'s format: runs started alone continue stacked exactly as they
    would continue alone, to `RUN_RTOL` (and, by the tests above, stacked checkpoints are the single runs'
    checkpoints).  The
    two runs have different sensor sets of one observation size (vorticity, velocity), which share a stack."""
    first = [VRACERConfig(sensors=name, seed=s, episodes=50, **TINY)
             for name, s in (("vorticity", 4), ("velocity", 5))]
    for cfg in first:
        train(dataclasses.replace(cfg, out_dir=str(tmp_path / "alone")))
    shutil.copytree(tmp_path / "alone", tmp_path / "stacked")
    more = [dataclasses.replace(c, episodes=110, resume=True) for c in first]
    for cfg in more:
        train(dataclasses.replace(cfg, out_dir=str(tmp_path / "alone")))
    summaries = train_many([dataclasses.replace(c, out_dir=str(tmp_path / "stacked")) for c in more])
    for cfg, summary in zip(more, summaries, strict=True):
        compare_runs(tmp_path / "alone", tmp_path / "stacked", cfg)
        assert summary["resumes"] == 1 and summary["episodes"] >= 110


def test_a_stacked_run_learns_only_with_its_stack():
    """A stacked run's learner is a view of the shared one: the loop's group update steps it, it does not alone."""
    configs = [VRACERConfig(sensors="velocity", seed=s, episodes=10, out_dir="unused", **TINY) for s in (0, 1)]
    group = StackedVRACERGroup(configs, task_of(configs[0]))
    try:
        with pytest.raises(TypeError, match="learns with its stack"):
            group.members[0].update(TensorDict({}, []))
        assert [m.algorithm for m in group.members] == ["vracer", "vracer"]
        group.freeze(0)
        assert group.live == {1}
    finally:
        group.close()


def test_a_non_finite_stacked_step_suggests_what_stacked_runs_accept():
    """Stacked runs refuse ``--on-nonfinite skip`` (`check_stackable`), so their non-finite error must not offer it
    as a flag for the same command: it names the run and says to lower the learning rate or train that run alone."""
    configs = [VRACERConfig(sensors="velocity", seed=s, episodes=10, out_dir="unused", **TINY) for s in (0, 1)]
    with pytest.raises(ValueError, match="train a run alone"):
        check_stackable([dataclasses.replace(c, on_nonfinite="skip") for c in configs])
    group = StackedVRACERGroup(configs, task_of(configs[0]))
    try:
        for p in group.stack.parameters():
            p.grad = torch.zeros_like(p)
        with pytest.raises(NonFiniteError) as info:
            group.learner._non_finite((0, 1), torch.tensor([0.0, float("nan")]), None)
    finally:
        group.close()
    message = str(info.value)
    assert info.value.stacked and "non-finite loss at gradient step 0 of velocity_seed1" in message
    assert "cannot skip one run's minibatch" in message and "--set lr=" in message
    assert "train that run alone with --on-nonfinite skip" in message
    single = str(NonFiniteError("gradient", 7))
    assert "--on-nonfinite skip to skip such minibatches" in single and "alone" not in single


def test_a_resumed_run_drops_the_episodes_in_flight(tmp_path):
    """The checkpoint holds steps of episodes in flight; a resumed run (alone or stacked: both go through
    `Run.resume_state`) restarts those episodes, so its memory starts without them.  Kept, they were spliced
    onto the new collector's episodes of the same trajectory ids (a 40,000-episode vorticity stack stopped with
    "an episode grew past max_episode_steps=400" after its third resume)."""
    cfg = VRACERConfig(sensors="velocity", seed=2, episodes=50, out_dir=str(tmp_path), **TINY)
    train(cfg)
    saved = load_checkpoint(tmp_path / cfg.run_name / "checkpoint.pt", kind="training")
    assert len(saved["learner"]["buffer"]["_writer"]["staging"]) > 0  # the checkpoint has episodes in flight
    resumed = dataclasses.replace(cfg, episodes=200, resume=True)
    group = StackedVRACERGroup([resumed], task_of(resumed))
    try:
        group.members[0].load(saved)
        assert group.members[0].buffer.writer.staged_steps == 0
    finally:
        group.close()
    single = make_vracer_learner(resumed, task_of(resumed))
    single.load(saved)
    assert single.trainer.buffer.writer.staged_steps == 0
    summary = train(resumed)
    assert summary["resumes"] == 1 and summary["episodes"] >= 200


#: K Adams in one fused call against K separate ones: the same element-wise arithmetic, but each run's elements sit
#: at other offsets of the vectorised loop (body or tail, which may contract multiply-adds differently), so a
#: few float32 roundings per update apart: 5 updates, compared norm-wise to 1e-6
ADAM_RTOL = 1e-6


def test_stacked_adam_equals_independent_adams():
    """K Adams in one fused call: runs that skip a step stay untouched, each run has its own step count and lr;
    the parameters and moments equal K separate Adams' to `ADAM_RTOL`, the step counts exactly."""
    torch.manual_seed(0)
    K = 3
    shapes = [(5, 4), (5,), (2, 5)]
    stacked = [torch.randn(K, *s, requires_grad=True) for s in shapes]
    singles = [[p.detach()[k].clone().requires_grad_(True) for p in stacked] for k in range(K)]
    adams = [torch.optim.Adam(ps, lr=1e-3, fused=True) for ps in singles]
    opt = StackedAdam(stacked, lr=1e-3)
    schedule = [([0, 1, 2], [1e-3] * 3), ([0, 2], [9e-4, 8e-4]), ([1], [7e-4]), ([0, 1, 2], [6e-4, 5e-4, 4e-4]),
                ([2], [3e-4])]
    for runs, lrs in schedule:
        grads = [torch.randn(K, *s) for s in shapes]
        opt.zero_grad()
        (sum((p * g).sum() for p, g in zip(stacked, grads, strict=True))).backward()
        opt.step(runs, lrs)
        for k, lr in zip(runs, lrs, strict=True):
            adams[k].param_groups[0]["lr"] = lr
            adams[k].zero_grad()
            for p, g in zip(singles[k], grads, strict=True):
                p.grad = g[k].clone()
            adams[k].step()
    for k in range(K):
        for p, q in zip(stacked, singles[k], strict=True):
            assert_same(p.detach()[k], q.detach(), f"run {k}", ADAM_RTOL)
        assert_same(opt.run_state_dict(k), adams[k].state_dict(), f"adam {k}", ADAM_RTOL)
    steps = [int(s) for s in opt.steps[:, 0]]
    assert steps == [3, 3, 4]  # the steps each run took in the schedule above
    # a run's state round-trips through torch.optim.Adam's format
    other = StackedAdam([torch.zeros_like(p) for p in stacked], lr=1e-3)
    other.load_run_state_dict(1, adams[1].state_dict())
    assert_same(other.run_state_dict(1), adams[1].state_dict(), "loaded")  # a copy: bit for bit
    # the foreach implementation (a benchmark variant) agrees to rounding
    init = [torch.randn(K, *s) for s in shapes]
    a, b = ([p.clone().requires_grad_(True) for p in init] for _ in range(2))
    fused, foreach = StackedAdam(a, lr=1e-3), StackedAdam(b, lr=1e-3, fused=False)
    for _ in range(3):
        grads = [torch.randn(K, *s) for s in shapes]
        for optimizer, params in ((fused, a), (foreach, b)):
            for p, g in zip(params, grads, strict=True):
                p.grad = g.clone()
            optimizer.step([0, 1, 2], [1e-3] * 3)
    for p, q, p0 in zip(a, b, init, strict=True):
        assert not torch.equal(p.detach(), p0)  # it moved
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7)


def test_stacked_core_is_the_single_loss_to_rounding():
    """The one `VRACERLoss` over K stacked networks ([K, B], vmap) gives, slice by slice, the losses and gradients
    it gives one run at a time, to `LOSS_RTOL` (B·eps: other GEMM kernels, other summation orders)."""
    torch.manual_seed(1)
    K, B, d = 3, 64, 4
    nets = [ActorCriticNet(d, 1) for _ in range(K)]
    for net in nets:
        net.normalizer.update_(torch.randn(d), torch.rand(d) + 0.5)
    stack = StackedActorCritic(nets)
    obs, action = torch.randn(K, B, d), torch.randn(K, B, 1)
    loc, scale, target = 0.1 * torch.randn(K, B, 1), torch.rand(K, B, 1) + 0.2, torch.randn(K, B)
    beta, c_max = torch.rand(K, 1), 1 + 4 * torch.rand(K, 1)
    stacked = TensorDict({"observation": obs, "action": action, "loc": loc, "scale": scale, "retrace_target": target,
                          "refer_beta": beta, "refer_c_max": c_max}, [K])
    res_k = VRACERLoss(stack)(stacked)
    out = (res_k["loss_policy"], res_k["loss_value"], res_k["loss_kl"])
    (out[0] + out[1] + out[2]).sum().backward()
    for k, net in enumerate(nets):
        td = {"observation": obs[k], "action": action[k], "loc": loc[k], "scale": scale[k],
              "retrace_target": target[k], "refer_beta": beta[k].expand(B), "refer_c_max": c_max[k].expand(B)}
        res = VRACERLoss(net)(TensorDict(td, [B]))
        total = res["loss_policy"] + res["loss_value"] + res["loss_kl"]
        total.backward()
        for i, key in enumerate(("loss_policy", "loss_value", "loss_kl")):
            assert_same(res[key].detach(), out[i][k].detach(), key, LOSS_RTOL)
        for name, p in net.named_parameters():
            assert not torch.equal(p.grad, torch.zeros_like(p.grad)), name
            assert_same(p.grad, stack.params[name].grad[k], name, LOSS_RTOL)


def test_check_stackable_says_what_differs(tmp_path):
    base = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), **TINY)
    check_stackable([base, dataclasses.replace(base, seed=1, episodes=7)])
    with pytest.raises(ValueError, match="lr"):
        check_stackable([base, dataclasses.replace(base, seed=1, lr=3e-4)])
    check_stackable([base, dataclasses.replace(base, seed=1, sensors="vorticity")])  # both 4 observed values
    with pytest.raises(ValueError, match="observation size"):
        check_stackable([base, dataclasses.replace(base, seed=1, sensors="flow_blind")])
    with pytest.raises(ValueError, match="workers=0"):
        check_stackable([dataclasses.replace(base, workers=1)])
    with pytest.raises(ValueError, match="same directory"):
        check_stackable([base, dataclasses.replace(base, episodes=7)])
    with pytest.raises(ValueError, match="one architecture"):
        StackedActorCritic([ActorCriticNet(4, 1), ActorCriticNet(4, 1, hidden=(64, 64))])


@pytest.mark.slow
def test_compiled_stacked_runs_match_compiled_separate_runs(tmp_path):
    """With the default `compile=True` the stacked and single kernels are compiled differently (fused, reordered
    float ops), so the runs agree to floating-point noise, not bit for bit: same episodes and steps, returns and
    weights within the tolerance measured on this budget (max |Δ| of the weights ~1e-6 after ~2.5k steps)."""
    configs = [VRACERConfig(sensors="velocity", seed=s, episodes=120, **{**TINY, "compile": True}) for s in (0, 1)]
    single, stacked, _ = run_both(tmp_path, configs)
    for cfg in configs:
        a = load_checkpoint(single / cfg.run_name / "checkpoint.pt")
        b = load_checkpoint(stacked / cfg.run_name / "checkpoint.pt")
        assert a["record"]["returns"].shape == b["record"]["returns"].shape
        torch.testing.assert_close(a["record"]["returns"], b["record"]["returns"], rtol=1e-3, atol=1e-2)
        assert torch.equal(a["record"]["success"], b["record"]["success"])
        for name, w in a["policy"]["net"].items():
            torch.testing.assert_close(w, b["policy"]["net"][name], rtol=1e-3, atol=1e-4)


def test_a_stack_of_one_is_the_run_alone(tmp_path):
    """`train_many` of one config trains it with the single run's learner (the fused step when compiled): its
    checkpoint is a single run's and everything in it is what `train(cfg)` wrote, bit for bit (the same loop,
    learner and kernels)."""
    cfg = VRACERConfig(sensors="vorticity", seed=4, episodes=60, **TINY)
    single, stacked, (summary,) = run_both(tmp_path, [cfg])
    a = load_checkpoint(single / cfg.run_name / "checkpoint.pt", kind="training")
    b = load_checkpoint(stacked / cfg.run_name / "checkpoint.pt", kind="training")
    assert "stacked" not in b and "stacked_runs" not in summary and "phase_seconds" in summary
    for key in ("record", "policy", "learner", "rng", "resumes"):
        assert_same(a[key], b[key], f"{cfg.run_name}/{key}", 0.0)
    sa, sb = (json.loads((d / cfg.run_name / "summary.json").read_text()) for d in (single, stacked))
    assert sa["evaluation"] == sb["evaluation"] and sa["gradient_steps"] == sb["gradient_steps"]
