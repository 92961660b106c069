"""navrl: learn to steer a fixed-speed swimmer through an unsteady cylinder wake with V-RACER and ReF-ER.

* `navrl.vracer` — the algorithm as TorchRL components (network, ReF-ER memory, loss, learner; stacked runs);
* `navrl.experiment` — navigation experiments: config, factories, a run's lifecycle, single and stacked training,
  evaluation, export, figures, the study;
* `navrl.planning` — the time-optimal (Hamilton-Jacobi) yardstick;
* `navrl.backends` — Ray collectors and sweeps.

The algorithm's pieces are re-exported here: ``from navrl import ReFERReplayBuffer, VRACERLoss``.
"""

from .vracer import (
    ActorCritic,
    ActorCriticNet,
    DistinctUniformSampler,
    EpisodeStorage,
    EpisodeWriter,
    ObservationNormalizer,
    RedrawnNormal,
    ReFERKeys,
    ReFERReplayBuffer,
    VRACERLoss,
    VRACERTrainer,
    evaluate_policy,
    make_actor_critic,
    sample_distinct,
)

__version__ = "0.1.0"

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
