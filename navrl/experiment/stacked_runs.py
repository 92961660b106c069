"""Train K runs in one process: `train_many(configs)` is `train(cfg)` for each config, stacked.

It is the one training loop (`navrl.experiment.training.train_runs`, which `train` runs for one run) with a
`StackedVRACERGroup` as its learners: every piece that can be is the same object (the factories, the `Run`
lifecycle, the loop, the loss, the memory and its kernels):

* each run keeps its own env and in-process TorchRL `Collector` (seeded as its single run), its own
  `ReFERReplayBuffer` (sampler generator, reward scale, normaliser statistics, beta, c_max, far fraction), its
  own `EpisodeRecord`, TensorBoard writer, periodic evaluations, checkpoint and outputs;
* each run's exploration noise comes from its own copy of the global torch RNG stream (`RunRNG`, swapped in
  around its collection), initialised exactly as `train` leaves it after building the network;
* the networks, Adam and the per-step memory kernels are stacked (`StackedVRACER`): one gradient step advances
  every run that owes one, and a run that reached its episode budget freezes while the others go on.

With `compile=False` the runs equal separate `train(cfg)` runs with `workers=0` (see `tests/test_multirun.py` for
what is equal exactly and what to a stated tolerance); with `compile=True` both sides are compiled differently and
agree to floating-point noise.  Checkpoints are per run and in `train`'s format, so a stacked run resumes stacked
or alone, and a single run's checkpoint resumes inside a stack.
"""

from __future__ import annotations

import dataclasses
import random
from functools import partial

import torch
from tensordict import TensorDictBase

from navrl.experiment.config import PER_RUN_FIELDS, VRACERConfig, check_stackable
from navrl.experiment.export import policy_payload
from navrl.experiment.factories import make_buffer, make_network, make_vracer_learner
from navrl.experiment.learner import SingleLearner, VRACERLearner, learner_state
from navrl.experiment.training import train_runs
from navrl.vracer.arena import ArenaEpisodeStorage, MemoryArena
from navrl.vracer.learner import learner_state_dict, observe_batch, step_diagnostics
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import actor_critic_modules
from navrl.vracer.replay import ReFERReplayBuffer, without_episodes_in_flight
from navrl.vracer.stacked_learner import StackedVRACER

__all__ = ["PER_RUN_FIELDS", "RunRNG", "StackedGroup", "StackedRunLearner", "StackedVRACERGroup", "check_stackable",
           "configs_for_seeds", "train_many"]

class RunRNG:
    """One run's global-torch-RNG stream, swapped in around what the run draws from it (its policy's exploration
    noise while collecting), so that K runs in one process draw exactly what K processes would."""

    def __init__(self, state: torch.Tensor):
        self.state = state

    def __enter__(self) -> RunRNG:
        self._outer = torch.get_rng_state()
        torch.set_rng_state(self.state)
        return self

    def __exit__(self, *exc) -> None:
        self.state = torch.get_rng_state()
        torch.set_rng_state(self._outer)



class StackedRunLearner:
    """Run ``index`` of a stack as the loop sees a run's `Learner`: its acting views of the stacked network, its
    own memory (a region of the shared arena), counters, diagnostics, checkpoint state and policy payload.

    It does not learn alone (`update` refuses): the stack's gradient step is `StackedVRACERGroup.update`."""

    algorithm = VRACERLearner.algorithm

    def __init__(self, group: StackedVRACERGroup, index: int, cfg: VRACERConfig, task, buffer: ReFERReplayBuffer,
                 policy):
        self.group, self.index, self.cfg, self.task = group, index, cfg, task
        self.buffer, self.policy = buffer, policy
        self.frames = self.steps_done = self.owed = 0
        self.skipped_steps = 0  # stacked runs stop at a non-finite step (check_stackable)
        self.last: tuple[TensorDictBase, int] | None = None  # the last stacked step's outputs and this run's slice

    def observe(self, data: TensorDictBase) -> int:
        """Store a collected batch; returns (and remembers) the gradient steps owed now."""
        self.frames, self.owed = observe_batch(self.buffer, data, self.frames, self.steps_done, self.cfg.warmup_frames,
                                               self.cfg.frames_per_gradient_step)
        return self.owed

    def update(self, data: TensorDictBase) -> int:
        raise TypeError("a stacked run learns with its stack: StackedVRACERGroup.update({run: batch, ...})")

    def diagnostics(self) -> dict[str, float]:
        if self.last is None:
            return {}
        out, j = self.last
        return step_diagnostics(out, self.buffer, self.group.learner.optimizer.lr[self.index], run=j)

    def progress(self) -> dict[str, str]:
        return {"steps": str(self.steps_done), "beta": f"{self.buffer.beta:.3f}"}

    def state_dict(self) -> dict:
        """`VRACERTrainer.state_dict(network=False)`'s format (the network is saved with the policy), so that a
        stacked run resumes alone and a single run inside a stack."""
        return learner_state_dict(self.buffer, self.group.learner.optimizer.run_state_dict(self.index), self.frames,
                                  self.steps_done, [self.cfg.lr])

    def policy_payload(self) -> dict:
        """This run's slice of the stack as a single run's V-RACER network."""
        cfg = self.cfg
        return policy_payload(self.group.stack.net(self.index, **cfg.net_kwargs()), cfg.net_kwargs(), cfg.sensors,
                              self.task, cfg.sensor_noise, algorithm=self.algorithm)

    def load(self, checkpoint: dict) -> None:
        """Load a run's checkpoint (written by a single or a stacked run) into its slice of the stack."""
        self.group.stack.load_run_state_dict(self.index, checkpoint["policy"]["net"])
        state = learner_state(checkpoint)
        # the envs restart their episodes in flight: the memory drops their staged steps
        self.buffer.load_state_dict(without_episodes_in_flight(state["buffer"]))
        self.group.learner.optimizer.load_run_state_dict(self.index, state["optimizer"])
        self.frames, self.steps_done = int(state["frames"]), int(state["steps_done"])


class StackedGroup:
    """What every stack of runs shares as a `LearnerGroup`, whatever its algorithm: each run's RNG stream for its
    collection (`RunRNG`), the set of live runs (a run that reached its budget freezes), the count of per-run
    gradient steps taken, and the process's RNG state given back on `close`.  Subclasses build ``members`` and
    learn in ``update`` (`StackedVRACERGroup` here, SAC's in ``recipes/sac/sac_learner.py``).

    Built as a single run's learner is built: each run's learner from its seed, its RNG stream continuing from
    there (what a single run draws after building its learner); `start_streams` then gives the process back the
    state it had before."""

    members: list

    def __init__(self) -> None:
        self._outer_rng = torch.get_rng_state()
        self.streams: list[RunRNG] = []
        self.live: set[int] = set()
        self.model_steps = 0

    def add_stream(self) -> None:
        """Run ``len(self.streams)``'s collection continues the global RNG stream from here (call it right after
        building that run's learner)."""
        self.streams.append(RunRNG(torch.get_rng_state()))

    def start_streams(self) -> None:
        """Every run's stream taken: the process's RNG state goes back to what it was, and every run is live."""
        torch.set_rng_state(self._outer_rng)
        self.live = set(range(len(self.streams)))

    def update(self, batches: dict[int, TensorDictBase]) -> None:
        """Store each live run's batch (``member.observe`` sets the run's ``owed`` gradient steps), then the owed
        steps, stacked: step i advances every live run owing more than i (`step`); each stepping run remembers its
        slice of the step's outputs (``member.last``)."""
        live = [self.members[k] for k in sorted(self.live)]
        for m in live:
            if m.index in batches:
                m.observe(batches[m.index])
        stepped = False
        for i in range(max((m.owed for m in live), default=0)):
            stepping = [m for m in live if m.owed > i]
            out = self.step([m.index for m in stepping])
            self.model_steps += len(stepping)
            stepped = True
            for j, m in enumerate(stepping):
                m.steps_done += 1
                m.last = (out, j)
        for m in live:
            m.owed = 0
        if stepped:
            self.after_steps()

    def step(self, runs: list[int]) -> TensorDictBase:
        """One stacked gradient step of the runs `runs` (sorted, distinct); their outputs, leading dim per run."""
        raise NotImplementedError

    def after_steps(self) -> None:
        """After a batch's gradient steps (e.g. to copy stacked weights to the runs' own modules)."""

    def freeze(self, index: int) -> None:
        self.live.discard(index)

    def rng(self, index: int) -> RunRNG:
        return self.streams[index]

    def rng_state(self, index: int) -> dict:
        return {"torch": self.streams[index].state.clone(), "python": random.getstate()}

    def set_rng_state(self, index: int, state: dict) -> None:
        self.streams[index].state = state["torch"].clone()

    def checkpoint_extras(self) -> dict:
        return {"stacked": True}

    def speed_scalars(self, elapsed: float) -> dict[str, float]:
        return {"speed/stacked_gradient_steps_per_s": self.model_steps / elapsed}

    def progress(self, elapsed: float) -> dict[str, str]:
        return {"steps_per_s": f"{self.model_steps / elapsed:.0f}"}

    def summary_extras(self, phases: dict[str, float]) -> dict:
        return {"stacked_runs": len(self.members), "stacked_phase_seconds": dict(phases)}

    def close(self) -> None:
        """Give the process its RNG state back."""
        torch.set_rng_state(self._outer_rng)


class StackedVRACERGroup(StackedGroup):
    """K V-RACER runs as one `LearnerGroup`: one stacked network, loss, Adam and memory arena (`StackedVRACER`),
    each run's memory, acting views and RNG stream its own; one gradient step advances every run that owes one,
    and a run that reached its budget freezes while the others go on.

    Built as `train_many` builds it: each run's network initialised from its seed exactly as a single run's
    (`make_network`), each run's RNG stream continuing from there (what a single run draws after building its
    network), the process's RNG state given back on `close`."""

    def __init__(self, configs: list[VRACERConfig], task):
        check_stackable(configs)
        super().__init__()
        cfg0 = configs[0]
        nets = []
        for cfg in configs:
            nets.append(make_network(cfg).module)
            self.add_stream()
        self.start_streams()
        # the one loss over the stacked parameters, each run's memory (in the arena) and acting views
        self.loss = VRACERLoss(nets, kl_direction=cfg0.kl_direction, penalty=cfg0.penalty, compile=cfg0.compile)
        self.stack = stack = self.loss.stack
        self.arena = arena = MemoryArena(len(configs), compile=cfg0.compile)
        self.members: list[StackedRunLearner] = []
        for k, cfg in enumerate(configs):
            policy, value, _ = actor_critic_modules(stack.run_view(k))
            buffer = make_buffer(cfg, task, value, stack.normalizer(k), compile=False,
                                 storage_cls=partial(ArenaEpisodeStorage, arena=arena, run=k))
            self.members.append(StackedRunLearner(self, k, cfg, task, buffer, policy))
        self.learner = StackedVRACER(self.loss, [m.buffer for m in self.members], arena, batch_size=cfg0.batch_size,
                                     lr=cfg0.lr, lr_anneal=cfg0.anneal, names=[c.run_name for c in configs])

    def step(self, runs: list[int]) -> TensorDictBase:
        """One stacked gradient step of the runs `runs`; the loss's per-run outputs ``[len(runs)]``."""
        return self.learner.step(runs)


def train_many(configs: list[VRACERConfig], progress: bool | None = None, position: int = 0) -> list[dict]:
    """Train the runs of `configs` (one network and learner set-up, sensor sets of one observation size: see
    `check_stackable`) together: the one training loop (`navrl.experiment.training.train_runs`) with a
    `StackedVRACERGroup`; returns each run's summary, in order, as `train` returns and writes it (plus the
    stacking details).  `position`: the progress bar's line (processes training side by side,
    `navrl.experiment.schedule`).

    A stack of one run is that run alone: the same loop with the single run's learner (`make_vracer_learner`),
    whose step on the CPU is the fused one (`navrl.vracer.fused_step`), collecting in-process as the stack
    would: a study trained a seed or two at a time (`reproduce.py --seeds`, a process per seed) then takes the
    single run's step, not a stacked step that stacks nothing.  Its checkpoint is a single run's, which resumes
    alone or in a stack like any other."""
    configs = list(configs)
    check_stackable(configs)  # before any run directory is locked
    if len(configs) == 1:
        return train_runs(configs, lambda cfgs, task: SingleLearner(make_vracer_learner(cfgs[0], task)),
                          progress=progress, position=position)
    return train_runs(configs, StackedVRACERGroup, progress=progress, position=position)


def configs_for_seeds(base: VRACERConfig, seeds: list[int], **overrides) -> list[VRACERConfig]:
    """One config per seed from `base` (with `overrides`), collecting in-process as stacked runs do."""
    return [dataclasses.replace(base, seed=int(s), workers=0, **overrides) for s in seeds]
