"""What the run layer asks of a learner (`Learner`), and V-RACER behind it (`VRACERLearner`).

A run (`navrl.experiment.run.Run` and the one loop of `navrl.experiment.training.train`) knows no algorithm. It
collects batches with ``learner.policy``, hands each to ``learner.update``, logs ``learner.diagnostics()`` now
and then, checkpoints ``learner.state_dict()`` next to ``learner.policy_payload()`` (the exported policy: weights
and what rebuilds them, with the algorithm's name) and restores both with ``learner.load(checkpoint)``.  V-RACER
(this module), SAC and PPO (``recipes/sac``, ``recipes/ppo``) are such learners.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.navigation import NavigationConfig
from navrl.vracer.learner import NonFiniteError, VRACERTrainer, all_finite
from navrl.vracer.networks import ActorCritic
from navrl.vracer.replay import without_episodes_in_flight

from .export import policy_payload

__all__ = ["Learner", "VRACERLearner", "finite_step", "learner_state"]


@runtime_checkable
class Learner(Protocol):
    """A learner as a run sees it.

    Attributes:
        algorithm: its name in checkpoints and exported policies (``vracer``, ``sac``, ``ppo``).
        policy: the acting module the collectors run (it explores by sampling; evaluations run it under
            ``ExplorationType.DETERMINISTIC``); it reads ``"observation"`` and writes ``"action"``.
        frames: transitions observed so far; steps_done: gradient steps taken; skipped_steps: steps dropped for a
            non-finite loss or gradient (``--on-nonfinite skip``).
    """

    algorithm: str
    policy: TensorDictModuleBase
    frames: int
    steps_done: int
    skipped_steps: int

    def update(self, data: TensorDictBase) -> int:
        """Learn from one collected batch (store it, take the gradient steps now owed); returns the steps taken.
        Raises `navrl.vracer.learner.NonFiniteError` for a non-finite step it may not skip."""

    def diagnostics(self) -> dict[str, float]:
        """The scalars of the last gradient step, as TensorBoard tags (``loss/*``, ``train/lr``, ...); empty before
        the first.  Called every few seconds, never per step: it may synchronise."""

    def progress(self) -> dict[str, str]:
        """A few short values for the progress bar."""

    def state_dict(self) -> dict:
        """Everything but the policy's weights that a resumed run needs (memory, optimisers, targets, counters)."""

    def policy_payload(self) -> dict:
        """The policy as a file holds it (`navrl.experiment.export`): ``algorithm``, weights, what rebuilds them."""

    def load(self, checkpoint: dict) -> None:
        """Restore from a training checkpoint: ``checkpoint["policy"]`` (the payload) and its learner state."""


def finite_step(total: torch.Tensor, params, on_nonfinite: str, step: int) -> bool:
    """After ``total.backward()``: whether the loss and every gradient of `params` are finite, so the optimiser
    may step.  If not: ``on_nonfinite="stop"`` raises `NonFiniteError` (nothing was applied), ``"skip"`` zeroes
    the gradients and returns False (the caller counts the skipped step)."""
    if all_finite([total.detach(), *(p.grad for p in params)]):
        return True
    if on_nonfinite == "stop":
        raise NonFiniteError("loss" if not torch.isfinite(total) else "gradient", step)
    for p in params:
        p.grad = None
    return False


def learner_state(checkpoint: dict) -> dict:
    """A checkpoint's learner state (``"learner"``; checkpoints written before the run layer knew other learners
    call it ``"trainer"``)."""
    return checkpoint["learner"] if "learner" in checkpoint else checkpoint["trainer"]


class VRACERLearner:
    """V-RACER + ReF-ER as a `Learner`: the actor-critic and its `VRACERTrainer` (memory, loss, Adam, F, N_min).

    ``update`` is the loop of `VRACERTrainer`: store the batch, then the gradient steps it owes.  Built by
    `navrl.experiment.factories.make_vracer_learner`."""

    algorithm = "vracer"

    def __init__(self, ac: ActorCritic, trainer: VRACERTrainer, net_kwargs: dict, sensors: str,
                 task: NavigationConfig, sensor_noise: float = 0.0):
        self.ac, self.trainer = ac, trainer
        self.policy = ac.policy
        self._payload_args = (net_kwargs, sensors, task, sensor_noise)
        self._out: TensorDictBase | None = None

    frames = property(lambda self: self.trainer.frames, doc="transitions observed")
    steps_done = property(lambda self: self.trainer.steps_done, doc="gradient steps taken")
    skipped_steps = property(lambda self: self.trainer.skipped_steps, doc="non-finite steps skipped")

    def update(self, data: TensorDictBase) -> int:
        owed = self.trainer.observe(data)
        for _ in range(owed):
            self._out = self.trainer.step()
        return owed

    def diagnostics(self) -> dict[str, float]:
        return {} if self._out is None else self.trainer.diagnostics(self._out)

    def progress(self) -> dict[str, str]:
        return {"steps": str(self.trainer.steps_done), "beta": f"{self.trainer.buffer.beta:.3f}"}

    def state_dict(self) -> dict:
        return self.trainer.state_dict(network=False)  # the network is saved as the policy

    def policy_payload(self) -> dict:
        return policy_payload(self.ac.net, *self._payload_args, algorithm=self.algorithm)

    def load(self, checkpoint: dict) -> None:
        self.ac.net.load_state_dict(checkpoint["policy"]["net"])
        state = dict(learner_state(checkpoint))
        # the envs restart their episodes in flight: the memory drops their staged steps
        state["buffer"] = without_episodes_in_flight(state["buffer"])
        self.trainer.load_state_dict(state)
