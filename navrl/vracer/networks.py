"""The V-RACER network: one MLP trunk with value, mean and std heads, and its TensorDict wrappers.

Plain ``nn.Linear`` layers and no hidden state, so K copies stack with ``torch.func.stack_module_state`` (or
batched matmuls) for multi-seed training.  The observation normaliser is a pair of buffers inside the network:
it is saved with ``state_dict`` and travels with collector weight synchronisation.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.modules import ProbabilisticActor

from navrl.vracer.distributions import RedrawnNormal

if TYPE_CHECKING:
    from tensordict.utils import NestedKey
    from torchrl.data import TensorSpec

__all__ = ["ActorCritic", "ActorCriticNet", "ObservationNormalizer", "actor_critic_module", "actor_critic_modules",
           "make_actor_critic"]

_ACTIVATIONS = {"softsign": nn.Softsign, "tanh": nn.Tanh, "relu": nn.ReLU}


class ObservationNormalizer(nn.Module):
    """``(x - loc) / scale`` with ``loc``/``scale`` buffers set from the replay memory's statistics."""

    def __init__(self, dim: int, min_scale: float = 1e-4):
        super().__init__()
        self.min_scale = float(min_scale)
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.loc) / self.scale

    @torch.no_grad()
    def update_(self, mean: Tensor, std: Tensor, weight: float = 1.0) -> None:
        """Move towards the given moments: ``loc += w (mean - loc)``, ``scale = (1 - w) scale + w std`` (smarties)."""
        self.loc.add_(weight * (mean.to(self.loc) - self.loc))
        self.scale.mul_(1.0 - weight).add_(weight * std.to(self.scale)).clamp_(min=self.min_scale)


class ActorCriticNet(nn.Module):
    """``obs -> (loc, scale, state_value)`` through a shared trunk and one linear head of ``2 * action_dim + 1``.

    ``scale = softplus(raw)``; the head is initialised small (weights x ``output_init_scale``, zero bias) with the
    std bias set so that the initial ``scale`` is ``init_scale`` (the spec's sqrt(0.2)).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: tuple[int, ...] = (128, 128),
        activation: str = "softsign",
        init_scale: float = math.sqrt(0.2),
        output_init_scale: float = 0.1,
    ):
        super().__init__()
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.normalizer = ObservationNormalizer(obs_dim)
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), _ACTIVATIONS[activation]()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, 2 * action_dim + 1)
        with torch.no_grad():
            self.head.weight.mul_(output_init_scale)
            self.head.bias.zero_()
            self.head.bias[action_dim : 2 * action_dim] = math.log(math.expm1(init_scale))

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        out = self.head(self.trunk(self.normalizer(observation)))
        a = self.action_dim
        return out[..., :a], nn.functional.softplus(out[..., a : 2 * a]), out[..., 2 * a :]


class _ValueOnly(nn.Module):
    def __init__(self, net: ActorCriticNet):
        super().__init__()
        self.net = net

    def forward(self, observation: Tensor) -> Tensor:
        return self.net(observation)[2]


class ActorCritic(NamedTuple):
    """The network and its TensorDict views (sharing parameters)."""

    net: ActorCriticNet
    policy: ProbabilisticActor  # writes loc, scale, state_value, action
    value: TensorDictModule  # writes state_value
    module: TensorDictModule  # writes loc, scale, state_value: what VRACERLoss takes


def make_actor_critic(
    obs_dim: int,
    action_dim: int,
    *,
    action_spec=None,
    observation_key="observation",
    action_key="action",
    **net_kwargs,
) -> ActorCritic:
    """Build :class:`ActorCriticNet` and wrap it: a ``ProbabilisticActor`` for collectors, a value module for the loss.

    The actor writes the behaviour ``loc``/``scale`` (what the ReF-ER memory stores as mu) and ``state_value``
    alongside the sampled ``action``.  Its distribution is :class:`RedrawnNormal`; under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the action is the mean.
    """
    net = ActorCriticNet(obs_dim, action_dim, **net_kwargs)
    return ActorCritic(net, *actor_critic_modules(net, action_spec=action_spec, observation_key=observation_key,
                                                   action_key=action_key))


def actor_critic_module(net: nn.Module, observation_key: NestedKey = "observation") -> TensorDictModule:
    """``net`` as a TensorDict module ``observation -> (loc, scale, state_value)``: what the actor samples from and
    what :class:`~navrl.vracer.loss.VRACERLoss` evaluates."""
    return TensorDictModule(net, in_keys=[observation_key], out_keys=["loc", "scale", "state_value"])


def actor_critic_modules(
    net: nn.Module, *, action_spec: TensorSpec | None = None, observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> tuple[ProbabilisticActor, TensorDictModule, TensorDictModule]:
    """The policy, value and loss views of any module mapping ``observation -> (loc, scale, state_value)``.

    Shared by :func:`make_actor_critic` and the per-run views of stacked networks
    (``navrl.experiment.stacked_runs``), so that a run acts through exactly the modules (and the same
    ``RedrawnNormal`` noise draws) a single run uses.
    """
    module = actor_critic_module(net, observation_key)
    policy = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        distribution_class=RedrawnNormal,
        spec=action_spec,
        return_log_prob=False,
    )
    value = TensorDictModule(_ValueOnly(net), in_keys=[observation_key], out_keys=["state_value"])
    return policy, value, module
