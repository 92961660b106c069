"""Train one navigation swimmer with V-RACER + ReF-ER: the story of every `recipes/train_*.py`.

Read `train` top to bottom like a TorchRL sota-implementation: environment, policy, collector, replay memory,
loss, optimiser, logger, then one visible loop.  What it is built from lives in `navrl.experiment.factories`, its
directory, logger, schedule and outputs in `navrl.experiment.run`; nothing imports this module but the recipes
(and the Ray backend, which runs `train` as a task).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import time
from dataclasses import asdict
from pathlib import Path

import torch
from tqdm import tqdm

from envs.navigation import CylinderNavigationEnv, task_preset, task_record
from navrl.vracer.learner import VRACERTrainer
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer

from .checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .config import SwimmerConfig
from .export import export_policy, policy_payload
from .factories import check_backend, finished_episodes, make_collector
from .monitor import EpisodeRecord, ResumableTensorboardLogger
from .run import check_resumed_task, final_evaluation, log_diagnostics, log_periodic_evaluation, summary_text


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


