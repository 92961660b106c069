"""The torch.compile paths (buffer kernels, loss) compute what the eager ones do (slow: compilation)."""

import pytest
import torch
from synthetic_episodes import episodes  # tests/ is on sys.path (pytest prepends it)
from tensordict import TensorDict

from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import ActorCriticNet, make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer


@pytest.mark.numerics
@pytest.mark.slow
def test_compiled_buffer_kernels_match_eager():
    torch.set_num_threads(1)
    value = make_actor_critic(3, 1).value
    buffers = [ReFERReplayBuffer(400, batch_size=32, max_episode_steps=30, block_size=8, seed=4, compile=c,
                                 full_recompute_interval=10) for c in (False, True)]
    for b in buffers:
        b.value_network = value
        b.extend(episodes())
    g = [torch.Generator().manual_seed(1) for _ in buffers]
    for _ in range(25):
        samples = [b.sample() for b in buffers]
        assert torch.equal(samples[0]["index"], samples[1]["index"])
        torch.testing.assert_close(samples[0]["retrace_target"], samples[1]["retrace_target"])
        for b, s, gen in zip(buffers, samples, g, strict=True):
            s["importance_weight"] = torch.exp(torch.randn(32, generator=gen))
            s["state_value"] = torch.randn(32, generator=gen)
            b.update_replayed(s)
    s0, s1 = (b.storage for b in buffers)
    slots = s0.live_slots()
    for key in ("importance_weight", "state_value", "retrace_target"):
        torch.testing.assert_close(s0.replay_fields(slots)[key], s1.replay_fields(slots)[key])
    torch.testing.assert_close(s0.targets(slots), s1.targets(slots))
    assert s0.far_count == s1.far_count and buffers[0].beta == buffers[1].beta


@pytest.mark.numerics
@pytest.mark.slow
def test_compiled_loss_matches_eager():
    torch.manual_seed(0)
    net = ActorCriticNet(3, 1, output_init_scale=1.0)
    n = 64
    td = TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 1), "loc": 0.3 * torch.randn(n, 1),
                     "scale": torch.rand(n, 1) + 0.3, "retrace_target": torch.randn(n),
                     "refer_beta": torch.full((n,), 0.8), "refer_c_max": torch.full((n,), 1.7)}, [n])
    results = []
    for compile in (False, True):
        loss = VRACERLoss(net, compile=compile)
        out = loss(td.clone())
        total = out["loss_policy"] + out["loss_value"] + out["loss_kl"]
        results.append((out, torch.autograd.grad(total, list(net.parameters()))))
    (o0, g0), (o1, g1) = results
    for key in o0.keys():
        torch.testing.assert_close(o0[key], o1[key], rtol=1e-5, atol=1e-6)
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
