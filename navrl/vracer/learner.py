"""A generic V-RACER training step and loop: collector -> ReF-ER buffer -> loss -> optimiser.

The recipe keeps the loop visible::

    for data in collector:
        for _ in range(trainer.observe(data)):   # stores whole episodes, returns the gradient steps now owed
            trainer.step()                         # sample, loss, backward, Adam, in-place buffer update
        collector.update_policy_weights_()

:meth:`VRACERTrainer.train` is that loop, for callers that want one call.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from navrl.vracer.loss import VRACERLoss
from navrl.vracer.refer import annealed
from navrl.vracer.replay import ReFERReplayBuffer

__all__ = ["VRACERTrainer", "evaluate_policy", "gradient_steps_owed"]

_LOSS_KEYS = ("loss_policy", "loss_value", "loss_kl")


def gradient_steps_owed(
    buffer: ReFERReplayBuffer, frames: int, steps_done: int, warmup_frames: int, frames_per_gradient_step: float
) -> int:
    """Gradient steps owed after ``frames`` observed transitions: none until the memory holds ``warmup_frames``
    (N_min) steps, then ``(frames - N_min) / F - steps_done``.  One rule for single and stacked runs."""
    if len(buffer) < warmup_frames and not buffer.training_started:
        return 0
    return max(int((frames - warmup_frames) / frames_per_gradient_step) - steps_done, 0)


class VRACERTrainer:
    """Keeps ``F`` observed transitions per gradient step and anneals ``lr_k = lr / (1 + A k)``.

    Args:
        collector: any TorchRL collector (or iterable of collected batches) feeding ``buffer``.
        buffer: the :class:`~navrl.vracer.replay.ReFERReplayBuffer`.
        loss: the :class:`~navrl.vracer.loss.VRACERLoss`.
        optimizer: e.g. ``torch.optim.Adam(net.parameters(), lr=1e-4, fused=True)``; its lr is the base lr.
        frames_per_gradient_step: ``F`` (1 in the paper).
        warmup_frames: ``N_min``: no gradient step before the memory holds this many transitions; afterwards
            the number of steps is ``(frames seen - N_min) / F``.
        lr_anneal: ``A`` of the learning-rate schedule (the paper uses the ``A`` of ``c_max``).
        logger: optional TorchRL logger (``torchrl.record.loggers``); scalars every ``log_interval`` steps.
    """

    def __init__(
        self,
        collector: Iterable[TensorDictBase] | None,
        buffer: ReFERReplayBuffer,
        loss: VRACERLoss,
        optimizer: torch.optim.Optimizer,
        *,
        frames_per_gradient_step: float = 1.0,
        warmup_frames: int = 10_000,
        lr_anneal: float = 5e-7,
        logger=None,
        log_interval: int = 1000,
    ):
        self.collector, self.buffer, self.loss, self.optimizer = collector, buffer, loss, optimizer
        self.frames_per_gradient_step = float(frames_per_gradient_step)
        self.warmup_frames = int(warmup_frames)
        self.lr_anneal = float(lr_anneal)
        self.logger, self.log_interval = logger, int(log_interval)
        self.base_lr = [float(group["lr"]) for group in optimizer.param_groups]
        self.frames = 0
        self.steps_done = 0  # gradient steps taken by this trainer since training started
        self.episode_returns: list[float] = []
        self.history: list[dict[str, float]] = []
        self._start_time = time.perf_counter()

    # -- the two calls of the loop --------------------------------------------------------------------------
    def observe(self, data: TensorDictBase) -> int:
        """Store a collected batch; return how many gradient steps are owed now (0 while warming up)."""
        self.buffer.extend(data)
        self.frames += data.numel()
        self.episode_returns.extend(self.buffer.pop_completed_returns())
        return gradient_steps_owed(self.buffer, self.frames, self.steps_done, self.warmup_frames,
                                   self.frames_per_gradient_step)

    def step(self) -> TensorDictBase:
        """One gradient step; returns the loss TensorDict (losses and diagnostics)."""
        k = self.buffer.gradient_steps
        for group, lr in zip(self.optimizer.param_groups, self.base_lr, strict=True):
            if isinstance(group["lr"], torch.Tensor):  # tensor lr: no recompilation of a compiled optimizer step
                group["lr"].fill_(annealed(lr, k, self.lr_anneal))
            else:
                group["lr"] = annealed(lr, k, self.lr_anneal)
        sample = self.buffer.sample()
        out = self.loss(sample)
        total = out["loss_policy"] + out["loss_value"] + out["loss_kl"]
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.buffer.update_replayed(sample)
        self.steps_done += 1
        if self.log_interval and self.buffer.gradient_steps % self.log_interval == 0:
            self.log(out)
        return out

    def train(self) -> list[dict[str, float]]:
        """Run the collector to exhaustion with the loop above; returns the logged history."""
        for data in self.collector:
            for _ in range(self.observe(data)):
                self.step()
            update = getattr(self.collector, "update_policy_weights_", None)
            if update is not None:
                update()
        return self.history

    # -- diagnostics ----------------------------------------------------------------------------------------
    def log(self, out: TensorDictBase) -> dict[str, float]:
        """Record (and send to the logger) the ReF-ER diagnostics of the last step."""
        buffer = self.buffer
        row = {f"train/{key}": float(value.detach()) for key, value in out.items()}
        recent = self.episode_returns[-20:]
        row.update({
            "refer/beta": buffer.beta,
            "refer/c_max": buffer.c_max,
            "refer/far_fraction_memory": buffer.far_fraction,
            "train/lr": float(self.optimizer.param_groups[0]["lr"]),
            "train/gradient_steps": buffer.gradient_steps,
            "train/frames": self.frames,
            "train/memory_steps": len(buffer),
            "train/wall_time": time.perf_counter() - self._start_time,
        })
        if recent:
            row["train/episode_return"] = sum(recent) / len(recent)
        self.history.append(row)
        if self.logger is not None:
            for key, value in row.items():
                self.logger.log_scalar(key, value, step=buffer.gradient_steps)
        return row

    # -- checkpointing --------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Buffer (contents, counters, beta, RNG), network, optimiser and frame accounting; tensors/scalars only."""
        return {"buffer": self.buffer.state_dict(), "loss": self.loss.state_dict(),
                "optimizer": self.optimizer.state_dict(), "frames": self.frames, "steps_done": self.steps_done,
                "base_lr": list(self.base_lr)}

    def load_state_dict(self, state: dict) -> None:
        self.buffer.load_state_dict(state["buffer"])
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.frames, self.steps_done = int(state["frames"]), int(state["steps_done"])
        self.base_lr = list(state["base_lr"])


@torch.no_grad()
def evaluate_policy(env: EnvBase, policy, episodes: int = 20, max_steps: int = 100_000) -> list[float]:
    """Undiscounted returns of ``episodes`` rollouts of the deterministic (mean-action) policy."""
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            returns.append(float(rollout.get(("next", "reward")).sum()))
    return returns
