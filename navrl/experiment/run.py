"""One run's life on disk, the same for a single run, a run inside a stack and a Ray task: `Run`.

A run owns its directory (``<out_dir>/<name>``: ``config.json``, ``checkpoint.pt``, ``policy.pt``,
``summary.json``, figures), its TensorBoard writer, the record of every finished training episode, and the
schedule of its periodic evaluations and checkpoints.  What trains it (one learner or a stacked one) hands it the
network, the learner's state and the RNG state to save, and the numbers for its summary.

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
from dataclasses import asdict
from pathlib import Path

from tensordict import TensorDictBase

from envs.navigation import CylinderNavigationEnv, NavigationConfig, task_record
from navrl.backends.local_collectors import CLOSE_IN_WORKERS
from navrl.vracer.replay import without_episodes_in_flight

from .checkpoint import load_checkpoint, save_checkpoint
from .config import EVAL_SEED, SwimmerConfig
from .evaluation import evaluate
from .export import export_policy, policy_payload
from .factories import finished_episodes
from .figures import plot_evaluation, plot_heading_field, plot_training_curve
from .monitor import EpisodeRecord, ResumableTensorboardLogger

__all__ = ["RESUME_SEED_STRIDE", "CheckpointWriteError", "Run", "RunDirectoryInUse", "RunStopped", "check_resumed_task",
           "summary_text"]

#: a resumed run's collectors are seeded ``seed + RESUME_SEED_STRIDE * resumes``: it does not replay old episodes
RESUME_SEED_STRIDE = 7919
LOCK_FILE = ".lock"


class RunStopped(RuntimeError):
    """A run stopped for a reason it expects (the message says what happened and how to go on)."""


class RunDirectoryInUse(RunStopped):
    """Another live process trains in this run directory."""


class CheckpointWriteError(RunStopped):
    """A checkpoint could not be written; the previous one is intact."""


class Run:
    """Directory, config file, logger, episode record, evaluation/checkpoint schedule, save / resume / finish.

    Life: ``Run(cfg, task)`` (refuses a directory holding another run unless ``cfg.resume``) → ``resume_state()``
    (the checkpoint to continue from, or None) → ``open()`` → per collected batch ``record_batch(data)``, then
    ``after_batch(...)`` → ``finish(...)``.
    """

    def __init__(self, cfg: SwimmerConfig, task: NavigationConfig):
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
        self.eval_env: CylinderNavigationEnv | None = None
        self.next_eval = self.next_ckpt = 0
        self._logged_until = 0
        self.saved_episodes: int | None = None  # episodes of the last checkpoint written (None: none yet)
        self.t0 = time.perf_counter()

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
        """The checkpoint to continue from (``cfg.resume`` and one exists; its task checked), with the episode
        record restored, the memory's episodes in flight dropped and the resume counted; None for a fresh run.
        The caller restores its learner from it."""
        if not (self.cfg.resume and self.ckpt_path.exists()):
            return None
        state = load_checkpoint(self.ckpt_path, kind="training")
        check_resumed_task(state, self.cfg, self.ckpt_path)
        # the envs restart their episodes in flight: the memory drops their staged steps
        state["trainer"]["buffer"] = without_episodes_in_flight(state["trainer"]["buffer"])
        self.record.load_state_dict(state["record"])
        self.resumes = int(state["resumes"]) + 1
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
            (self.dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
        self.eval_env = CylinderNavigationEnv(cfg.eval_episodes, sensors=cfg.sensors, device=cfg.device,
                                              config=self.task)
        self.next_eval = (start // cfg.eval_every + 1) * cfg.eval_every
        self.next_ckpt = (start // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self.t0 = time.perf_counter()

    # -- per batch ------------------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        """The run reached its episode budget."""
        return self.record.count >= self.cfg.episodes

    def record_batch(self, data: TensorDictBase) -> int:
        """Record the episodes that ended in a collected batch; returns how many."""
        self._logged_until = self.record.count
        return self.record.add(**finished_episodes(data))

    def log_diagnostics(self, scalars: Mapping[str, float]) -> None:
        """Scalars of the last gradient step (``navrl.vracer.learner.step_diagnostics`` and throughput), on the
        episode axis like every scalar of a run."""
        for k, v in scalars.items():
            self.logger.log_scalar(k, v, step=self.record.count)

    def after_batch(self, policy, save) -> None:
        """Log the batch's episodes, then the periodic evaluation and checkpoint when due (``save()``: write the
        checkpoint, e.g. ``lambda: run.save(...)``)."""
        self.record.log(self.logger, since=self._logged_until)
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
        self.logger.log_scalar("eval/trip_time_mean", tt["mean"] if res.success.any() else 0.0, step=step)
        for k, v in res.failure_breakdown().items():
            self.logger.log_scalar(f"eval/outcome_{k}", v, step=step)
        self.logger.log_figure("eval/trajectories", plot_evaluation(res, self.eval_env.flow, self.task), step=step)
        self.logger.log_figure("eval/heading_field", plot_heading_field(policy, cfg.sensors), step=step)
        return res.summary()

    # -- save and finish ------------------------------------------------------------------------------------
    def save(self, net, learner_state: dict, rng: dict, **extra) -> None:
        """Write the checkpoint: the policy (network + what rebuilds it), the learner's state, the episode
        record, the RNG state, the resume count and the config."""
        cfg = self.cfg
        bad = [name for name, t in net.state_dict().items() if t.is_floating_point() and not bool(t.isfinite().all())]
        if bad:  # never overwrite the last good checkpoint with a diverged network
            steps = learner_state.get("steps_done", "?")
            raise self.stopped(f"non-finite weights ({', '.join(bad)}) after {steps} gradient steps, not saved")
        try:
            save_checkpoint(self.ckpt_path, {
                "policy": policy_payload(net, cfg.net_kwargs(), cfg.sensors, self.task, cfg.sensor_noise),
                "trainer": learner_state, "record": self.record.state_dict(), "rng": rng, "resumes": self.resumes,
                "config": asdict(cfg),
                **extra,
            }, kind="training")
        except OSError as err:
            what = (f"the previous checkpoint ({self.saved_episodes:,} episodes) is intact"
                    if self.saved_episodes is not None else "no checkpoint was written before")
            raise CheckpointWriteError(f"{cfg.run_name} stopped: writing {self.ckpt_path} failed ({err}); {what}: "
                                       "free disk space or fix the permissions, then rerun with --resume") from err
        self.saved_episodes = self.record.count

    def finish(self, save, net, policy, frames: int, gradient_steps: int, frames0: int, steps0: int,
               **extra) -> dict:
        """What every run ends with: its last checkpoint (``save()``), ``policy.pt``, the deterministic evaluation
        on the common evaluation episodes, ``training_curve.png``, ``trajectories.png``, the ``final/success_rate``
        scalar and ``summary.json``; returns the summary (``extra``: entries added to it).  The session's wall
        time runs from ``t0`` (set by ``open``, or by the caller when its loop starts) to this call."""
        import matplotlib.pyplot as plt

        cfg, task = self.cfg, self.task
        wall = time.perf_counter() - self.t0
        save()
        export_policy(self.dir / "policy.pt", net, cfg.net_kwargs(), cfg.sensors, task, sensor_noise=cfg.sensor_noise)
        env = CylinderNavigationEnv(cfg.final_eval_episodes, sensors=cfg.sensors, device=cfg.device, config=task)
        res = evaluate(env, policy, cfg.final_eval_episodes, seed=EVAL_SEED)
        returns = self.record.column("returns")
        for fig, name in ((plot_training_curve(returns, self.record.moving_average(returns),
                                               title=f"{cfg.sensors} swimmer, seed {cfg.seed}"), "training_curve.png"),
                          (plot_evaluation(res, env.flow, task), "trajectories.png")):
            fig.savefig(self.dir / name, dpi=110)
            plt.close(fig)
        self.logger.log_scalar("final/success_rate", res.success_rate, step=self.record.count)
        summary = {
            "run": cfg.run_name, "sensors": cfg.sensors, "task": task_record(task), "seed": cfg.seed,
            "episodes": self.record.count, "frames": frames, "gradient_steps": gradient_steps,
            "wall_seconds_this_session": wall, "frames_per_second": (frames - frames0) / wall,
            "gradient_steps_per_second": (gradient_steps - steps0) / wall, "resumes": self.resumes,
            "backend": cfg.backend, **extra, "evaluation": res.summary(),
        }
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2))
        self.logger.experiment.flush()
        return summary


def check_resumed_task(state: dict, cfg: SwimmerConfig, path: Path) -> None:
    """A run resumes on the task it started on (checkpoints from before task presets were on the letter's)."""
    was = state.get("config", {}).get("task", "letter")
    if was != cfg.task:
        raise ValueError(f"{path} was trained on the {was!r} task; resume it with --task {was} (or start a new run "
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
            f"wrote {run_dir}/ (checkpoint.pt, policy.pt, summary.json, training_curve.png, trajectories.png)")
