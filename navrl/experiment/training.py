"""The one training loop: the runs of a `LearnerGroup` on the navigation env, with everything a run does around it.

A group is one `Learner` (`SingleLearner`: a V-RACER, SAC or PPO run) or the K runs of a stack that share one
gradient step (`navrl.experiment.stacked_runs.StackedVRACERGroup`).  Read `train_runs` top to bottom: each run's
`Run` (directory lock), the group (built by the caller's factory), each run's resume, directory, logger and
collector, then the loop::

    while some run is short of its budget:
        for each live run:  data = next(its collector);  run.record_batch(data)
        group.update(batches)                  # store each batch, take the gradient steps each run owes
        for each live run:
            collector.update_policy_weights_()
            run.after_batch(...)               # logs, periodic evaluation and checkpoint when due
            if run.done: finish it             # last checkpoint, exported policy, final evaluation, summary

Ctrl-C stops the loop cleanly (`TrainingInterrupted`): the first one lets the batch in hand finish, then every run
saves its checkpoint; a second one, or a KeyboardInterrupt raised inside a gradient step, keeps each run's last
checkpoint instead (a checkpoint taken there could hold half a step).  `main` prints which, and the command that
continues, and exits with 130.

`train(cfg, make_learner)` is that loop for one run: V-RACER (`navrl.experiment.single_run`), SAC (``recipes/sac``)
and PPO (``recipes/ppo``) train through it, and `navrl.experiment.stacked_runs.train_many` is the same loop for a
stack.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import shlex
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from envs.navigation import NavigationConfig
from navrl.backends.local_collectors import CollectorWorkerError
from navrl.vracer.learner import NonFiniteError

from .config import RunConfig, parse_args, parse_seeds_args, task_of
from .factories import check_backend, make_collector
from .learner import Learner, LearnerGroup, SingleLearner
from .monitor import compile_notice
from .run import Run, RunStopped, summary_text

__all__ = ["EXIT_INTERRUPTED", "LOG_INTERVAL_S", "TrainingInterrupted", "main", "resume_command", "train",
           "train_runs"]

#: seconds between two logged sets of a run's learner diagnostics and speed scalars
LOG_INTERVAL_S = 5.0

#: exit status after Ctrl-C (128 + SIGINT, what a shell reports for a process that SIGINT ended)
EXIT_INTERRUPTED = 128 + signal.SIGINT

LearnerFactory = Callable[[RunConfig, NavigationConfig], Learner]
GroupFactory = Callable[[list[RunConfig], NavigationConfig], LearnerGroup]


class TrainingInterrupted(RunStopped):
    """Ctrl-C (or another KeyboardInterrupt) stopped the loop; the message says, per run, whether its checkpoint
    was saved now or its last one kept, and where.  ``checkpoints``: each run's checkpoint file (None: none yet)."""

    def __init__(self, message: str, checkpoints: dict[str, Path | None]):
        super().__init__(message)
        self.checkpoints = checkpoints


def train(cfg: RunConfig, make_learner: LearnerFactory) -> dict:
    """Train one swimmer with the learner `make_learner(cfg, task)` builds; returns the final evaluation summary
    (also written to <run>/summary.json).

    Expected faults (a collector out of restarts, a non-finite step, a checkpoint that cannot be written, a run
    directory in use) raise :class:`~navrl.experiment.run.RunStopped`, whose message names the last good
    checkpoint; `main` prints it as one line.  Ctrl-C raises `TrainingInterrupted` (a `RunStopped`), after the
    checkpoint it allows (see the module docstring)."""
    check_backend(cfg)
    if cfg.workers > 0 and cfg.backend == "local":
        mp.set_start_method("fork", force=True)  # 0.1 s worker start instead of spawn's ~4 s
    return train_runs([cfg], lambda configs, task: SingleLearner(make_learner(configs[0], task)))[0]


def train_runs(configs: list[RunConfig], make_group: GroupFactory, progress: bool | None = None,
               position: int = 0) -> list[dict]:
    """Train the runs of `configs` (one task) with the learners of ``make_group(configs, task)``, each to its own
    budget; returns their summaries in order.  `progress`: one bar over all runs (default: any config's
    ``progress``); `position`: its line, for processes training side by side (`navrl.experiment.schedule`)."""
    task = task_of(configs[0])
    runs: list[Run] = []
    try:
        for cfg in configs:  # each locks its directory and refuses one that holds another run
            runs.append(Run(cfg, task))
        show = any(c.progress for c in configs) if progress is None else progress
        return _train(runs, task, make_group, show, position)
    finally:
        for run in runs:
            run.close()


@dataclass
class _Member:
    """One run of the loop: its `Run`, its learner (a stacked run's view of the shared one) and its collector."""

    index: int
    run: Run
    learner: Learner
    collector: object = None
    batches: Iterator[TensorDictBase] | None = None
    frames0: int = 0
    steps0: int = 0
    last_log: float = -math.inf  # the first batch after a gradient step logs at once, then every LOG_INTERVAL_S
    summary: dict | None = None


def _train(runs: list[Run], task: NavigationConfig, make_group: GroupFactory, show: bool, position: int
           ) -> list[dict]:
    torch.set_num_threads(max(1, min(runs[0].cfg.threads, os.cpu_count() or 1)))

    # 1. the learners: networks, memories, losses and optimisers
    group = make_group([run.cfg for run in runs], task)
    members: list[_Member] = []
    try:
        members = [_Member(i, run, learner) for i, (run, learner) in enumerate(zip(runs, group.members, strict=True))]
        for m in members:
            if m.learner.algorithm != m.run.cfg.algorithm:
                raise ValueError(f"the learner is {m.learner.algorithm!r} but its config {type(m.run.cfg).__name__} "
                                 f"names {m.run.cfg.algorithm!r}: set the config's ALGORITHM to the learner's")
        for m in members:
            _start(m, group, show and len(members) == 1)
        return _loop(members, group, show, position)
    finally:
        for m in members:
            if m.collector is not None:
                m.collector.shutdown()
        group.close()


def _start(m: _Member, group: LearnerGroup, say_finished: bool) -> None:
    """2. resume (everything but the envs' episodes in flight, which restart); 3. directory, config file, logger,
    evaluation schedule; 4. the collector, seeded anew on each resume."""
    run = m.run
    state = run.resume_state()
    if state is not None:
        m.summary = run.finished_summary()
        if m.summary is not None:  # finished before: nothing to train, its summary stands
            if say_finished:
                print(f"{run.dir} is finished ({run.record.count:,} of {run.cfg.episodes:,} episodes, summary.json): "
                      "nothing to resume; pass a larger --episodes to train it further")
            group.freeze(m.index)
            return
        m.learner.load(state)
        group.set_rng_state(m.index, state["rng"])
    run.open()
    try:
        with group.rng(m.index):  # where a run's collector is built in its RNG stream
            m.collector = make_collector(run.cfg, m.learner.policy, seed=run.collector_seed)
    except CollectorWorkerError as err:  # e.g. a Ray worker that did not join within --ray-connect-timeout
        raise run.stopped(err) from err
    m.batches = iter(m.collector)
    m.frames0, m.steps0 = m.learner.frames, m.learner.steps_done


def _save(m: _Member, group: LearnerGroup) -> None:
    m.run.save(m.learner.policy_payload(), m.learner.state_dict(), group.rng_state(m.index),
               **group.checkpoint_extras())


def _finish(m: _Member, group: LearnerGroup, phases: dict[str, float]) -> None:
    """6. last checkpoint, exported policy, final deterministic evaluation, figures and summary; the run freezes."""
    collector, m.collector = m.collector, None
    extras = {"collector_restarts": getattr(collector, "restarts", 0),
              "collector_failures": list(getattr(collector, "failures", [])),
              "skipped_steps": m.learner.skipped_steps,
              # the last gradient step's scalars as logged (V-RACER's: the memory's reward standardisation, c_max,
              # far fraction, beta), so that a run's end state is read from its committed summary, not its checkpoint
              "last_diagnostics": m.learner.diagnostics()}
    collector.shutdown()
    group.freeze(m.index)
    learner = m.learner
    m.summary = m.run.finish(partial(_save, m, group), learner.policy_payload(), learner.policy, learner.frames,
                             learner.steps_done, m.frames0, m.steps0, **extras, **group.summary_extras(phases))


def _stopped(live: list[_Member], err: BaseException) -> RunStopped:
    if len(live) == 1:
        return live[0].run.stopped(err)
    return RunStopped(f"stacked runs {', '.join(m.run.cfg.run_name for m in live)} stopped: {err}; their last "
                      "checkpoints are intact: rerun the same command with --resume")


def _loop(members: list[_Member], group: LearnerGroup, show: bool, position: int) -> list[dict]:
    """5. the loop, until every run reached its budget."""
    t0 = time.perf_counter()
    for m in members:
        m.run.t0 = t0
    phases = {"collect": 0.0, "learn": 0.0, "after_batch": 0.0}  # wall seconds per phase, for the record
    cfgs = [m.run.cfg for m in members]
    bar = tqdm(total=sum(c.episodes for c in cfgs), initial=sum(min(m.run.record.count, m.run.cfg.episodes)
                                                                 for m in members),
               unit="ep", disable=not show, position=position, dynamic_ncols=True,
               desc=cfgs[0].run_name if len(cfgs) == 1 else
               "+".join(dict.fromkeys(c.sensors for c in cfgs)) + f" x{len(cfgs)}")
    live = [m for m in members if m.summary is None]
    trained = bool(live)
    # where a KeyboardInterrupt finds the loop: a checkpoint is consistent between batches, while collecting (no
    # run has stored or counted its new batch) and after the gradient steps; not inside them
    at = _Where()
    try:
        with compile_notice(bar), _deferred_interrupt() as interrupted:  # the bar says so while steps compile
            for m in live:
                if m.run.done:  # resumed at its budget: only the outputs are missing
                    at.finishing = m.index
                    _finish(m, group, phases)
            at.finishing = None
            live = [m for m in live if m.summary is None]
            while live:
                at.phase = "collect"
                t = time.perf_counter()
                batches = {}
                for m in live:
                    with group.rng(m.index):
                        batches[m.index] = next(m.batches)
                at.phase = "learn"
                for m in live:
                    bar.update(m.run.record_batch(batches[m.index]))
                t1 = time.perf_counter()
                group.update(batches)
                t2 = time.perf_counter()
                at.phase = "after_batch"
                for m in live:
                    m.collector.update_policy_weights_()
                    learner = m.learner
                    if t2 - m.last_log > LOG_INTERVAL_S and learner.steps_done > m.steps0:
                        elapsed = t2 - m.run.t0
                        m.run.log_diagnostics(learner.diagnostics() | group.speed_scalars(elapsed) | {
                            "train/frames": learner.frames,
                            "speed/env_frames_per_s": (learner.frames - m.frames0) / elapsed,
                            "speed/gradient_steps_per_s": (learner.steps_done - m.steps0) / elapsed})
                        m.last_log = t2
                        if len(members) == 1:
                            bar.set_postfix(success=f"{m.run.record.recent_success_rate():.1%}", **learner.progress())
                        else:
                            bar.set_postfix(live=len(live), **group.progress(elapsed))
                    m.run.after_batch(learner.policy, partial(_save, m, group))
                    if m.run.done:
                        at.finishing = m.index
                        _finish(m, group, phases)
                        at.finishing = None
                phases["collect"] += t1 - t
                phases["learn"] += t2 - t1
                phases["after_batch"] += time.perf_counter() - t2
                live = [m for m in live if m.summary is None]
                if live and interrupted():  # the first Ctrl-C, now that the batch is done
                    raise KeyboardInterrupt
    except (CollectorWorkerError, NonFiniteError) as err:
        raise _stopped(live, err) from err
    except KeyboardInterrupt:
        bar.close()
        raise _interrupted(live, group, at) from None
    finally:
        bar.close()
    if show and len(members) == 1 and trained:
        print(summary_text(members[0].summary, members[0].run.dir))
    return [m.summary for m in members]


@dataclass
class _Where:
    """Where the loop is, for a KeyboardInterrupt: its phase, and the run writing its final outputs (if one is)."""

    phase: str = "start"
    finishing: int | None = None


#: the phases in which a run's learner, memory and record agree, so that a checkpoint may be taken
_CONSISTENT = ("collect", "after_batch")
#: why a run's last checkpoint is kept rather than one saved at the interruption
_KEPT_BECAUSE = {
    "start": "interrupted before its first batch, nothing new to save",
    "learn": "interrupted inside its gradient steps, where a checkpoint could hold half a step",
    "finish": "interrupted while writing its final outputs (the final checkpoint comes first)",
}


@contextmanager
def _deferred_interrupt() -> Iterator[Callable[[], bool]]:
    """The first Ctrl-C (SIGINT) only asks the loop to stop (the block's value, a callable, then returns True): it
    finishes the batch in hand, its gradient steps and any evaluation or checkpoint due, so that every run can save
    a consistent checkpoint.  A second Ctrl-C raises KeyboardInterrupt at once.  Outside the main thread, or under
    a SIGINT handler someone else installed, SIGINT is left alone (a KeyboardInterrupt is still handled)."""
    if threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield lambda: False
        return
    asked: list[float] = []

    def handler(signum, frame) -> None:
        if asked:
            raise KeyboardInterrupt
        asked.append(time.monotonic())
        # os.write, not print: a handler that prints while the bar is printing could hit a reentrant write
        os.write(2, b"\nCtrl-C: stopping after this batch (its gradient steps, any evaluation or checkpoint due), "
                    b"then saving a checkpoint; Ctrl-C again to stop at once and keep the last checkpoint\n")

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(asked)
    finally:
        signal.signal(signal.SIGINT, previous)


def _interrupted(live: list[_Member], group: LearnerGroup, at: _Where) -> TrainingInterrupted:
    """Save each live run's checkpoint where that is consistent, else keep its last; the message says which."""
    lines, checkpoints = [], {}
    for m in live:
        run, name = m.run, m.run.cfg.run_name
        if m.summary is not None:
            lines.append(f"{name}: finished, its outputs are written ({run.dir})")
            checkpoints[name] = run.ckpt_path
            continue
        finishing = at.finishing == m.index
        why = _KEPT_BECAUSE["finish" if finishing else at.phase] if finishing or at.phase not in _CONSISTENT else ""
        if not why:
            try:
                run.log_episodes()  # a batch recorded but not yet logged: the resumed curve has no gap
                _save(m, group)
                lines.append(f"{name}: checkpoint saved now, at {run.saved_episodes:,} episodes: {run.ckpt_path}")
                checkpoints[name] = run.ckpt_path
                continue
            except KeyboardInterrupt:
                why = "a second Ctrl-C interrupted the save (it is atomic: the previous checkpoint is intact)"
            except RunStopped as err:
                why = f"saving failed ({err})"
        if run.saved_episodes is not None or run.ckpt_path.exists():
            at_episodes = f" ({run.saved_episodes:,} episodes)" if run.saved_episodes is not None else ""
            lines.append(f"{name}: {why}: kept its last checkpoint {run.ckpt_path}{at_episodes}")
            checkpoints[name] = run.ckpt_path
        else:
            lines.append(f"{name}: {why}; it wrote no checkpoint yet (--resume starts it again)")
            checkpoints[name] = None
    return TrainingInterrupted("interrupted (Ctrl-C):\n" + "\n".join(f"  {line}" for line in lines), checkpoints)


def resume_command(argv: list[str] | None = None, script: str | None = None) -> str:
    """The command that continues this one: ``python <script> <its arguments> --resume`` (shell-quoted; the
    script as it was typed, ``sys.argv[0]``, and the arguments ``argv``, default ``sys.argv[1:]``)."""
    args = [a for a in (sys.argv[1:] if argv is None else argv) if a != "--no-resume"]
    return shlex.join(["python", script or sys.argv[0], *args, *([] if "--resume" in args else ["--resume"])])


def main(defaults: RunConfig, make_learner: LearnerFactory, description: str | None = None,
         argv: list[str] | None = None, stacked: GroupFactory | None = None) -> int:
    """A training recipe's command line: ``--flags`` over ``defaults``, `train`, and an expected fault as one
    ``error:`` line (exit code 1) instead of a traceback; Ctrl-C as the checkpoint saved or kept and the command
    that continues (exit code 130, `EXIT_INTERRUPTED`).  With `stacked` (a `LearnerGroup` factory) the recipe
    also takes ``--seeds S [S ...]``: those seeds' runs train as one stack in this process (`train_runs`)."""
    configs = ([parse_args(defaults, argv, description=description)] if stacked is None
               else parse_seeds_args(defaults, argv, description=description))
    try:
        if len(configs) == 1:
            train(configs[0], make_learner)
        else:
            train_runs(configs, stacked)
    except TrainingInterrupted as err:
        print(f"\n{err}\ncontinue with: {resume_command(argv)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:  # before the loop (building the learner or the collectors) or after it
        print(f"\ninterrupted (Ctrl-C) outside the training loop: the run's last checkpoint, if any, is as it was\n"
              f"continue with: {resume_command(argv)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (RunStopped, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
