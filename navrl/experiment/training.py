"""The one training loop: any `Learner` on the navigation env, with everything a run does around it.

Read `train` top to bottom: the learner (built by the caller's factory), resume, the run's directory and logger,
the collector, then the loop::

    for data in collector:
        run.record_batch(data)             # finished episodes: return, success, outcome
        learner.update(data)               # store the batch, take the gradient steps it owes
        collector.update_policy_weights_()
        run.after_batch(...)               # periodic evaluation and checkpoint when due

and the end (last checkpoint, exported policy, final evaluation, summary).  V-RACER
(`navrl.experiment.single_run`), SAC (``recipes/sac``) and PPO (``recipes/ppo``) all train through it; a stack
of V-RACER runs shares one learner across runs instead (`navrl.experiment.stacked_runs`).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import sys
import time
from collections.abc import Callable

import torch
from tqdm import tqdm

from envs.navigation import NavigationConfig
from navrl.backends.local_collectors import CollectorWorkerError
from navrl.vracer.learner import NonFiniteError

from .checkpoint import rng_state, set_rng_state
from .config import RunConfig, parse_args, task_of
from .factories import check_backend, make_collector
from .learner import Learner
from .run import Run, RunStopped, summary_text

__all__ = ["LOG_INTERVAL_S", "main", "train"]

#: seconds between two logged sets of the learner's diagnostics and speed scalars
LOG_INTERVAL_S = 5.0

LearnerFactory = Callable[[RunConfig, NavigationConfig], Learner]


def train(cfg: RunConfig, make_learner: LearnerFactory) -> dict:
    """Train one swimmer with the learner `make_learner(cfg, task)` builds; returns the final evaluation summary
    (also written to <run>/summary.json).

    Expected faults (a collector out of restarts, a non-finite step, a checkpoint that cannot be written, a run
    directory in use) raise :class:`~navrl.experiment.run.RunStopped`, whose message names the last good
    checkpoint; `main` prints it as one line."""
    check_backend(cfg)
    task = task_of(cfg)
    run = Run(cfg, task)  # locks the directory; refuses one that holds another run
    try:
        return _train(cfg, task, run, make_learner)
    finally:
        run.close()


def _train(cfg: RunConfig, task: NavigationConfig, run: Run, make_learner: LearnerFactory) -> dict:
    if cfg.workers > 0 and cfg.backend == "local":
        mp.set_start_method("fork", force=True)  # 0.1 s worker start instead of spawn's ~4 s
    torch.set_num_threads(cfg.threads)

    # 1. the learner: its networks, memory, losses and optimisers
    learner = make_learner(cfg, task)
    if learner.algorithm != cfg.algorithm:
        raise ValueError(f"the learner is {learner.algorithm!r} but its config {type(cfg).__name__} names "
                         f"{cfg.algorithm!r}: set the config's ALGORITHM to the learner's")

    # 2. resume: everything but the envs' episodes in flight, which restart
    state = run.resume_state()
    if state is not None:
        finished = run.finished_summary()
        if finished is not None:
            if cfg.progress:
                print(f"{run.dir} is finished ({run.record.count:,} of {cfg.episodes:,} episodes, summary.json): "
                      "nothing to resume; pass a larger --episodes to train it further")
            return finished
        learner.load(state)
        set_rng_state(state["rng"])

    # 3. directory, config file, logger, evaluation schedule; 4. collector (seeded anew on each resume)
    run.open()
    try:
        collector = make_collector(cfg, learner.policy, seed=run.collector_seed)
    except CollectorWorkerError as err:  # e.g. a Ray worker that did not join within --ray-connect-timeout
        raise run.stopped(err) from err

    def save() -> None:
        run.save(learner.policy_payload(), learner.state_dict(), rng_state())

    # 5. the loop
    run.t0, frames0, steps0 = time.perf_counter(), learner.frames, learner.steps_done
    last_log = -math.inf  # the first batch after a gradient step logs at once, then every LOG_INTERVAL_S
    bar = tqdm(total=cfg.episodes, initial=run.record.count, unit="ep", disable=not cfg.progress, desc=cfg.run_name)
    try:
        for data in collector:
            bar.update(run.record_batch(data))
            learner.update(data)
            collector.update_policy_weights_()
            now = time.perf_counter()
            if now - last_log > LOG_INTERVAL_S and learner.steps_done > steps0:
                elapsed = now - run.t0
                run.log_diagnostics(learner.diagnostics() | {
                    "train/frames": learner.frames, "speed/env_frames_per_s": (learner.frames - frames0) / elapsed,
                    "speed/gradient_steps_per_s": (learner.steps_done - steps0) / elapsed})
                bar.set_postfix(success=f"{run.record.recent_success_rate():.1%}", **learner.progress())
                last_log = now
            run.after_batch(learner.policy, save)
            if run.done:
                break
    except (CollectorWorkerError, NonFiniteError) as err:
        raise run.stopped(err) from err
    finally:
        bar.close()
        collector.shutdown()

    # 6. last checkpoint, exported policy, final deterministic evaluation, figures and summary
    summary = run.finish(save, learner.policy_payload(), learner.policy, learner.frames, learner.steps_done,
                         frames0, steps0, collector_restarts=getattr(collector, "restarts", 0),
                         collector_failures=list(getattr(collector, "failures", [])),
                         skipped_steps=learner.skipped_steps)
    if cfg.progress:
        print(summary_text(summary, run.dir))
    return summary


def main(defaults: RunConfig, make_learner: LearnerFactory, description: str | None = None,
         argv: list[str] | None = None) -> int:
    """A training recipe's command line: ``--flags`` over ``defaults``, `train`, and an expected fault as one
    ``error:`` line (exit code 1) instead of a traceback."""
    cfg = parse_args(defaults, argv, description=description)
    try:
        train(cfg, make_learner)
    except (RunStopped, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
