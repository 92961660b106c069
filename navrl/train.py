"""Train a navigation swimmer with V-RACER + ReF-ER: the story of every `recipes/train_*.py`.

Read `train` top to bottom like a TorchRL sota-implementation: environment, policy, collector, replay memory,
loss, optimiser, logger, then one visible loop. `SwimmerConfig` holds every hyper-parameter (the letter's
V-RACER values are one flag away, `--paper`); `parse_args` turns it into a command line where each field is a flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import RewardSum, TransformedEnv
from tqdm import tqdm

from envs.navigation import TASKS, CylinderNavigationEnv, NavigationConfig, task_preset, task_record

from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .evaluation import evaluate
from .export import export_policy, policy_payload
from .figures import plot_evaluation, plot_heading_field, plot_training_curve
from .loss import VRACERLoss
from .monitor import EpisodeRecord, ResumableTensorboardLogger
from .networks import make_actor_critic
from .replay import ReFERReplayBuffer
from .training import VRACERTrainer

EVAL_SEED = 20_210_412  # distinct from every training seed; the same as recipes/evaluate.py


@dataclass
class SwimmerConfig:
    """Every hyper-parameter of one training run.

    Defaults: the letter's task and network, with four V-RACER values tuned so that a velocity swimmer trains in
    about half an hour on two CPU cores (lr, N, N_min and F; see the README, "Training").  `--paper` restores
    the letter's values (`PAPER`) for all four.
    """

    # what is trained
    sensors: str = field(default="velocity", metadata={"help": "sensor set (see README, sensor table)"})
    task: str = field(default="letter", metadata={"help": "task preset: letter (success within D/12) or published "
                                                          "(the Nature Communications version: D/6)",
                                                  "choices": tuple(TASKS)})
    episodes: int = field(default=20_000, metadata={"help": "training episodes"})
    seed: int = field(default=0, metadata={"help": "seed of the network, the memory's sampling and the envs"})
    # collection
    workers: int = field(default=1, metadata={"help": "collector processes; 0 collects in the training process"})
    envs_per_worker: int = field(default=64, metadata={"help": "swimmers simulated at once in each collector"})
    frames_per_batch: int = field(default=256, metadata={"help": "transitions per collected batch (all workers)"})
    sync_collector: bool = field(default=False, metadata={"help": "MultiSyncCollector instead of MultiAsync"})
    backend: str = field(default="local", metadata={"help": "collectors as local processes, or as Ray workers "
                                                            "(needs the extra: pip install -e .[ray])",
                                                    "choices": ("local", "ray")})
    ray_address: str = field(default="", metadata={"help": "Ray cluster to join (auto, <head-ip>:6379); empty: a "
                                                           "local Ray instance starts and stops with the run"})
    ray_max_restarts: int = field(default=3, metadata={"help": "times the Ray collectors are rebuilt after a worker "
                                                               "dies; 0 stops the run at the first death"})
    # V-RACER / ReF-ER (algorithm.md)
    batch_size: int = field(default=256, metadata={"help": "B, minibatch of distinct replayed steps"})
    frames_per_gradient_step: float = field(default=2.0, metadata={"help": "F, observed transitions per step "
                                                                              "(letter: 1, see --paper)"})
    memory_size: int = field(default=2**16, metadata={"help": "N, replay memory capacity in steps (letter: 2^18)"})
    warmup_frames: int = field(default=2**13, metadata={"help": "N_min, memory size before the first step "
                                                                 "(letter: 2^15)"})
    lr: float = field(default=5e-4, metadata={"help": "Adam learning rate, annealed as lr / (1 + A k) "
                                                      "(letter: 1e-4)"})
    gamma: float = field(default=0.995, metadata={"help": "discount"})
    c_max: float = field(default=4.0, metadata={"help": "C of c_max(k) = 1 + C / (1 + A k)"})
    far_tolerance: float = field(default=0.1, metadata={"help": "D, target far-policy fraction"})
    anneal: float = field(default=5e-7, metadata={"help": "A, annealing of c_max and lr"})
    kl_direction: str = field(default="behavior_current", metadata={"help": "behavior_current (paper) or "
                                                                           "current_behavior (smarties)"})
    hidden: tuple[int, ...] = field(default=(128, 128), metadata={"help": "hidden layer widths"})
    activation: str = field(default="softsign", metadata={"help": "softsign (paper era) or tanh"})
    init_std: float = field(default=math.sqrt(0.2), metadata={"help": "initial policy std"})
    compile: bool = field(default=True, metadata={"help": "torch.compile the loss and memory kernels (faster steps)"})
    # evaluation, logging, checkpoints
    eval_every: int = field(default=2000, metadata={"help": "episodes between deterministic evaluations"})
    eval_episodes: int = field(default=500, metadata={"help": "episodes per periodic evaluation"})
    final_eval_episodes: int = field(default=2500, metadata={"help": "episodes of the final evaluation"})
    checkpoint_every: int = field(default=1000, metadata={"help": "episodes between checkpoints"})
    out_dir: str = field(default="runs", metadata={"help": "where runs are written"})
    name: str = field(default="", metadata={"help": "run name (default: <sensors>_seed<seed>)"})
    resume: bool = field(default=False, metadata={"help": "continue the run in <out_dir>/<name> from its checkpoint"})
    device: str = field(default="cpu", metadata={"help": "learner device (cpu or cuda)"})
    threads: int = field(default=1, metadata={"help": "torch threads of the learner (the small MLP is overhead-"
                                                     "bound; more threads next to busy collectors thrash)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    @property
    def run_name(self) -> str:
        return self.name or f"{self.sensors}_seed{self.seed}"

    def net_kwargs(self) -> dict:
        return {"hidden": tuple(self.hidden), "activation": self.activation, "init_scale": self.init_std}


#: the letter's (paper-era smarties) V-RACER values, one flag away from the defaults: `--paper`
PAPER = {"lr": 1e-4, "memory_size": 2**18, "frames_per_gradient_step": 1.0, "batch_size": 256,
         "warmup_frames": 2**15}


def parse_args(defaults: SwimmerConfig, argv: list[str] | None = None, description: str | None = None) -> SwimmerConfig:
    """A command line with one flag per `SwimmerConfig` field, defaulting to `defaults`.

    `--paper` switches the algorithm's hyper-parameters to the letter's values (`PAPER`); flags given explicitly
    still win.
    """
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--paper", action="store_true",
                   help="use the letter's V-RACER values: " + ", ".join(f"{k}={v:g}" for k, v in PAPER.items()))
    for f in dataclasses.fields(SwimmerConfig):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=value, help=f.metadata["help"])
        elif isinstance(value, tuple):
            p.add_argument(flag, type=int, nargs="+", default=list(value), help=f.metadata["help"])
        else:
            p.add_argument(flag, type=type(value), default=value, help=f.metadata["help"],
                           choices=f.metadata.get("choices"))
    args = p.parse_args(argv)
    if args.paper:
        p.set_defaults(**PAPER)
        args = p.parse_args(argv)
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(args).items() if k != "paper"}
    return dataclasses.replace(defaults, **values)


# ---------------------------------------------------------------------------------------------------- factories
def make_env(sensors: str, num_swimmers: int, seed: int, device: str = "cpu", task: str = "letter") -> TransformedEnv:
    """The training env: a swimmer batch of the named task plus TorchRL's RewardSum for the per-episode return."""
    env = CylinderNavigationEnv(num_swimmers, sensors=sensors, device=device, seed=seed, task=task)
    return TransformedEnv(env, RewardSum())


def check_backend(cfg: SwimmerConfig) -> None:
    """Reject a backend this install or config cannot run, before a run directory is written."""
    if cfg.backend not in ("local", "ray"):
        raise ValueError(f"unknown backend {cfg.backend!r}: choose local or ray")
    if cfg.backend == "ray":
        from .distributed import require_ray

        require_ray()
        if cfg.workers < 1:
            raise ValueError("--backend ray runs the collectors as Ray workers: it needs --workers >= 1")


def make_collector(cfg: SwimmerConfig, policy, seed: int):
    """In-process `Collector` for workers = 0, else a multi-process collector with atomic weight sync; with
    `backend="ray"`, TorchRL's Ray collector workers (see `navrl.distributed.RayCollectorGroup`)."""
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    if cfg.backend == "ray":
        from .distributed import RayCollectorGroup

        return RayCollectorGroup(partial(make_env, cfg.sensors, cfg.envs_per_worker, task=cfg.task), policy,
                                 num_workers=cfg.workers, frames_per_batch=cfg.frames_per_batch, seed=seed,
                                 sync=cfg.sync_collector, address=cfg.ray_address or None,
                                 max_restarts=cfg.ray_max_restarts, name=f"navrl/{cfg.run_name}")
    kwargs = dict(frames_per_batch=cfg.frames_per_batch, total_frames=-1, auto_register_policy_transforms=False)
    if cfg.workers == 0:
        return Collector(partial(make_env, cfg.sensors, cfg.envs_per_worker, seed, task=cfg.task), policy, **kwargs)
    env_fns = [partial(make_env, cfg.sensors, cfg.envs_per_worker, seed + 1000 * (w + 1), task=cfg.task)
               for w in range(cfg.workers)]
    cls = MultiSyncCollector if cfg.sync_collector else MultiAsyncCollector
    return cls(env_fns, policy, weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)}, **kwargs)


def finished_episodes(data: TensorDictBase) -> dict[str, torch.Tensor]:
    """Return, success, outcome and trip time of the episodes that ended in a collected batch."""
    done = data.get(("next", "done")).reshape(-1)
    nxt = data.get("next")
    pick = lambda key: nxt.get(key).reshape(-1)[done]  # noqa: E731
    return {"returns": pick("episode_reward"), "success": pick("success"), "failure": pick("failure"),
            "trip_time": pick("trip_time")}


# ---------------------------------------------------------------------------------------------------- training
def train(cfg: SwimmerConfig) -> dict:
    """Train one swimmer; returns the final evaluation summary (also written to <run>/summary.json)."""
    check_backend(cfg)
    run_dir = Path(cfg.out_dir) / cfg.run_name
    ckpt_path = run_dir / "checkpoint.pt"
    if run_dir.exists() and any(run_dir.iterdir()) and not cfg.resume:
        raise FileExistsError(f"{run_dir} holds a run; pass --resume to continue it or --name to start another")
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    if cfg.workers > 0 and cfg.backend == "local":
        mp.set_start_method("fork", force=True)  # 0.1 s worker start instead of spawn's ~4 s
    torch.set_num_threads(cfg.threads)
    task = task_preset(cfg.task)

    # 1. policy and value: one network, two TensorDict views
    probe = CylinderNavigationEnv(1, sensors=cfg.sensors)
    ac = make_actor_critic(probe.swimmers.obs_dim, 1, **cfg.net_kwargs())
    ac.net.to(cfg.device)

    # 2. replay memory, 3. loss, 4. optimiser
    buffer = ReFERReplayBuffer(
        capacity=cfg.memory_size, batch_size=cfg.batch_size, max_episode_steps=task.max_steps, gamma=cfg.gamma,
        clip=cfg.c_max, anneal=cfg.anneal, tolerance=cfg.far_tolerance, eta=cfg.lr, value_network=ac.value,
        obs_normalizer=ac.net.normalizer, seed=cfg.seed, compile=cfg.compile,
    )
    loss = VRACERLoss(ac.net, kl_direction=cfg.kl_direction, compile=cfg.compile)
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=cfg.lr, fused=True)  # fused: ~30 % faster on CPU
    trainer = VRACERTrainer(None, buffer, loss, optimizer, frames_per_gradient_step=cfg.frames_per_gradient_step,
                            warmup_frames=cfg.warmup_frames, lr_anneal=cfg.anneal, logger=None, log_interval=0)
    record = EpisodeRecord(window=201)

    # resume: everything but the envs' episodes in flight, which restart
    resumes = 0
    if cfg.resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, kind="training")
        check_resumed_task(state, cfg, ckpt_path)
        ac.net.load_state_dict(state["policy"]["net"])
        trainer.load_state_dict(state["trainer"])
        record.load_state_dict(state["record"])
        set_rng_state(state["rng"])
        resumes = int(state["resumes"]) + 1
    start_episodes = record.count

    # 5. logger (a resumed run drops what was logged after its checkpoint)
    logger = ResumableTensorboardLogger(cfg.run_name, log_dir=cfg.out_dir + "/tensorboard",
                                        purge_step=start_episodes + 1 if resumes else None)
    if not resumes:
        (run_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))

    # 6. collector (the envs' seed changes with each resume so a resumed run does not replay old episodes)
    collector = make_collector(cfg, ac.policy, seed=cfg.seed + 7919 * resumes)
    eval_env = CylinderNavigationEnv(cfg.eval_episodes, sensors=cfg.sensors, device=cfg.device, config=task)

    def save(path: Path) -> None:
        save_checkpoint(path, {
            "policy": policy_payload(ac.net, cfg.net_kwargs(), cfg.sensors, task), "trainer": trainer.state_dict(),
            "record": record.state_dict(), "rng": rng_state(), "resumes": resumes, "config": asdict(cfg),
        }, kind="training")

    def periodic_evaluation(step: int) -> dict:
        return log_periodic_evaluation(logger, eval_env, ac.policy, cfg.sensors, cfg.eval_episodes, task, step)

    # 7. the loop
    t0, frames0, steps0 = time.perf_counter(), trainer.frames, trainer.steps_done
    last_log = -math.inf  # the first batch with a gradient step logs at once, then every 5 s
    next_eval = (start_episodes // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (start_episodes // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    bar = tqdm(total=cfg.episodes, initial=start_episodes, unit="ep", disable=not cfg.progress, desc=cfg.run_name)
    out = None
    try:
        for data in collector:
            logged_until = record.count
            bar.update(record.add(**finished_episodes(data)))
            for _ in range(trainer.observe(data)):
                out = trainer.step()
            collector.update_policy_weights_()
            record.log(logger, since=logged_until)
            now = time.perf_counter()
            if out is not None and now - last_log > 5.0:
                log_diagnostics(logger, trainer, out, record.count,
                                frames_per_s=(trainer.frames - frames0) / (now - t0),
                                steps_per_s=(trainer.steps_done - steps0) / (now - t0))
                bar.set_postfix(success=f"{record.recent_success_rate():.1%}", steps=trainer.steps_done,
                                beta=f"{buffer.beta:.3f}")
                last_log = now
            if record.count >= next_eval:
                periodic_evaluation(record.count)
                next_eval += cfg.eval_every
            if record.count >= next_ckpt:
                save(ckpt_path)
                next_ckpt += cfg.checkpoint_every
            if record.count >= cfg.episodes:
                break
    finally:
        bar.close()
        collector.shutdown()
    wall = time.perf_counter() - t0
    save(ckpt_path)
    export_policy(run_dir / "policy.pt", ac.net, cfg.net_kwargs(), cfg.sensors, task)

    # 8. final deterministic evaluation and figures
    res = final_evaluation(cfg, run_dir, ac.policy, record, logger, task)
    summary = {
        "run": cfg.run_name, "sensors": cfg.sensors, "task": task_record(task), "seed": cfg.seed,
        "episodes": record.count,
        "frames": trainer.frames, "gradient_steps": trainer.steps_done, "wall_seconds_this_session": wall,
        "frames_per_second": (trainer.frames - frames0) / wall, "gradient_steps_per_second":
        (trainer.steps_done - steps0) / wall, "resumes": resumes, "backend": cfg.backend,
        "collector_restarts": getattr(collector, "restarts", 0), "evaluation": res.summary(),
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    logger.experiment.flush()
    if cfg.progress:
        print(summary_text(summary, run_dir))
    return summary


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
