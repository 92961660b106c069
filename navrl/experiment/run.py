"""One run's life: its directory, config file, logger, episode record, evaluation and checkpoint schedule, and the
outputs it ends with.  A single run, a stack of runs and a Ray task all go through `Run`.
"""

from __future__ import annotations

from pathlib import Path

from tensordict import TensorDictBase

from envs.navigation import CylinderNavigationEnv, NavigationConfig

from .config import EVAL_SEED, SwimmerConfig
from .evaluation import evaluate
from .figures import plot_evaluation, plot_heading_field, plot_training_curve
from .monitor import EpisodeRecord


def check_resumed_task(state: dict, cfg: SwimmerConfig, path: Path) -> None:
    """A run resumes on the task it started on (checkpoints from before task presets were on the letter's)."""
    was = state.get("config", {}).get("task", "letter")
    if was != cfg.task:
        raise ValueError(f"{path} was trained on the {was!r} task; resume it with --task {was} (or start a new run "
                         f"with --name for the {cfg.task!r} task)")


def final_evaluation(cfg: SwimmerConfig, run_dir: Path, policy, record: EpisodeRecord, logger,
                     task: NavigationConfig):
    """What every run ends with (single and stacked, `navrl.multirun`): the deterministic evaluation on the
    common evaluation episodes, `training_curve.png`, `trajectories.png` and the `final/success_rate` scalar."""
    import matplotlib.pyplot as plt

    env = CylinderNavigationEnv(cfg.final_eval_episodes, sensors=cfg.sensors, device=cfg.device, config=task)
    res = evaluate(env, policy, cfg.final_eval_episodes, seed=EVAL_SEED)
    returns = record.column("returns")
    for fig, name in ((plot_training_curve(returns, record.moving_average(returns),
                                           title=f"{cfg.sensors} swimmer, seed {cfg.seed}"), "training_curve.png"),
                      (plot_evaluation(res, env.flow, task), "trajectories.png")):
        fig.savefig(run_dir / name, dpi=110)
        plt.close(fig)
    logger.log_scalar("final/success_rate", res.success_rate, step=record.count)
    return res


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


def log_periodic_evaluation(logger, env: CylinderNavigationEnv, policy, sensors: str, episodes: int,
                            task: NavigationConfig, step: int) -> dict:
    """Deterministic evaluation on the common evaluation episodes, logged as scalars and two figures (shared by
    the single and the stacked runs, `navrl.multirun`)."""
    res = evaluate(env, policy, episodes, seed=EVAL_SEED)
    tt = res.trip_time_stats()
    logger.log_scalar("eval/success_rate", res.success_rate, step=step)
    logger.log_scalar("eval/trip_time_mean", tt["mean"] if res.success.any() else 0.0, step=step)
    for k, v in res.failure_breakdown().items():
        logger.log_scalar(f"eval/outcome_{k}", v, step=step)
    logger.log_figure("eval/trajectories", plot_evaluation(res, env.flow, task), step=step)
    logger.log_figure("eval/heading_field", plot_heading_field(policy, sensors), step=step)
    return res.summary()


def log_diagnostics(logger, trainer: VRACERTrainer, out: TensorDictBase, step: int, frames_per_s: float,
                    steps_per_s: float) -> None:
    """Losses and the ReF-ER state of the last gradient step, and throughput."""
    buffer = trainer.buffer
    scalars = {f"loss/{k}": float(v.detach()) for k, v in out.items() if k.startswith("loss_")}
    for key in ("importance_weight", "far_fraction", "kl", "value_error", "policy_scale"):
        if key in out.keys():
            scalars[f"refer/{key}"] = float(out[key])
    scalars.update({
        "refer/beta": buffer.beta, "refer/c_max": buffer.c_max, "refer/far_fraction_memory": buffer.far_fraction,
        "train/lr": trainer.optimizer.param_groups[0]["lr"], "train/gradient_steps": trainer.steps_done,
        "train/frames": trainer.frames, "speed/env_frames_per_s": frames_per_s,
        "speed/gradient_steps_per_s": steps_per_s,
    })
    for k, v in scalars.items():
        logger.log_scalar(k, v, step=step)
