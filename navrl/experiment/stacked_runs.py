"""Train K runs in one process: `train_many(configs)` is `train(cfg)` for each config, stacked.

Read it beside `navrl.experiment.training.train` (the one loop of single runs): the story is the same and every
piece that can be is the same object (the factories, the `Run` lifecycle, the loss, the memory and its kernels):

* each run keeps its own env and in-process TorchRL `Collector` (seeded as its single run), its own
  `ReFERReplayBuffer` (sampler generator, reward scale, normaliser statistics, beta, c_max, far fraction), its
  own `EpisodeRecord`, TensorBoard writer, periodic evaluations, checkpoint and outputs;
* each run's exploration noise comes from its own copy of the global torch RNG stream (`RunRNG`, swapped in
  around its collection), initialised exactly as `train` leaves it after building the network;
* the networks, Adam and the per-step memory kernels are stacked (`StackedVRACER`): one gradient step advances
  every run that owes one, and a run that reached its episode budget freezes while the others go on.

With `compile=False` the runs equal separate `train(cfg)` runs with `workers=0` bit for bit on this CPU (see
`tests/test_multirun.py`); with `compile=True` both sides are compiled differently and agree to floating-point
noise.  Checkpoints are per run and in `train`'s format, so a stacked run resumes stacked or alone, and a
single run's checkpoint resumes inside a stack.
"""

from __future__ import annotations

import dataclasses
import random
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from navrl.experiment.config import VRACERConfig, task_of
from navrl.experiment.export import policy_payload
from navrl.experiment.factories import make_buffer, make_collector, make_network, observation_dim
from navrl.experiment.learner import VRACERLearner, learner_state
from navrl.experiment.run import Run, RunStopped
from navrl.vracer.arena import ArenaEpisodeStorage, MemoryArena
from navrl.vracer.learner import NonFiniteError, observe_batch, step_diagnostics
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import actor_critic_modules
from navrl.vracer.replay import ReFERReplayBuffer, without_episodes_in_flight
from navrl.vracer.stacked_learner import StackedVRACER

__all__ = ["PER_RUN_FIELDS", "MultiRunTrainer", "RunRNG", "check_stackable", "configs_for_seeds", "train_many"]

#: config fields that may differ between stacked runs; every other field (network, every learner
#: hyper-parameter, collection sizes) must be equal, since the runs share one stacked network and learner step.
#: ``sensors`` may differ between sensor sets of one observation size (vorticity and velocity: 4 values), since
#: each run has its own env and collector and the network and memories only see the size
PER_RUN_FIELDS = frozenset({"seed", "episodes", "name", "out_dir", "resume", "eval_every", "eval_episodes",
                            "final_eval_episodes", "checkpoint_every", "progress", "sensors"})


def check_stackable(configs: list[VRACERConfig]) -> None:
    """Raise a clear error unless the configs can train as one stack (see `PER_RUN_FIELDS`)."""
    if not configs:
        raise ValueError("train_many needs at least one config")
    first = asdict(configs[0])
    for cfg in configs:
        differ = sorted(k for k, v in asdict(cfg).items() if k not in PER_RUN_FIELDS and v != first[k])
        if differ:
            raise ValueError(f"stacked runs must share {', '.join(differ)} (only {sorted(PER_RUN_FIELDS)} may "
                             f"differ): {cfg.run_name} differs from {configs[0].run_name}")
        if cfg.workers != 0 or getattr(cfg, "backend", "local") != "local":
            raise ValueError("stacked runs collect in-process (their results equal train(cfg) with workers=0): "
                             "set workers=0 and the local backend")
        if observation_dim(cfg.sensors) != observation_dim(configs[0].sensors):
            raise ValueError(f"stacked runs need one observation size: {cfg.sensors} gives "
                             f"{observation_dim(cfg.sensors)} values, {configs[0].sensors} "
                             f"{observation_dim(configs[0].sensors)}; train them in separate stacks")
        if cfg.on_nonfinite != "stop":
            raise ValueError("stacked runs step together and stop at a non-finite step (on_nonfinite='stop'); "
                             "train a run alone to skip such minibatches")
        if torch.device(cfg.device).type != "cpu":
            raise ValueError(f"stacked runs train on the CPU (device={cfg.device!r} is not supported yet: the "
                             "per-run acting views and the memory arena are host-side); use train(cfg) per run")
    names = [str(Path(c.out_dir) / c.run_name) for c in configs]
    if len(set(names)) != len(names):
        raise ValueError(f"two stacked runs would write to the same directory: {names}")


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



@dataclass
class _Stacked:
    """What one run of a stack keeps besides its `Run` (what `train` keeps in local variables)."""

    run: Run
    index: int
    rng: RunRNG
    buffer: ReFERReplayBuffer
    policy: object
    collector: object = None
    iterator: object = None
    frames: int = 0
    steps_done: int = 0
    frames0: int = 0
    steps0: int = 0
    owed: int = 0
    diagnostics_logged: bool = False  # the first step's diagnostics are logged at once, as in `train`
    last: tuple[TensorDictBase, int] | None = None
    finished: bool = False
    summary: dict | None = None

    @property
    def cfg(self) -> VRACERConfig:
        return self.run.cfg

    @property
    def record(self):
        return self.run.record


def train_many(configs: list[VRACERConfig], progress: bool | None = None, position: int = 0) -> list[dict]:
    """Train the runs of `configs` (one network and learner set-up, sensor sets of one
    observation size: see `check_stackable`) together; returns each run's summary,
    in order, as `train` returns and writes it (plus the stacking details).  `position`: the progress bar's line
    (processes training side by side, `navrl.experiment.schedule`)."""
    return MultiRunTrainer(configs, progress=progress, position=position).train()


class MultiRunTrainer:
    """The state and loop of `train_many`, split so that benchmarks and tests can drive its phases.

    `train()` repeats, until every run reached its episode budget: `collect()` (one batch per live run, stored in
    its memory), `learn()` (the gradient steps each run owes, stacked), `after_batch()` (logging, periodic
    evaluation, checkpoints, freezing finished runs).
    """

    def __init__(self, configs: list[VRACERConfig], progress: bool | None = None, position: int = 0):
        configs = list(configs)
        check_stackable(configs)
        self.configs = configs
        cfg0 = configs[0]
        torch.set_num_threads(cfg0.threads)
        self.task = task = task_of(cfg0)
        self._outer_rng = torch.get_rng_state()
        self.show = any(c.progress for c in configs) if progress is None else progress
        self.position = position

        # 1. each run's network, initialised from its seed exactly as `train` does; each run's RNG stream
        #    continues from there (what `train` draws after building its network)
        runs: list[Run] = []
        try:
            for cfg in configs:  # each locks its directory and refuses one that holds another run
                runs.append(Run(cfg, task))
        except BaseException:
            for run in runs:
                run.close()
            raise
        self._runs_to_close = runs
        self.runs: list[_Stacked] = []  # filled below; `close` may run before
        try:
            nets, streams = [], []
            for cfg in configs:
                nets.append(make_network(cfg).module)
                streams.append(RunRNG(torch.get_rng_state()))
            torch.set_rng_state(self._outer_rng)
            # 2. the one loss over the stacked parameters, 3. each run's memory (in the arena) and acting views
            self.loss = VRACERLoss(nets, kl_direction=cfg0.kl_direction, compile=cfg0.compile)
            self.stack = stack = self.loss.stack
            self.arena = arena = MemoryArena(len(configs), compile=cfg0.compile)
            for k, (run, rng) in enumerate(zip(runs, streams, strict=True)):
                policy, value, _ = actor_critic_modules(stack.run_view(k))
                buffer = make_buffer(run.cfg, task, value, stack.normalizer(k), compile=False,
                                     storage_cls=partial(ArenaEpisodeStorage, arena=arena, run=k))
                self.runs.append(_Stacked(run, k, rng, buffer, policy))
            # 4. the stacked learner
            self.learner = StackedVRACER(self.loss, [r.buffer for r in self.runs], arena, batch_size=cfg0.batch_size,
                                         lr=cfg0.lr, lr_anneal=cfg0.anneal, names=[c.run_name for c in configs])

            # resume: everything but the envs' episodes in flight, which restart (as in `train`)
            for r in self.runs:
                state = r.run.resume_state()
                if state is not None:
                    r.summary = r.run.finished_summary()
                    if r.summary is not None:  # finished before: nothing to train, its summary stands
                        r.finished = True
                        continue
                    self._load(r, state)
                r.run.open()
                with r.rng:  # the collector is built where `train` builds it in the run's RNG stream
                    r.collector = make_collector(r.cfg, r.policy, seed=r.run.collector_seed)
                r.iterator = iter(r.collector)
                r.frames0, r.steps0 = r.frames, r.steps_done
            self.model_steps = 0
            self.t0 = time.perf_counter()
            self.timing = {"collect": 0.0, "learn": 0.0, "after_batch": 0.0}  # wall seconds per phase, for the record
        except BaseException:  # a run that cannot start (a task mismatch, a bad checkpoint): free every lock
            self.close()
            raise

    @property
    def live(self) -> list[_Stacked]:
        return [r for r in self.runs if not r.finished]

    # -- the three phases of one iteration ------------------------------------------------------------------
    def collect(self) -> None:
        """One collected batch per live run, recorded and stored; sets the gradient steps each run owes."""
        for r in self.live:
            with r.rng:
                data: TensorDictBase = next(r.iterator)
            self.bar_update(r.run.record_batch(data))
            r.frames, r.owed = observe_batch(r.buffer, data, r.frames, r.steps_done, r.cfg.warmup_frames,
                                             r.cfg.frames_per_gradient_step)

    def learn(self) -> int:
        """The owed gradient steps, stacked: step i advances every live run owing more than i.  Returns the
        number of stacked steps."""
        live = self.live
        steps = max((r.owed for r in live), default=0)
        for i in range(steps):
            stepping = [r for r in live if r.owed > i]
            out = self.learner.step([r.index for r in stepping])
            self.model_steps += len(stepping)
            for j, r in enumerate(stepping):
                r.steps_done += 1
                r.last = (out, j)
        for r in live:
            r.owed = 0
        return steps

    def after_batch(self, log_diagnostics: bool = False) -> None:
        """What `train` does after a batch's steps: weights to the collector, logs, periodic evaluation,
        checkpoint, and the end of each run that reached its budget."""
        elapsed = time.perf_counter() - self.t0
        for r in self.live:
            r.collector.update_policy_weights_()
            if r.last is not None and (log_diagnostics or not r.diagnostics_logged):
                out, j = r.last
                r.run.log_diagnostics(step_diagnostics(out, r.buffer, self.learner.optimizer.lr[r.index], run=j) | {
                    "train/frames": r.frames, "speed/env_frames_per_s": (r.frames - r.frames0) / elapsed,
                    "speed/gradient_steps_per_s": (r.steps_done - r.steps0) / elapsed,
                    "speed/stacked_gradient_steps_per_s": self.model_steps / elapsed})
                r.diagnostics_logged = True
            r.run.after_batch(r.policy, partial(self._save, r))
            if r.run.done:
                self._finish(r)

    # -- the loop -------------------------------------------------------------------------------------------
    def bar_update(self, n: int) -> None:
        if getattr(self, "_bar", None) is not None:
            self._bar.update(n)

    def train(self) -> list[dict]:
        """Run every run to its episode budget; returns the summaries (also in each run's summary.json)."""
        self.t0 = last_log = time.perf_counter()
        for r in self.runs:
            r.run.t0 = self.t0
        self._bar = tqdm(total=sum(c.episodes for c in self.configs),
                         initial=sum(min(r.record.count, r.cfg.episodes) for r in self.runs), unit="ep",
                         disable=not self.show, position=self.position, dynamic_ncols=True,
                         desc="+".join(dict.fromkeys(c.sensors for c in self.configs)) + f" x{len(self.runs)}")
        try:
            for r in self.live:
                if r.run.done:  # resumed at its budget: only the outputs are missing
                    self._finish(r)
            while self.live:
                t = time.perf_counter()
                self.collect()
                t1 = time.perf_counter()
                try:
                    self.learn()
                except NonFiniteError as err:  # the stack stops: every run keeps its last good checkpoint
                    raise RunStopped(f"stacked runs {', '.join(r.cfg.run_name for r in self.live)} stopped: {err}; "
                                     "their last checkpoints are intact: rerun the same command with --resume"
                                     ) from err
                now = time.perf_counter()
                log_now = now - last_log > 5.0
                self.after_batch(log_diagnostics=log_now)
                t2 = time.perf_counter()
                self.timing["collect"] += t1 - t
                self.timing["learn"] += now - t1
                self.timing["after_batch"] += t2 - now
                if log_now:
                    last_log = now
                    self._bar.set_postfix(steps_per_s=f"{self.model_steps / (now - self.t0):.0f}",
                                          live=len(self.live))
        finally:
            self._bar.close()
            self._bar = None
            self.close()
        return [r.summary for r in self.runs]

    def close(self) -> None:
        """Shut the live runs' collectors down, release the run directories and give the process its RNG state
        back."""
        for r in self.live:
            if r.collector is not None:
                r.collector.shutdown()
                r.collector = None
        for run in self._runs_to_close:
            run.close()
        torch.set_rng_state(self._outer_rng)

    # -- per-run chores -------------------------------------------------------------------------------------
    def _learner_state(self, r: _Stacked) -> dict:
        """Run `r`'s learner in `VRACERTrainer.state_dict(network=False)`'s format (a `torch.optim.Adam` state; the
        network is saved with the policy), so that a stacked run resumes alone and a single run inside a stack."""
        return {"buffer": r.buffer.state_dict(), "optimizer": self.learner.optimizer.run_state_dict(r.index),
                "frames": r.frames, "steps_done": r.steps_done, "base_lr": [float(r.cfg.lr)], "skipped_steps": 0}

    def _payload(self, r: _Stacked) -> dict:
        """Run `r`'s policy payload: its slice of the stack as a single run's V-RACER network."""
        return policy_payload(self.stack.net(r.index, **r.cfg.net_kwargs()), r.cfg.net_kwargs(), r.cfg.sensors,
                              r.run.task, r.cfg.sensor_noise, algorithm=VRACERLearner.algorithm)

    def _save(self, r: _Stacked) -> None:
        r.run.save(self._payload(r), self._learner_state(r),
                   {"torch": r.rng.state.clone(), "python": random.getstate()}, stacked=True)

    def _load(self, r: _Stacked, state: dict) -> None:
        """Load a run's checkpoint (written by `train` or by `train_many`) into its slice of the stack."""
        self.stack.load_run_state_dict(r.index, state["policy"]["net"])
        trainer = learner_state(state)
        # the envs restart their episodes in flight: the memory drops their staged steps
        r.buffer.load_state_dict(without_episodes_in_flight(trainer["buffer"]))
        self.learner.optimizer.load_run_state_dict(r.index, trainer["optimizer"])
        r.frames, r.steps_done = int(trainer["frames"]), int(trainer["steps_done"])
        r.rng.state = state["rng"]["torch"].clone()

    def _finish(self, r: _Stacked) -> None:
        """Freeze run `r` at its budget and write what `train` writes at the end."""
        r.finished = True
        if r.collector is not None:
            r.collector.shutdown()
            r.collector = None
        r.summary = r.run.finish(partial(self._save, r), self._payload(r), r.policy,
                                 r.frames, r.steps_done, r.frames0, r.steps0, stacked_runs=self.stack.runs,
                                 stacked_phase_seconds=dict(self.timing))


def configs_for_seeds(base: VRACERConfig, seeds: list[int], **overrides) -> list[VRACERConfig]:
    """One config per seed from `base` (with `overrides`), collecting in-process as stacked runs do."""
    return [dataclasses.replace(base, seed=int(s), workers=0, **overrides) for s in seeds]
