"""The actor and critics of the TorchRL learners (SAC, PPO): an MLP to a tanh-squashed Gaussian heading, inputs
normalised.

Our swimmers steer by a heading θ (`NavigationEnv`'s action, an angle).  A squashed Gaussian needs a bounded
interval; :data:`HEADING_RANGE` is one full turn centred on "straight at the target" of the cylinder tasks (start
below, target above: θ = π/2), so every heading is reachable without saturating and the interval's seam lies at
θ = −π/2, swimming straight away from the target.  The normaliser is a frozen pair of buffers (``loc``, ``scale``)
set once from a random-heading rollout of the training env (`observation_moments`), so an exported actor carries it.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule
from torch import Tensor, nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from navrl.vracer.networks import ObservationNormalizer

__all__ = ["ACTIVATIONS", "HEADING_RANGE", "SCALES", "Critic", "TanhNormalNet", "copy_normalizer",
           "make_tanh_normal_actor", "observation_moments", "task_actor"]

#: (low, high) of the squashed heading: one turn centred on θ = π/2
HEADING_RANGE = (-0.5 * math.pi, 1.5 * math.pi)
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "softsign": nn.Softsign}


#: how the Gaussian's scale is made: from the observation (SAC's actor) or one learned vector (PPO's)
SCALES = ("state", "independent")


class TanhNormalNet(nn.Module):
    """``observation -> (loc, scale)``: normaliser, MLP, then the scale either from the MLP (``scale="state"``:
    TorchRL's ``NormalParamExtractor``, a biased softplus floored at ``scale_lb``; SAC) or state-independent
    (``scale="independent"``: TorchRL's ``AddStateIndependentNormalScale``, exp of a learned vector; PPO)."""

    def __init__(self, obs_dim: int, action_dim: int = 1, hidden: tuple[int, ...] = (256, 256),
                 activation: str = "relu", scale_lb: float = 0.1, scale: str = "state"):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
        if scale not in SCALES:
            raise ValueError(f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.normalizer = ObservationNormalizer(obs_dim)
        out = 2 * action_dim if scale == "state" else action_dim
        self.mlp = MLP(in_features=obs_dim, out_features=out, num_cells=list(hidden),
                       activation_class=ACTIVATIONS[activation])
        self.extract = (NormalParamExtractor(scale_lb=scale_lb) if scale == "state"
                        else AddStateIndependentNormalScale(action_dim, scale_lb=scale_lb))

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor]:
        return self.extract(self.mlp(self.normalizer(observation)))


class Critic(nn.Module):
    """A value ``V(o)`` or action value ``Q(o, a)`` MLP on the actor's normalised inputs: the observation through
    a (frozen) normaliser, the heading mapped from `HEADING_RANGE` to [−1, 1] (the interval TorchRL's
    continuous-control defaults assume)."""

    def __init__(self, normalizer: ObservationNormalizer, hidden: tuple[int, ...], activation: str,
                 action_dim: int = 0):
        super().__init__()
        self.normalizer = normalizer
        self.action_dim = int(action_dim)
        self.mlp = MLP(in_features=normalizer.loc.numel() + self.action_dim, out_features=1,
                       num_cells=list(hidden), activation_class=ACTIVATIONS[activation])

    def forward(self, observation: Tensor, action: Tensor | None = None) -> Tensor:
        x = self.normalizer(observation)
        if self.action_dim:
            low, high = HEADING_RANGE
            x = torch.cat([x, (2.0 * action - (low + high)) / (high - low)], dim=-1)
        return self.mlp(x)


def copy_normalizer(net: TanhNormalNet) -> ObservationNormalizer:
    """A frozen copy of an actor's normaliser for its critics (the same numbers, its own buffers)."""
    out = ObservationNormalizer(net.obs_dim)
    out.load_state_dict(net.normalizer.state_dict())
    return out


def make_tanh_normal_actor(obs_dim: int, action_dim: int = 1, *, hidden: tuple[int, ...] = (256, 256),
                           activation: str = "relu", scale_lb: float = 0.1, scale: str = "state",
                           low: float = HEADING_RANGE[0], high: float = HEADING_RANGE[1],
                           return_log_prob: bool = False) -> tuple[TanhNormalNet, ProbabilisticActor]:
    """(network, TorchRL ``ProbabilisticActor``): reads ``"observation"``, writes ``"loc"``, ``"scale"``,
    ``"action"`` (and ``"action_log_prob"`` with `return_log_prob`, which PPO's loss needs from collection).
    Under ``ExplorationType.DETERMINISTIC`` the action is the squashed mean."""
    net = TanhNormalNet(obs_dim, action_dim, hidden, activation, scale_lb, scale)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhNormal,
                               distribution_kwargs={"low": float(low), "high": float(high)},
                               return_log_prob=return_log_prob)
    return net, actor


def task_actor(sensors: str, task, seed: int, *, envs: int = 64, sensor_noise: float = 0.0, **actor_kwargs
               ) -> tuple[TanhNormalNet, ProbabilisticActor]:
    """`make_tanh_normal_actor` for a sensor set on a task: initialised from `seed`, its normaliser set from a
    random-heading rollout of `envs` swimmers of the task (what SAC's and PPO's recipes train)."""
    from envs.navigation import NavigationEnv
    from envs.navigation.sensors import resolve_sensors

    torch.manual_seed(seed)
    net, actor = make_tanh_normal_actor(sum(s.dim for s in resolve_sensors(sensors)), 1, **actor_kwargs)
    kw = {"relative_noise": sensor_noise} if sensor_noise else {}
    env = NavigationEnv(envs, sensors=sensors, config=task, seed=seed, **kw)
    net.normalizer.update_(*observation_moments(env, seed=seed))
    return net, actor


@torch.no_grad()
def observation_moments(env, steps: int = 200, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Mean and std of the observations of `env` under uniformly random headings over `steps` steps of its whole
    swimmer batch (episodes reset as they end): what an actor's frozen normaliser is set to."""
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    low, high = HEADING_RANGE

    def random_heading(td: TensorDictBase) -> TensorDictBase:
        shape = td.get("observation").shape[:-1]
        return td.set("action", (low + (high - low) * torch.rand(*shape, 1, generator=gen)).to(td.device))

    rollout = env.rollout(steps, random_heading, break_when_any_done=False)
    obs = rollout.get("observation").reshape(-1, rollout.get("observation").shape[-1]).float()
    return obs.mean(0), obs.std(0)
