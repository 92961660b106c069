"""Actor-critic network, observation normaliser and the redrawn-tail exploration distribution."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from navrl.vracer.distributions import RedrawnNormal
from navrl.vracer.networks import ActorCriticNet, make_actor_critic

pytestmark = pytest.mark.usefixtures("one_thread")


def test_initial_outputs_and_state_dict():
    torch.manual_seed(0)
    net = ActorCriticNet(4, 3)
    loc, scale, value = net(torch.randn(1000, 4) * 3)
    assert loc.shape == (1000, 3) and scale.shape == (1000, 3) and value.shape == (1000, 1)
    assert abs(scale.mean().item() - math.sqrt(0.2)) < 0.01 and (scale - math.sqrt(0.2)).abs().max() < 0.1
    assert loc.abs().max() < 0.3 and value.abs().max() < 0.3  # small output init
    state = net.state_dict()
    assert "normalizer.loc" in state and "normalizer.scale" in state
    # every layer is a plain Linear: easy to stack for multi-seed training
    assert all(isinstance(m, torch.nn.Linear) for m in net.modules() if list(m.parameters(recurse=False)))


def test_normalizer_moves_towards_memory_moments_and_round_trips():
    net = ActorCriticNet(2, 1)
    net.normalizer.update_(torch.tensor([1.0, -2.0]), torch.tensor([3.0, 0.5]), weight=1.0)
    torch.testing.assert_close(net.normalizer(torch.tensor([[4.0, -1.0]])), torch.tensor([[1.0, 2.0]]))
    net.normalizer.update_(torch.tensor([2.0, -2.0]), torch.tensor([1.0, 0.5]), weight=0.25)
    torch.testing.assert_close(net.normalizer.loc, torch.tensor([1.25, -2.0]))
    torch.testing.assert_close(net.normalizer.scale, torch.tensor([2.5, 0.5]))
    other = ActorCriticNet(2, 1)
    other.load_state_dict(net.state_dict())
    torch.testing.assert_close(other.normalizer.scale, torch.tensor([2.5, 0.5]))


def test_redrawn_normal_noise_law():
    torch.manual_seed(0)
    loc, scale = torch.full((200_000, 1), 2.0), torch.full((200_000, 1), 0.5)
    dist = RedrawnNormal(loc, scale)
    xi = (dist.sample() - loc) / scale
    assert xi.abs().max() <= 3.0
    inside = float((xi.abs() <= 1).float().mean())
    p1 = math.erf(1 / math.sqrt(2))  # N(0,1) mass in [-1, 1] plus the uniform share of the redrawn 0.27 %
    expected = p1 + (1 - math.erf(3 / math.sqrt(2))) / 3
    assert abs(inside - expected) < 0.005
    tail = float(((xi.abs() > 2.9) & (xi.abs() <= 3)).float().mean())  # the redraw lifts the far tail
    gauss_tail = math.erf(3 / math.sqrt(2)) - math.erf(2.9 / math.sqrt(2))
    assert tail > gauss_tail
    torch.testing.assert_close(dist.log_prob(loc), torch.distributions.Normal(loc, scale).log_prob(loc).sum(-1))
    torch.testing.assert_close(dist.deterministic_sample, loc)


def test_actor_writes_behaviour_and_deterministic_mode_is_the_mean():
    ac = make_actor_critic(3, 2)
    td = TensorDict({"observation": torch.randn(5, 3)}, [5])
    with set_exploration_type(ExplorationType.RANDOM):
        out = ac.policy(td.clone())
    assert {"loc", "scale", "state_value", "action"} <= set(out.keys())
    assert not torch.equal(out["action"], out["loc"])
    assert ((out["action"] - out["loc"]).abs() <= 3 * out["scale"] + 1e-6).all()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = ac.policy(td.clone())
    torch.testing.assert_close(det["action"], det["loc"])
    torch.testing.assert_close(ac.value(td.clone())["state_value"], out["state_value"])
