"""Train one navigation swimmer with V-RACER + ReF-ER: the story of every `recipes/train_*.py`.

Read `train` top to bottom like a TorchRL sota-implementation: environment, policy, collector, replay memory,
loss, optimiser, logger, then one visible loop.  What it is built from lives in `navrl.experiment.factories`, its
directory, logger, schedule and outputs in `navrl.experiment.run`; nothing imports this module but the recipes
(and the Ray backend, which runs `train` as a task).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import sys
import time

import torch
from tqdm import tqdm

from navrl.backends.local_collectors import CollectorWorkerError
from navrl.vracer.learner import NonFiniteError

from .checkpoint import rng_state, set_rng_state
from .config import SwimmerConfig, parse_args, task_of
from .factories import check_backend, make_collector, make_learner
from .run import Run, RunStopped, summary_text

__all__ = ["main", "train"]


def train(cfg: SwimmerConfig) -> dict:
    """Train one swimmer; returns the final evaluation summary (also written to <run>/summary.json).

    Expected faults (a collector out of restarts, a non-finite step, a checkpoint that cannot be written, a run
    directory in use) raise :class:`~navrl.experiment.run.RunStopped`, whose message names the last good
    checkpoint; `main` prints it as one line."""
    check_backend(cfg)
    task = task_of(cfg)
    run = Run(cfg, task)  # locks the directory; refuses one that holds another run
    try:
        return _train(cfg, task, run)
    finally:
        run.close()


def _train(cfg: SwimmerConfig, task, run: Run) -> dict:
    if cfg.workers > 0 and cfg.backend == "local":
        mp.set_start_method("fork", force=True)  # 0.1 s worker start instead of spawn's ~4 s
    torch.set_num_threads(cfg.threads)

    # 1. network (policy and value views), 2. replay memory, 3. loss, 4. optimiser and learner
    ac, trainer = make_learner(cfg, task)

    # resume: everything but the envs' episodes in flight, which restart
    state = run.resume_state()
    if state is not None:
        finished = run.finished_summary()
        if finished is not None:
            if cfg.progress:
                print(f"{run.dir} is finished ({run.record.count:,} of {cfg.episodes:,} episodes, summary.json): "
                      "nothing to resume; pass a larger --episodes to train it further")
            return finished
        ac.net.load_state_dict(state["policy"]["net"])
        trainer.load_state_dict(state["trainer"])
        set_rng_state(state["rng"])

    # 5. directory, config file, logger, evaluation schedule; 6. collector (seeded anew on each resume)
    run.open()
    try:
        collector = make_collector(cfg, ac.policy, seed=run.collector_seed)
    except CollectorWorkerError as err:  # e.g. a Ray worker that did not join within --ray-connect-timeout
        raise run.stopped(err) from err

    def save() -> None:
        run.save(ac.net, trainer.state_dict(network=False), rng_state())  # the network is saved as the policy

    # 7. the loop
    run.t0, frames0, steps0 = time.perf_counter(), trainer.frames, trainer.steps_done
    last_log = -math.inf  # the first batch with a gradient step logs at once, then every 5 s
    bar = tqdm(total=cfg.episodes, initial=run.record.count, unit="ep", disable=not cfg.progress, desc=cfg.run_name)
    out = None
    try:
        for data in collector:
            bar.update(run.record_batch(data))
            for _ in range(trainer.observe(data)):
                out = trainer.step()
            collector.update_policy_weights_()
            now = time.perf_counter()
            if out is not None and now - last_log > 5.0:
                elapsed = now - run.t0
                run.log_diagnostics(trainer.diagnostics(out) | {
                    "train/frames": trainer.frames, "speed/env_frames_per_s": (trainer.frames - frames0) / elapsed,
                    "speed/gradient_steps_per_s": (trainer.steps_done - steps0) / elapsed})
                bar.set_postfix(success=f"{run.record.recent_success_rate():.1%}", steps=trainer.steps_done,
                                beta=f"{trainer.buffer.beta:.3f}")
                last_log = now
            run.after_batch(ac.policy, save)
            if run.done:
                break
    except (CollectorWorkerError, NonFiniteError) as err:
        raise run.stopped(err) from err
    finally:
        bar.close()
        collector.shutdown()

    # 8. last checkpoint, exported policy, final deterministic evaluation, figures and summary
    summary = run.finish(save, ac.net, ac.policy, trainer.frames, trainer.steps_done, frames0, steps0,
                         collector_restarts=getattr(collector, "restarts", 0),
                         collector_failures=list(getattr(collector, "failures", [])),
                         skipped_steps=trainer.skipped_steps)
    if cfg.progress:
        print(summary_text(summary, run.dir))
    return summary


def main(defaults: SwimmerConfig, description: str | None = None, argv: list[str] | None = None) -> int:
    """A training recipe's command line: ``--flags`` over ``defaults``, `train`, and an expected fault as one
    ``error:`` line (exit code 1) instead of a traceback."""
    cfg = parse_args(defaults, argv, description=description)
    try:
        train(cfg)
    except (RunStopped, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
