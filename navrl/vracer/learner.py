"""The V-RACER learner: F observed transitions per gradient step, the annealed learning rate, one step's diagnostics.

A training loop keeps the loop visible::

    for data in collector:
        for _ in range(trainer.observe(data)):   # stores whole episodes, returns the gradient steps now owed
            out = trainer.step()                   # sample, loss, backward, Adam, in-place memory update
        collector.update_policy_weights_()

:meth:`VRACERTrainer.train` is that loop for any TorchRL collector (e.g. ``recipes/pendulum_vracer.py``); the
navigation runs write it out (``navrl.experiment.training``, through ``VRACERLearner``).  :func:`step_diagnostics`
names what one step reports, for every loop alike (single runs, stacked runs, this generic loop).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable, Mapping

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from tqdm import tqdm

from navrl.vracer.loss import VRACERLoss
from navrl.vracer.refer import annealed
from navrl.vracer.replay import ReFERReplayBuffer

__all__ = ["NON_FINITE_ACTIONS", "NON_FINITE_ADVICE", "NonFiniteError", "VRACERTrainer", "all_finite",
           "evaluate_policy", "gradient_steps_owed", "learner_state_dict", "observe_batch", "step_diagnostics"]

#: what a step does with a non-finite loss or gradient: raise `NonFiniteError`, or skip the step and count it
NON_FINITE_ACTIONS = ("stop", "skip")


#: what to try after a non-finite step of a single run, and of stacked runs (which step together: one run's
#: minibatch cannot be skipped, and they refuse ``--on-nonfinite skip``)
NON_FINITE_ADVICE = {
    "single": "a lower --lr, or --on-nonfinite skip to skip such minibatches and count them",
    "stacked": "stacked runs step together and cannot skip one run's minibatch: rerun with a lower learning rate "
               "(reproduce.py --set lr=...), or train that run alone with --on-nonfinite skip "
               "(recipes/train_<sensors>.py --seed <its seed> --on-nonfinite skip)",
}


class NonFiniteError(FloatingPointError):
    """A gradient step met a non-finite loss, gradient or weight; nothing non-finite was applied or saved.

    ``stacked``: the step was stacked runs' (`navrl.vracer.stacked_learner.StackedVRACER`), for which the message
    suggests what works for them (`NON_FINITE_ADVICE`)."""

    def __init__(self, quantity: str, step: int, where: str = "", stacked: bool = False):
        self.quantity, self.step, self.stacked = quantity, int(step), bool(stacked)
        advice = NON_FINITE_ADVICE["stacked" if stacked else "single"]
        super().__init__(f"non-finite {quantity} at gradient step {step:,}{where}: the step was not applied "
                         f"({advice})")


def all_finite(tensors) -> bool:
    """Whether every element of ``tensors`` is finite: an inf or NaN anywhere makes the sum of their sums
    non-finite (one sync; a sum that overflows float32 counts as non-finite too, a divergence all the same).
    The cheapest complete check measured: ~2x faster than a total norm."""
    tensors = [t for t in tensors if t is not None]
    return not tensors or bool(torch.isfinite(torch.stack([t.sum() for t in tensors]).sum()))

#: the loss's outputs logged as ``loss/<key>`` and ``refer/<key>``
LOSS_KEYS = ("loss_policy", "loss_value", "loss_kl")
REFER_KEYS = ("importance_weight", "far_fraction", "kl", "value_error", "policy_scale")


def gradient_steps_owed(
    buffer: ReFERReplayBuffer, frames: int, steps_done: int, warmup_frames: int, frames_per_gradient_step: float
) -> int:
    """Gradient steps owed after ``frames`` observed transitions: none until the memory holds ``warmup_frames``
    (N_min) steps, then ``(frames - N_min) / F - steps_done``.  One rule for single and stacked runs."""
    if len(buffer) < warmup_frames and not buffer.training_started:
        return 0
    return max(int((frames - warmup_frames) / frames_per_gradient_step) - steps_done, 0)


def observe_batch(buffer: ReFERReplayBuffer, data: TensorDictBase, frames: int, steps_done: int, warmup_frames: int,
                  frames_per_gradient_step: float) -> tuple[int, int]:
    """Store a collected batch; returns the transitions observed so far and the gradient steps owed now (see
    :func:`gradient_steps_owed`).  What :meth:`VRACERTrainer.observe` does, for one run of a stack too."""
    buffer.extend(data)
    frames += data.numel()
    return frames, gradient_steps_owed(buffer, frames, steps_done, warmup_frames, frames_per_gradient_step)


def step_diagnostics(out: Mapping, buffer: ReFERReplayBuffer, lr: float, run: int | None = None) -> dict[str, float]:
    """The scalars of one gradient step, named as every training loop logs them: ``loss/*`` (the three losses),
    ``refer/*`` (the batch's mean rho, far fraction, KL, value error and sigma; the memory's beta, c_max, far
    fraction and reward standardisation, rewards entering the targets as ``(r - reward_shift) * reward_scale``),
    ``train/lr`` and ``train/gradient_steps``.  ``run``: the run's slice of a stacked step's outputs."""
    def pick(value) -> float:
        value = value if run is None else value[run]
        return float(value.detach()) if isinstance(value, torch.Tensor) else float(value)

    scalars = {f"loss/{k}": pick(out[k]) for k in LOSS_KEYS}
    scalars.update({f"refer/{k}": pick(out[k]) for k in REFER_KEYS})
    scalars.update({"refer/beta": buffer.beta, "refer/c_max": buffer.c_max,
                    "refer/far_fraction_memory": buffer.far_fraction, "train/lr": float(lr),
                    "train/gradient_steps": buffer.gradient_steps,
                    # what the rewards enter the targets as: (r - reward_shift) * reward_scale
                    "refer/reward_shift": buffer.storage.reward_shift,
                    "refer/reward_scale": buffer.storage.reward_scale})
    return scalars


def learner_state_dict(buffer: ReFERReplayBuffer, optimizer_state: dict, frames: int, steps_done: int,
                       base_lr: Iterable[float], skipped_steps: int = 0) -> dict:
    """A V-RACER learner's checkpoint entry (`VRACERTrainer.state_dict` without the network): one format for single
    and stacked runs (``optimizer_state``: a ``torch.optim.Adam`` state dict; a stacked run's slice of its
    `StackedAdam` in that format), so that either resumes the other's checkpoint."""
    return {"buffer": buffer.state_dict(), "optimizer": optimizer_state, "frames": int(frames),
            "steps_done": int(steps_done), "base_lr": [float(lr) for lr in base_lr],
            "skipped_steps": int(skipped_steps)}


class VRACERTrainer:
    """Keeps ``F`` observed transitions per gradient step and anneals ``lr_k = lr / (1 + A k)``.

    Args:
        buffer: the :class:`~navrl.vracer.replay.ReFERReplayBuffer`.
        loss: the :class:`~navrl.vracer.loss.VRACERLoss`.
        optimizer: e.g. ``torch.optim.Adam(net.parameters(), lr=1e-4, fused=True)``; its lr is the base lr.
        frames_per_gradient_step: ``F`` (1 in the paper).
        warmup_frames: ``N_min``: no gradient step before the memory holds this many transitions; afterwards
            the number of steps is ``(frames seen - N_min) / F``.
        lr_anneal: ``A`` of the learning-rate schedule (the paper uses the ``A`` of ``c_max``).
        on_nonfinite: a step whose loss or gradient is not finite is not applied (no Adam step, no memory update);
            ``"stop"`` raises :class:`NonFiniteError`, ``"skip"`` drops that minibatch and counts it in
            ``skipped_steps``.
        fused: take each step as :class:`~navrl.vracer.fused_step.FusedVRACERStep` (gather, loss, gradient, finite
            check and Adam in one compiled graph; needs ``torch.optim.Adam`` and the network on the memory's
            device, the CPU): the same step, ~2x fewer seconds.  False: the eager step below, the reference.
    """

    def __init__(
        self,
        buffer: ReFERReplayBuffer,
        loss: VRACERLoss,
        optimizer: torch.optim.Optimizer,
        *,
        frames_per_gradient_step: float = 1.0,
        warmup_frames: int = 10_000,
        lr_anneal: float = 5e-7,
        on_nonfinite: str = "stop",
        fused: bool = False,
    ):
        if on_nonfinite not in NON_FINITE_ACTIONS:
            raise ValueError(f"on_nonfinite must be one of {NON_FINITE_ACTIONS}, got {on_nonfinite!r}")
        self.on_nonfinite = on_nonfinite
        self.skipped_steps = 0
        self.buffer, self.loss, self.optimizer = buffer, loss, optimizer
        self.frames_per_gradient_step = float(frames_per_gradient_step)
        self.warmup_frames = int(warmup_frames)
        self.lr_anneal = float(lr_anneal)
        self.base_lr = [float(group["lr"]) for group in optimizer.param_groups]
        self.frames = 0
        self.steps_done = 0  # gradient steps taken by this trainer since training started
        self._fused = None
        if fused:
            from navrl.vracer.fused_step import FusedVRACERStep

            self._fused = FusedVRACERStep(loss, buffer, optimizer)

    # -- the two calls of the loop --------------------------------------------------------------------------
    def observe(self, data: TensorDictBase) -> int:
        """Store a collected batch; return how many gradient steps are owed now (0 while warming up)."""
        self.frames, owed = observe_batch(self.buffer, data, self.frames, self.steps_done, self.warmup_frames,
                                          self.frames_per_gradient_step)
        return owed

    def step(self) -> TensorDictBase | dict[str, torch.Tensor]:
        """One gradient step; returns the loss's outputs (losses and diagnostics: a TensorDict, or a dict of the
        same keys from the fused step)."""
        if self._fused is not None:
            return self._fused_steps(1)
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
        grads = [p.grad for group in self.optimizer.param_groups for p in group["params"]]
        if not all_finite([total.detach(), *grads]):  # one check for both; the message says which
            quantity = "loss" if not torch.isfinite(total) else "gradient"
            if self.on_nonfinite == "stop":
                raise NonFiniteError(quantity, k)
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_steps += 1
            self.steps_done += 1  # the step is owed no more: a poisoned minibatch is not retried
            return out
        self.optimizer.step()
        self.buffer.update_replayed(sample)
        self.steps_done += 1
        return out

    def take_steps(self, n: int) -> TensorDictBase | dict[str, torch.Tensor] | None:
        """``n`` gradient steps (what `observe` said is owed); returns the last one's outputs (None for ``n = 0``).
        The eager step `n` times, or the fused step's graphs, several steps each where the memory's periodic
        passes allow (`FusedVRACERStep.block`; one at a time with ``on_nonfinite="skip"``)."""
        out = None
        if self._fused is None:
            for _ in range(n):
                out = self.step()
            return out
        while n > 0:
            k = self._fused.block(n) if self.on_nonfinite == "stop" else 1
            out = self._fused_steps(k)
            n -= k
        return out

    def _fused_steps(self, k: int) -> dict[str, torch.Tensor]:
        """``k`` steps as one graph (`FusedVRACERStep`), with the eager step's non-finite rules."""
        applied, out = self._fused.steps(k, self.base_lr[0], self.lr_anneal)
        self.steps_done += applied
        if applied < k:  # step `applied` of the graph was not finite: nothing of it (or after it) was applied
            total = out["loss_policy"] + out["loss_value"] + out["loss_kl"]
            if self.on_nonfinite == "stop":
                raise NonFiniteError("loss" if not torch.isfinite(total) else "gradient", self.buffer.gradient_steps)
            self.skipped_steps += 1
            self.steps_done += 1
        return out

    @property
    def lr(self) -> float:
        """The learning rate of the last step (first parameter group)."""
        return float(self.optimizer.param_groups[0]["lr"])

    def diagnostics(self, out: TensorDictBase) -> dict[str, float]:
        """:func:`step_diagnostics` of the step that returned ``out``."""
        return step_diagnostics(out, self.buffer, self.lr)

    # -- a generic loop -------------------------------------------------------------------------------------
    def train(self, collector: Iterable[TensorDictBase], logger=None, log_interval: int = 1000,
              progress: bool = False) -> list[dict[str, float]]:
        """Run ``collector`` to exhaustion with the loop above; every ``log_interval`` gradient steps, record
        :meth:`diagnostics` plus frames, memory size, wall time and the mean return of the last 20 finished
        episodes (read from ``("next", "episode_reward")``, TorchRL's ``RewardSum``, when the env has it), send
        them to ``logger`` (step axis: gradient steps) and return them all."""
        history: list[dict[str, float]] = []
        recent: deque[float] = deque(maxlen=20)
        t0 = time.perf_counter()
        bar = tqdm(total=getattr(collector, "total_frames", None), unit="frame", disable=not progress)
        try:
            for data in collector:
                bar.update(data.numel())
                done = data.get(("next", "done"), None)
                returns = data.get(("next", "episode_reward"), None)
                if done is not None and returns is not None:
                    recent.extend(returns.reshape(-1)[done.reshape(-1)].tolist())
                for _ in range(self.observe(data)):
                    out = self.step()
                    if log_interval and self.buffer.gradient_steps % log_interval == 0:
                        row = self.diagnostics(out) | {"train/frames": self.frames,
                                                       "train/memory_steps": len(self.buffer),
                                                       "train/wall_time": time.perf_counter() - t0}
                        if recent:
                            row["train/episode_return"] = sum(recent) / len(recent)
                        history.append(row)
                        if logger is not None:
                            for key, value in row.items():
                                logger.log_scalar(key, value, step=self.buffer.gradient_steps)
                        bar.set_postfix(ret=f"{row.get('train/episode_return', float('nan')):.0f}",
                                        beta=f"{row['refer/beta']:.3f}")
                update = getattr(collector, "update_policy_weights_", None)
                if update is not None:
                    update()
        finally:
            bar.close()
        return history

    # -- checkpointing --------------------------------------------------------------------------------------
    def state_dict(self, network: bool = True) -> dict:
        """Buffer (contents, counters, beta, RNG), network (the loss's weights; ``network=False``: left out, for a
        caller that saves them itself, as a run does with its policy), optimiser and frame accounting; tensors and
        scalars only."""
        state = learner_state_dict(self.buffer, self.optimizer.state_dict(), self.frames, self.steps_done,
                                   self.base_lr, self.skipped_steps)
        if network:
            state["loss"] = self.loss.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; one saved with ``network=False`` leaves the network to the caller."""
        self.buffer.load_state_dict(state["buffer"])
        if "loss" in state:
            self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.frames, self.steps_done = int(state["frames"]), int(state["steps_done"])
        self.base_lr = list(state["base_lr"])
        self.skipped_steps = int(state.get("skipped_steps", 0))


@torch.no_grad()
def evaluate_policy(env: EnvBase, policy, episodes: int = 20, max_steps: int = 100_000) -> list[float]:
    """Undiscounted returns of ``episodes`` rollouts of the deterministic (mean-action) policy."""
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            returns.append(float(rollout.get(("next", "reward")).sum()))
    return returns
