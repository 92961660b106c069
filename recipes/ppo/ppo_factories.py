"""What `train_ppo.py` is built from: its config (TorchRL's PPO defaults) and the actor, critic, GAE, loss and
optimiser.  Only `train_ppo.py` imports this module.

Hyper-parameters: TorchRL's ``sota-implementations/ppo`` MuJoCo defaults — 2,048 transitions per batch, 10 epochs
of minibatches of 64, lr 3·10⁻⁴ annealed linearly to 0 over the run, γ = 0.99, GAE λ = 0.95, clip ε = 0.2,
critic coefficient 0.25, entropy coefficient 0.01, L2 critic loss, normalised advantages, gradient norm clipped
at 0.5, 64 × 64 tanh MLPs for actor and critic, a state-independent policy scale.  The annealing runs over the
run's episode budget (TorchRL's over its frame budget: ours is counted in episodes).  Collection is synchronous
(one worker, `--sync-collector`), so each batch comes from the policy of the last update.  Nothing here was tuned
on the navigation task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torchrl.modules import ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from envs.navigation import NavigationConfig
from navrl.experiment.config import RunConfig
from navrl.policies.tanh_normal import Critic, copy_normalizer, task_actor


@dataclass
class PPOConfig(RunConfig):
    """A PPO run: `RunConfig` plus TorchRL's PPO defaults (module docstring)."""

    ALGORITHM: ClassVar[str] = "ppo"

    frames_per_batch: int = field(default=2048, metadata={"help": "transitions per collected batch (all workers)"})
    sync_collector: bool = field(default=True, metadata={"help": "MultiSyncCollector instead of MultiAsync "
                                                                 "(PPO learns on-policy)"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate"})
    anneal_lr: bool = field(default=True, metadata={"help": "anneal lr linearly to 0 over the episode budget"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_epsilon: float = field(default=0.2, metadata={"help": "PPO clip range"})
    critic_coef: float = field(default=0.25, metadata={"help": "weight of the critic loss"})
    entropy_coef: float = field(default=0.01, metadata={"help": "weight of the entropy bonus"})
    ppo_epochs: int = field(default=10, metadata={"help": "passes over each collected batch"})
    mini_batch_size: int = field(default=64, metadata={"help": "transitions per gradient step"})
    max_grad_norm: float = field(default=0.5, metadata={"help": "gradient norm clip"})
    hidden: tuple[int, ...] = field(default=(64, 64), metadata={"help": "hidden layer widths (actor and critic)"})
    activation: str = field(default="tanh", metadata={"help": "tanh, relu or softsign"})
    scale_lb: float = field(default=1e-8, metadata={"help": "lower bound of the policy's Gaussian scale"})


def make_actor(cfg: PPOConfig, task: NavigationConfig):
    """(actor network, actor module): the squashed Gaussian heading with a state-independent scale, writing the
    action's log-probability for the loss; its normaliser set from a random-heading rollout of the task."""
    return task_actor(cfg.sensors, task, cfg.seed, envs=cfg.envs_per_worker, sensor_noise=cfg.sensor_noise,
                      hidden=tuple(cfg.hidden), activation=cfg.activation, scale_lb=cfg.scale_lb,
                      scale="independent", return_log_prob=True)


def make_critic(cfg: PPOConfig, actor_net) -> ValueOperator:
    """V(o) on the actor's normalised observation."""
    return ValueOperator(Critic(copy_normalizer(actor_net), tuple(cfg.hidden), cfg.activation),
                         in_keys=["observation"], out_keys=["state_value"])


def make_loss(cfg: PPOConfig, actor, critic) -> tuple[ClipPPOLoss, GAE]:
    """TorchRL's `ClipPPOLoss` and the GAE that writes its advantages and value targets."""
    loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
                       critic_coeff=cfg.critic_coef, loss_critic_type="l2", normalize_advantage=True)
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    return loss, advantage


def make_optimizer(cfg: PPOConfig, loss: ClipPPOLoss) -> torch.optim.Adam:
    return torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=cfg.lr)
