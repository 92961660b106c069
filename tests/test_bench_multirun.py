"""`benchmarks/bench_multirun.py`'s hand-written variant of the stacked core (`baddbmm` layers instead of `vmap`)
computes what the library's `vracer_core` computes, for every penalty, so the variant it times stays the same
arithmetic as the step it is compared with (no timing is asserted)."""

from __future__ import annotations

import pytest
import torch
from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)

from navrl.vracer.loss import CORE_KEYS, vracer_core
from navrl.vracer.networks import ActorCriticNet
from navrl.vracer.refer import PENALTIES
from navrl.vracer.stacked_net import StackedActorCritic

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numerics]

B = 64
LOSS_RTOL = B * torch.finfo(torch.float32).eps  # other GEMM kernels, other summation orders (docs/testing.md)


@pytest.mark.parametrize("penalty", PENALTIES)
@pytest.mark.parametrize("kl_direction", ["behavior_current", "current_behavior"])
def test_the_baddbmm_variant_is_the_vmapped_core(penalty, kl_direction):
    torch.manual_seed(0)
    K, d = 3, 4
    nets = [ActorCriticNet(d, 1) for _ in range(K)]
    for net in nets:
        net.normalizer.update_(torch.randn(d), torch.rand(d) + 0.5)
    stack = StackedActorCritic(nets)
    params, buffers = stack.select(None)
    inputs = (torch.randn(K, B, d), torch.randn(K, B, 1), 0.1 * torch.randn(K, B, 1), torch.rand(K, B, 1) + 0.2,
              torch.randn(K, B), 0.05 + 0.9 * torch.rand(K, 1), 1 + 4 * torch.rand(K, 1))
    ours = vracer_core(stack.functional, params, buffers, *inputs, kl_direction, penalty)
    bench = load_script("benchmarks/bench_multirun.py", "bench_multirun")
    theirs = bench.baddbmm_core(stack.functional, params, buffers, *inputs, kl_direction, penalty)
    assert len(theirs) == len(CORE_KEYS)
    for key, a, b in zip(CORE_KEYS, theirs, ours, strict=True):
        assert a.shape == b.shape, key
        assert (a - b).abs().max() <= LOSS_RTOL * b.abs().max().clamp_min(1e-30), key
