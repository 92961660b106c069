"""Many runs in one process: K runs trained together with stacked parameters.

``train_many(configs)`` trains what ``[train(cfg) for cfg in configs]`` trains (``workers=0``), in one process:

* :class:`StackedActorCritic` — the K networks as stacked ``[K, ...]`` tensors, evaluated with ``torch.func.vmap``
  over the unchanged ``ActorCriticNet.forward``; per-run views for acting and bootstrapping;
* :class:`StackedAdam` — K independent Adams (own step counts, own annealed learning rates, runs that do not
  step stay untouched) applied by torch's fused Adam kernel in one call;
* :class:`MemoryArena` / :class:`ArenaEpisodeStorage` — each run's ReF-ER memory is an ordinary
  ``EpisodeStorage`` whose tensors are slice k of shared arena tensors, so the per-step memory kernels run once
  for all runs;
* :class:`StackedVRACER` — the stacked gradient step;
* :func:`train_many` — the training loop (``navrl.train.train`` for K runs);
* :func:`plan_processes` / :func:`train_in_processes` — many stacks on a few cores, one process per core.
"""

from .arena import ArenaEpisodeStorage, MemoryArena, arena_gather, arena_replay_update
from .learner import StackedVRACER, stacked_vracer_core
from .schedule import ProcessPlan, plan_processes, train_in_processes
from .stacked_adam import StackedAdam
from .stacked_net import RunView, StackedActorCritic
from .trainer import (
    PER_RUN_FIELDS,
    MultiRunTrainer,
    RunRNG,
    check_stackable,
    configs_for_seeds,
    observation_dim,
    train_many,
)

__all__ = [
    "PER_RUN_FIELDS",
    "ArenaEpisodeStorage",
    "MemoryArena",
    "MultiRunTrainer",
    "ProcessPlan",
    "RunRNG",
    "RunView",
    "StackedAdam",
    "StackedActorCritic",
    "StackedVRACER",
    "arena_gather",
    "arena_replay_update",
    "check_stackable",
    "configs_for_seeds",
    "observation_dim",
    "plan_processes",
    "stacked_vracer_core",
    "train_in_processes",
    "train_many",
]
