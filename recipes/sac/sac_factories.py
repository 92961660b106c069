"""What `train_sac.py` is built from: its config (TorchRL's SAC defaults) and the actor, critics, loss, memory and
optimiser.  Imported by `train_sac.py` and `sac_learner.py` only.

Hyper-parameters: TorchRL's ``sota-implementations/sac`` continuous-control (MuJoCo) defaults — lr 3·10⁻⁴ (one
Adam for actor, critics and α), B = 256, γ = 0.99, Polyak 0.995, α₀ = 1 with the target entropy "auto"
(−dim A), two Q nets with delayed targets and an L2 loss, one gradient step per collected transition
(UTD 1), 25,000 transitions before the first step, a memory of 10⁶ transitions, 256 × 256 ReLU MLPs, policy
scale floored at 0.1.  Two changes for our env: 1,024 transitions per batch (TorchRL: 1,000; ours must be a
multiple of the 64 swimmers a worker simulates), and the first 25,000 transitions come from the initial actor
rather than uniform random actions (our heading has no bounded spec for a random policy; the initial squashed
Gaussian has a std of about 1 rad).  Nothing here was tuned on the navigation task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from envs.navigation import NavigationConfig
from navrl.experiment.config import RunConfig
from navrl.policies.tanh_normal import Critic, copy_normalizer, task_actor

#: what the memory keeps of a collected transition (the rest of the batch is for logging and evaluation)
TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
                   ("next", "terminated"))


@dataclass
class SACConfig(RunConfig):
    """A SAC run: `RunConfig` plus TorchRL's SAC defaults (module docstring)."""

    ALGORITHM: ClassVar[str] = "sac"

    frames_per_batch: int = field(default=1024, metadata={"help": "transitions per collected batch (all workers)"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of actor, critics and alpha"})
    batch_size: int = field(default=256, metadata={"help": "minibatch of replayed transitions"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    target_update_polyak: float = field(default=0.995, metadata={"help": "Polyak factor of the target Q nets"})
    alpha_init: float = field(default=1.0, metadata={"help": "initial entropy temperature (learned)"})
    utd_ratio: float = field(default=1.0, metadata={"help": "gradient steps per collected transition"})
    init_random_frames: int = field(default=25_000, metadata={"help": "transitions before the first step"})
    buffer_size: int = field(default=1_000_000, metadata={"help": "replay memory capacity in transitions"})
    hidden: tuple[int, ...] = field(default=(256, 256), metadata={"help": "hidden layer widths (actor and Q)"})
    activation: str = field(default="relu", metadata={"help": "relu, tanh or softsign"})
    scale_lb: float = field(default=0.1, metadata={"help": "lower bound of the policy's Gaussian scale"})
    loss_function: str = field(default="l2", metadata={"help": "Q loss: l2, l1 or smooth_l1"})


def make_actor(cfg: SACConfig, task: NavigationConfig):
    """(actor network, actor module): the squashed Gaussian heading, its normaliser set from a random-heading
    rollout of the task (seeded by the run's seed)."""
    return task_actor(cfg.sensors, task, cfg.seed, envs=cfg.envs_per_worker, sensor_noise=cfg.sensor_noise,
                      hidden=tuple(cfg.hidden), activation=cfg.activation, scale_lb=cfg.scale_lb, scale="state")


def make_qvalue(cfg: SACConfig, actor_net) -> ValueOperator:
    """Q(o, a) on the actor's normalised inputs (the loss makes two independent copies and their targets)."""
    return ValueOperator(Critic(copy_normalizer(actor_net), tuple(cfg.hidden), cfg.activation, action_dim=1),
                         in_keys=["observation", "action"], out_keys=["state_action_value"])


def make_loss(cfg: SACConfig, actor, qvalue) -> tuple[SACLoss, SoftUpdate]:
    """TorchRL's `SACLoss` (two Q nets, delayed targets, learned α) and its Polyak target update."""
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function=cfg.loss_function, alpha_init=cfg.alpha_init,
                   delay_actor=False, delay_qvalue=True, target_entropy=-1.0)  # "auto": -dim A = -1
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss, SoftUpdate(loss, eps=cfg.target_update_polyak)


def make_replay_buffer(cfg: SACConfig) -> ReplayBuffer:
    """Uniform replay over the last `buffer_size` transitions (TorchRL's storage and sampler)."""
    return ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size, device="cpu"), batch_size=cfg.batch_size)


def optimizer_groups(loss: SACLoss) -> list[list[torch.Tensor]]:
    """The trainable tensors of `loss` in the optimiser's order: actor, critics, log α."""
    def params(tdp):
        return [p for p in tdp.flatten_keys().values() if isinstance(p, torch.nn.Parameter) and p.requires_grad]

    return [params(loss.actor_network_params), params(loss.qvalue_network_params), [loss.log_alpha]]


def make_optimizer(cfg: SACConfig, loss: SACLoss) -> torch.optim.Adam:
    """One Adam over three groups: actor, critics, log α (TorchRL's recipe uses one Adam per group, the same
    update)."""
    return torch.optim.Adam([{"params": group} for group in optimizer_groups(loss)], lr=cfg.lr)
