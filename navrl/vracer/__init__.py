"""V-RACER + ReF-ER as TorchRL components, usable on any env with a continuous action.

* `networks` — the actor-critic MLP and its TensorDict views; `distributions` — the redrawn Gaussian policy;
* `replay` / `episode_storage` / `retrace` — the ReF-ER memory: a TorchRL `ReplayBuffer` from a custom writer,
  sampler and storage, with the Retrace targets kept current by a blocked linear recurrence;
* `refer` — the ReF-ER rules and V-RACER surrogate as pure functions; `loss` — `VRACERLoss`;
* `learner` — `VRACERTrainer`, F transitions per gradient step; `stacked_*` / `arena` — the same learner for K runs
  with stacked parameters, one network evaluation per step for all of them.
"""

from .distributions import RedrawnNormal
from .episode_storage import EpisodeStorage
from .learner import VRACERTrainer, evaluate_policy
from .loss import VRACERLoss
from .networks import ActorCritic, ActorCriticNet, ObservationNormalizer, make_actor_critic
from .replay import DistinctUniformSampler, EpisodeWriter, ReFERKeys, ReFERReplayBuffer, sample_distinct

__all__ = [
    "ActorCritic",
    "ActorCriticNet",
    "DistinctUniformSampler",
    "EpisodeStorage",
    "EpisodeWriter",
    "ObservationNormalizer",
    "ReFERKeys",
    "ReFERReplayBuffer",
    "RedrawnNormal",
    "VRACERLoss",
    "VRACERTrainer",
    "evaluate_policy",
    "make_actor_critic",
    "sample_distinct",
]
