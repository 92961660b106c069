"""What the run layer asks of a learner (`Learner`), and V-RACER behind it (`VRACERLearner`).

A run (`navrl.experiment.run.Run` and the one loop of `navrl.experiment.training.train`) knows no algorithm. It
collects batches with ``learner.policy``, hands each to ``learner.update``, logs ``learner.diagnostics()`` now
and then, checkpoints ``learner.state_dict()`` next to ``learner.policy_payload()`` (the exported policy: weights
and what rebuilds them, with the algorithm's name) and restores both with ``learner.load(checkpoint)``.  V-RACER
(this module), SAC and PPO (``recipes/sac``, ``recipes/ppo``) are such learners.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.navigation import NavigationConfig
from navrl.vracer.learner import NonFiniteError, VRACERTrainer, all_finite
from navrl.vracer.networks import ActorCritic
from navrl.vracer.replay import without_episodes_in_flight

from .checkpoint import rng_state, set_rng_state
from .export import policy_payload

__all__ = ["Learner", "LearnerGroup", "SingleLearner", "VRACERLearner", "finite_step", "learner_state"]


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


class LearnerGroup(Protocol):
    """The learners of the runs that one training loop (`navrl.experiment.training.train_runs`) trains together.

    A single run's group is its one `Learner` (`SingleLearner`); a stack of V-RACER runs shares one gradient step
    across its runs (`navrl.experiment.stacked_runs.StackedVRACERGroup`), each run seeing its own `Learner` view.

    Attributes:
        members: run ``i``'s learner: its policy, counters, diagnostics, state and payload (its ``update`` may
            refuse to learn alone: the group learns).
    """

    members: list[Learner]

    def update(self, batches: dict[int, TensorDictBase]) -> None:
        """Learn from one collected batch of each live run ``i`` (``batches[i]``): store each, take the gradient
        steps each run owes.  Raises `NonFiniteError` for a non-finite step it may not skip."""

    def freeze(self, index: int) -> None:
        """Run ``index`` reached its budget (or was finished before): it takes no more steps."""

    def rng(self, index: int) -> AbstractContextManager:
        """The context in which run ``index`` collects (its exploration noise's RNG stream)."""

    def rng_state(self, index: int) -> dict:
        """Run ``index``'s RNG state, for its checkpoint."""

    def set_rng_state(self, index: int, state: dict) -> None:
        """Restore run ``index``'s RNG state from its checkpoint."""

    def checkpoint_extras(self) -> dict:
        """Entries every checkpoint of the group's runs adds (e.g. ``stacked=True``)."""

    def speed_scalars(self, elapsed: float) -> dict[str, float]:
        """Group-wide throughput scalars logged with each run's diagnostics."""

    def progress(self, elapsed: float) -> dict[str, str]:
        """Values for the progress bar of a group of several runs."""

    def summary_extras(self, phases: dict[str, float]) -> dict:
        """Entries each run's summary adds (``phases``: the loop's wall seconds per phase so far)."""

    def close(self) -> None:
        """Give back what the group holds (e.g. the process's RNG state)."""


class SingleLearner:
    """One `Learner` as a `LearnerGroup`: the group of a single run, which draws from the global RNGs."""

    def __init__(self, learner: Learner):
        self.members = [learner]

    def update(self, batches: dict[int, TensorDictBase]) -> None:
        if 0 in batches:
            self.members[0].update(batches[0])

    def freeze(self, index: int) -> None:
        pass

    def rng(self, index: int) -> AbstractContextManager:
        return nullcontext()

    def rng_state(self, index: int) -> dict:
        return rng_state()

    def set_rng_state(self, index: int, state: dict) -> None:
        set_rng_state(state)

    def checkpoint_extras(self) -> dict:
        return {}

    def speed_scalars(self, elapsed: float) -> dict[str, float]:
        return {}

    def progress(self, elapsed: float) -> dict[str, str]:
        return {}

    def summary_extras(self, phases: dict[str, float]) -> dict:
        return {"phase_seconds": dict(phases)}  # collect (waiting for a batch), learn, after_batch (logs, evaluation)

    def close(self) -> None:
        pass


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
        if owed:
            self._out = self.trainer.take_steps(owed)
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
