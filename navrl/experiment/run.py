"""One run's life on disk, the same for a single run, a run inside a stack and a Ray task: `Run`.

A run owns its directory (``<out_dir>/<name>``: ``config.json``, ``checkpoint.pt``, ``policy.pt``,
``summary.json``, figures), its TensorBoard writer, the record of every finished training episode, and the
schedule of its periodic evaluations and checkpoints.  It knows no algorithm: what trains it (any
`navrl.experiment.learner.Learner`, or one run of a stack) hands it the policy payload (the exported policy,
which names its algorithm), the learner's state and the RNG state to save, and the numbers for its summary.

Faults a run expects end in :class:`RunStopped`, whose message names the last good checkpoint and how to go on:
a second process on a directory in use (:class:`RunDirectoryInUse`: an OS lock on ``<run>/.lock``, released by
the kernel when its holder dies, so a killed run never leaves it stuck), a checkpoint that cannot be written
(:class:`CheckpointWriteError`: the previous one stays intact, the write is atomic), non-finite weights (never
saved), a collector out of restarts, a non-finite step.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path

from tensordict import TensorDictBase

from envs.navigation import NavigationConfig, NavigationEnv, task_record
from navrl.backends.local_collectors import CLOSE_IN_WORKERS

from .checkpoint import load_checkpoint, save_checkpoint
from .config import EVAL_SEED, RunConfig
from .evaluation import evaluate, evaluation_swimmers
from .export import write_policy
from .figures import plot_evaluation, plot_heading_field, plot_training_curve
from .monitor import EpisodeRecord, ResumableTensorboardLogger, finished_episodes
from .provenance import provenance

__all__ = ["RESUME_SEED_STRIDE", "CheckpointWriteError", "ResumeMismatch", "Run", "RunDirectoryInUse", "RunStopped",
           "check_resumed_task", "summary_text"]

#: a resumed run's collectors are seeded ``seed + RESUME_SEED_STRIDE * resumes``: it does not replay old episodes
RESUME_SEED_STRIDE = 7919
LOCK_FILE = ".lock"


class RunStopped(RuntimeError):
    """A run stopped for a reason it expects (the message says what happened and how to go on)."""


class RunDirectoryInUse(RunStopped):
    """Another live process trains in this run directory."""


class ResumeMismatch(RunStopped, ValueError):
    """A checkpoint from another learner or task than the run that would resume it."""


class CheckpointWriteError(RunStopped):
    """A checkpoint could not be written; the previous one is intact."""


class Run:
    """Directory, config file, logger, episode record, evaluation/checkpoint schedule, save / resume / finish.

    Life: ``Run(cfg, task)`` (refuses a directory holding another run unless ``cfg.resume``) → ``resume_state()``
    (the checkpoint to continue from, or None) → ``open()`` → per collected batch ``record_batch(data)``, then
    ``after_batch(...)`` → ``finish(...)``.
    """

    def __init__(self, cfg: RunConfig, task: NavigationConfig):
        self.cfg, self.task = cfg, task
        self.dir = Path(cfg.out_dir) / cfg.run_name
        self.ckpt_path = self.dir / "checkpoint.pt"
        self._lock_fd: int | None = None
        self._lock()  # first: a directory in use is refused as such
        if any(p.name != LOCK_FILE for p in self.dir.iterdir()) and not cfg.resume:
            self.close()
            raise FileExistsError(f"{self.dir} holds a run; pass --resume to continue it or --name to start another")
        self.record = EpisodeRecord(window=201)
        self.resumes = 0
        self.logger: ResumableTensorboardLogger | None = None
        self.eval_env: NavigationEnv | None = None
        self.next_eval = self.next_ckpt = 0
        self._logged_until = 0
        self.saved_episodes: int | None = None  # episodes of the last checkpoint written (None: none yet)
        self.t0 = time.perf_counter()
        self.wall_before = 0.0  # wall seconds of the sessions before this one (restored on resume)
        self.stop_reason: str | None = None  # why the run stopped before its episode budget, if it did
        # the command and commit of this session, taken as it starts (for its summary: `navrl.experiment.provenance`)
        self.provenance = provenance()

    # -- one writer per directory ---------------------------------------------------------------------------
    def _lock(self) -> None:
        """Take the directory's lock (``flock``: held while this process lives, whatever kills it)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirectoryInUse(f"{self.dir} is in use by another training process (pid {holder}): wait for it "
                                    "to finish or stop it, or train under another --name") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._lock_fd = fd
        CLOSE_IN_WORKERS.add(fd)  # forked collector workers drop their copy

    def close(self) -> None:
        """Release the directory's lock (also released by the OS when the process ends)."""
        if self._lock_fd is not None:
            CLOSE_IN_WORKERS.discard(self._lock_fd)
            os.close(self._lock_fd)
            self._lock_fd = None

    def stopped(self, err: BaseException) -> RunStopped:
        """A :class:`RunStopped` for ``err``, naming the last good checkpoint and how to continue."""
        if self.saved_episodes is not None or self.ckpt_path.exists():
            at = f" ({self.saved_episodes:,} episodes)" if self.saved_episodes is not None else ""
            tail = f"its last checkpoint {self.ckpt_path}{at} is intact: rerun the same command with --resume"
        else:
            tail = "it wrote no checkpoint yet: rerun the same command to start it again"
        return RunStopped(f"{self.cfg.run_name} stopped: {err}; {tail}")

    # -- start ----------------------------------------------------------------------------------------------
    def resume_state(self) -> dict | None:
        """The checkpoint to continue from (``cfg.resume`` and one exists; its task and algorithm checked), with the
        episode record restored and the resume counted; None for a fresh run.  The caller restores its learner
        from it (`Learner.load`)."""
        if not (self.cfg.resume and self.ckpt_path.exists()):
            return None
        state = load_checkpoint(self.ckpt_path, kind="training")
        check_resumed_task(state, self.cfg, self.ckpt_path)
        self.record.load_state_dict(state["record"])
        self.resumes = int(state["resumes"]) + 1
        self.wall_before = float(state.get("wall_seconds", 0.0))
        reason = state.get("stop_reason")
        if reason and reason.startswith("success") and self.cfg.stop_at_success:
            self.stop_reason = reason  # a run stopped at its success stays stopped while the flag stands
        self.saved_episodes = self.record.count
        return state

    def finished_summary(self) -> dict | None:
        """The summary of a run resumed after it finished (its budget reached and ``summary.json`` written), or
        None.  Resuming with a larger ``--episodes`` trains it further."""
        path = self.dir / "summary.json"
        if self.done and path.exists():
            return json.loads(path.read_text())
        return None

    @property
    def collector_seed(self) -> int:
        """Seed of the run's collector envs: a resumed run does not replay the episodes it already had."""
        return self.cfg.seed + RESUME_SEED_STRIDE * self.resumes

    def open(self) -> None:
        """Directory, ``config.json`` (fresh runs), the logger (a resumed run drops what was logged after its
        checkpoint), the evaluation env and the next evaluation and checkpoint."""
        cfg = self.cfg
        self.dir.mkdir(parents=True, exist_ok=True)
        start = self.record.count
        self.logger = ResumableTensorboardLogger(cfg.run_name, log_dir=cfg.out_dir + "/tensorboard",
                                                 purge_step=start + 1 if self.resumes else None)
        if not self.resumes:
            (self.dir / "config.json").write_text(json.dumps(cfg.record(), indent=2))
        self.eval_env = NavigationEnv(evaluation_swimmers(cfg.eval_episodes), sensors=cfg.sensors,
                                      device=cfg.device, config=self.task)
        self._logged_until = start
        self.next_eval = (start // cfg.eval_every + 1) * cfg.eval_every
        self.next_ckpt = (start // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self.t0 = time.perf_counter()

    # -- per batch ------------------------------------------------------------------------------------------
    @property
    def wall_seconds(self) -> float:
        """Wall seconds the run has trained, over all its sessions (this one from ``t0``)."""
        return self.wall_before + time.perf_counter() - self.t0

    @property
    def done(self) -> bool:
        """The run reached its episode budget, its wall-clock budget (``--max-minutes``) or the success it was to
        stop at (``--stop-at-success``, judged at each periodic evaluation)."""
        if self.stop_reason is None and self.cfg.max_minutes and self.wall_seconds >= 60.0 * self.cfg.max_minutes:
            self.stop_reason = f"wall clock: {self.cfg.max_minutes:g} min"
        return self.record.count >= self.cfg.episodes or self.stop_reason is not None

    @property
    def stopped_by(self) -> str:
        """What ended the run: ``"episodes"``, or the wall clock or the success reached."""
        return self.stop_reason or "episodes"

    def record_batch(self, data: TensorDictBase) -> int:
        """Record the episodes that ended in a collected batch; returns how many (logged by `after_batch`)."""
        return self.record.add(**finished_episodes(data))

    def log_episodes(self) -> None:
        """Log the episodes recorded since the last call (each once: a checkpoint taken outside `after_batch`, at
        an interruption, logs them first, so that a resumed run's curve has no gap)."""
        self.record.log(self.logger, since=self._logged_until)
        self._logged_until = self.record.count

    def log_diagnostics(self, scalars: Mapping[str, float]) -> None:
        """Scalars of the last gradient step (``navrl.vracer.learner.step_diagnostics`` and throughput), on the
        episode axis like every scalar of a run."""
        for k, v in scalars.items():
            self.logger.log_scalar(k, v, step=self.record.count)

    def after_batch(self, policy, save) -> None:
        """Log the batch's episodes, then the periodic evaluation and checkpoint when due (``save()``: write the
        checkpoint, e.g. ``lambda: run.save(...)``)."""
        self.log_episodes()
        if self.record.count >= self.next_eval:
            self.periodic_evaluation(policy)
            self.next_eval += self.cfg.eval_every
        if self.record.count >= self.next_ckpt:
            save()
            self.next_ckpt += self.cfg.checkpoint_every

    def periodic_evaluation(self, policy) -> dict:
        """Deterministic evaluation on the common evaluation episodes, logged as scalars and two figures."""
        cfg, step = self.cfg, self.record.count
        res = evaluate(self.eval_env, policy, cfg.eval_episodes, seed=EVAL_SEED)
        tt = res.trip_time_stats()
        self.logger.log_scalar("eval/success_rate", res.success_rate, step=step)
        self.logger.log_scalar("eval/wall_seconds", self.wall_seconds, step=step)  # success against wall clock
        if cfg.stop_at_success and res.success_rate >= cfg.stop_at_success and self.stop_reason is None:
            self.stop_reason = (f"success: {res.success_rate:.1%} at the evaluation of episode {step:,} "
                                f"(--stop-at-success {cfg.stop_at_success:g})")
        self.logger.log_scalar("eval/trip_time_mean", tt["mean"] if res.success.any() else 0.0, step=step)
        for k, v in res.failure_breakdown().items():
            self.logger.log_scalar(f"eval/outcome_{k}", v, step=step)
        self.logger.log_figure("eval/trajectories", plot_evaluation(res, self.eval_env.flow, self.task), step=step)
        # the run's own flow and task (not the packaged wake's): an ablation's wake, a larger area, the gyre
        heading = plot_heading_field(policy, cfg.sensors, target=tuple(self.task.target_center),
                                     env_kwargs={"flow": self.eval_env.flow, "config": self.task})
        self.logger.log_figure("eval/heading_field", heading, step=step)
        return res.summary()

    # -- save and finish ------------------------------------------------------------------------------------
    def save(self, payload: dict, learner_state: dict, rng: dict, **extra) -> None:
        """Write the checkpoint: the policy payload (`Learner.policy_payload`: weights + what rebuilds them), the
        learner's state, the episode record, the RNG state, the resume count and the config."""
        cfg = self.cfg
        bad = [name for name, t in payload["net"].items() if t.is_floating_point() and not bool(t.isfinite().all())]
        if bad:  # never overwrite the last good checkpoint with a diverged network
            steps = learner_state.get("steps_done", "?")
            raise self.stopped(f"non-finite weights ({', '.join(bad)}) after {steps} gradient steps, not saved")
        try:
            save_checkpoint(self.ckpt_path, {
                "policy": payload, "learner": learner_state, "record": self.record.state_dict(), "rng": rng,
                "resumes": self.resumes, "config": cfg.record(), "wall_seconds": self.wall_seconds,
                "stop_reason": self.stop_reason,
                **extra,
            }, kind="training")
        except OSError as err:
            what = (f"the previous checkpoint ({self.saved_episodes:,} episodes) is intact"
                    if self.saved_episodes is not None else "no checkpoint was written before")
            raise CheckpointWriteError(f"{cfg.run_name} stopped: writing {self.ckpt_path} failed ({err}); {what}: "
                                       "free disk space or fix the permissions, then rerun with --resume") from err
        self.saved_episodes = self.record.count

    def finish(self, save, payload: dict, policy, frames: int, gradient_steps: int, frames0: int, steps0: int,
               **extra) -> dict:
        """What every run ends with: its last checkpoint (``save()``), ``policy.pt`` (``payload``), the
        deterministic evaluation of ``policy`` on the common evaluation episodes, ``training_curve.png``,
        ``trajectories.png``, the ``final/success_rate`` scalar and ``summary.json``; returns the summary
        (``extra``: entries added to it).  The session's wall time runs from ``t0`` (set by ``open``, or by the
        caller when its loop starts) to this call."""
        import matplotlib.pyplot as plt

        cfg, task = self.cfg, self.task
        wall = time.perf_counter() - self.t0
        save()
        write_policy(self.dir / "policy.pt", payload)
        env = NavigationEnv(evaluation_swimmers(cfg.final_eval_episodes), sensors=cfg.sensors, device=cfg.device,
                            config=task)
        res = evaluate(env, policy, cfg.final_eval_episodes, seed=EVAL_SEED)
        returns = self.record.column("returns")
        for fig, name in ((plot_training_curve(returns, self.record.moving_average(returns),
                                               title=f"{cfg.sensors} swimmer ({cfg.algorithm}), seed {cfg.seed}"),
                           "training_curve.png"),
                          (plot_evaluation(res, env.flow, task), "trajectories.png")):
            fig.savefig(self.dir / name, dpi=110)
            plt.close(fig)
        self.logger.log_scalar("final/success_rate", res.success_rate, step=self.record.count)
        summary = {
            "run": cfg.run_name, "algorithm": cfg.algorithm, "sensors": cfg.sensors, "task": task_record(task),
            "seed": cfg.seed,
            "episodes": self.record.count, "frames": frames, "gradient_steps": gradient_steps,
            "wall_seconds_this_session": wall, "wall_seconds": self.wall_before + wall, "stopped_by": self.stopped_by,
            # the rates are this session's (a resumed run's last sitting); wall_seconds is the whole run's
            "frames_per_second": (frames - frames0) / wall,
            "gradient_steps_per_second": (gradient_steps - steps0) / wall, "resumes": self.resumes,
            "backend": cfg.backend, **extra, "evaluation": res.summary(),
            "provenance": self.provenance,  # the session that finished the run (a resumed run's last)
        }
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))
        self.logger.experiment.flush()
        return summary


def check_resumed_task(state: dict, cfg: RunConfig, path: Path) -> None:
    """A run resumes with the learner and on the task it started with (checkpoints from before task presets were
    on the letter's, from before other learners V-RACER's)."""
    algorithm = state.get("config", {}).get("algorithm", "vracer")
    if algorithm != cfg.algorithm:
        raise ResumeMismatch(f"{path} was trained by {algorithm}, not {cfg.algorithm}: resume it with the {algorithm} "
                         f"recipe (or start a new run with --name)")
    was = state.get("config", {}).get("task", "letter")
    if was != cfg.task:
        raise ResumeMismatch(f"{path} was trained on the {was!r} task; resume it with --task {was} (or start a new run "
                         f"with --name for the {cfg.task!r} task)")


def summary_text(summary: dict, run_dir: Path) -> str:
    """The few lines a person reads when a run ends: the evaluation, the failures, and what the run cost."""
    ev = summary["evaluation"]
    outcomes = ", ".join(f"{k} {v:.1%}" for k, v in ev["outcomes"].items() if k != "success")
    tt = ev["trip_time_success"]
    trip = f"T_f median {tt['median']:.1f}, mean {tt['mean']:.1f} D/U∞" if ev["success_rate"] > 0 else "no successes"
    return (f"\n{summary['run']} ({summary['task']['name']} task): {summary['episodes']} episodes, "
            f"{summary['frames']:,} transitions, "
            f"{summary['gradient_steps']:,} gradient steps in {summary['wall_seconds_this_session'] / 60:.1f} min "
            f"({summary['frames_per_second']:.0f} transitions/s, {summary['gradient_steps_per_second']:.0f} steps/s)\n"
            f"deterministic evaluation, {ev['episodes']} episodes: success {ev['success_rate']:.1%} ({trip}); "
            f"{outcomes}\n"
            + (f"stopped before its episode budget by {summary['stopped_by']}\n"
               if summary.get("stopped_by", "episodes") != "episodes" else "")
            + f"wrote {run_dir}/ (checkpoint.pt, policy.pt, summary.json, training_curve.png, trajectories.png)")
