"""Everything a run is built from, built from its `VRACERConfig`: env, collector, network, memory, loss, learner.

One place for the construction, so a single run (`navrl.experiment.single_run`), a stack of runs
(`navrl.experiment.stacked_runs`), the benchmarks and the tests build exactly the same objects.
"""

from __future__ import annotations

import os
from functools import partial

import torch
from torchrl.envs import RewardSum, TransformedEnv

from envs.navigation import NavigationConfig, NavigationEnv
from envs.navigation.sensors import observation_dim
from navrl.vracer.episode_storage import EpisodeStorage
from navrl.vracer.learner import VRACERTrainer
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import ActorCritic, ObservationNormalizer, make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer

from .config import RunConfig, VRACERConfig, task_of
from .learner import VRACERLearner
from .monitor import finished_episodes  # re-exported (its old home); the run layer reads it from monitor

__all__ = ["check_backend", "finished_episodes", "make_buffer", "make_collector", "make_env", "make_learner",
           "make_network", "make_vracer_learner", "observation_dim"]


def make_network(cfg: VRACERConfig, device: str | None = None) -> ActorCritic:
    """The run's actor-critic, initialised from ``cfg.seed`` (the global torch RNG is seeded here, so the same
    config gives the same weights wherever the run is built: alone, in a stack, in a benchmark)."""
    torch.manual_seed(cfg.seed)
    ac = make_actor_critic(observation_dim(cfg.sensors), 1, **cfg.net_kwargs())
    ac.net.to(cfg.device if device is None else device)
    return ac


def make_buffer(cfg: VRACERConfig, task: NavigationConfig, value_network, obs_normalizer: ObservationNormalizer,
                compile: bool | None = None, storage_cls=EpisodeStorage) -> ReFERReplayBuffer:
    """The run's ReF-ER memory: N = memory_size steps, B, gamma, ReF-ER's C, A (0 for c_max with ``anneal_clip``
    off), D, the initial beta and its rate (``beta_rate``, 0: eta = lr), the standardisation of rewards and states,
    the time-limit rule, episodes of at most the task's ``max_steps``; sampling seeded by ``cfg.seed``.
    ``storage_cls``: e.g. a region of a stacked runs' arena (`navrl.vracer.arena`)."""
    return ReFERReplayBuffer(
        capacity=cfg.memory_size, batch_size=cfg.batch_size, max_episode_steps=task.max_steps, gamma=cfg.gamma,
        clip=cfg.clip, anneal=cfg.anneal if cfg.anneal_clip else 0.0, tolerance=cfg.far_tolerance,
        eta=cfg.beta_rate or cfg.lr, beta=cfg.initial_beta, value_network=value_network,
        obs_normalizer=obs_normalizer, standardisation=cfg.standardisation, lr=cfg.lr, lr_anneal=cfg.anneal,
        bootstrap_timeouts=cfg.timeouts == "bootstrap", seed=cfg.seed,
        compile=cfg.compile if compile is None else compile, storage_cls=storage_cls,
    )


def make_learner(cfg: VRACERConfig, task: NavigationConfig) -> tuple[ActorCritic, VRACERTrainer]:
    """A single run's network and learner: memory, loss, fused Adam (~30 % faster on CPU), F, N_min and A; with
    ``cfg.compile`` on the CPU, each step is one compiled graph (`navrl.vracer.fused_step`)."""
    ac = make_network(cfg)
    buffer = make_buffer(cfg, task, ac.value, ac.net.normalizer)
    loss = VRACERLoss(ac.module, kl_direction=cfg.kl_direction, penalty=cfg.penalty, compile=cfg.compile)
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=cfg.lr, fused=True)
    trainer = VRACERTrainer(buffer, loss, optimizer, frames_per_gradient_step=cfg.frames_per_gradient_step,
                            warmup_frames=cfg.warmup_frames, lr_anneal=cfg.anneal, on_nonfinite=cfg.on_nonfinite,
                            fused=cfg.compile and torch.device(cfg.device).type == "cpu")
    return ac, trainer


def make_vracer_learner(cfg: VRACERConfig, task: NavigationConfig) -> VRACERLearner:
    """`make_learner` as the run layer's `navrl.experiment.learner.Learner`."""
    ac, trainer = make_learner(cfg, task)
    return VRACERLearner(ac, trainer, cfg.net_kwargs(), cfg.sensors, task, cfg.sensor_noise)


def make_env(sensors: str, num_swimmers: int, seed: int, device: str = "cpu",
             task: str | NavigationConfig = "letter", sensor_noise: float = 0.0) -> TransformedEnv:
    """The training env: a swimmer batch of the task (a preset's name or its numbers) plus TorchRL's RewardSum for
    the per-episode return; `sensor_noise` is σ relative to each flow channel's scale (0: exact sensors)."""
    kw = {"config": task} if isinstance(task, NavigationConfig) else {"task": task}
    if sensor_noise:
        kw["relative_noise"] = sensor_noise
    env = NavigationEnv(num_swimmers, sensors=sensors, device=device, seed=seed, **kw)
    return TransformedEnv(env, RewardSum())


def check_backend(cfg: RunConfig) -> None:
    """Reject a backend this install or config cannot run, before a run directory is written."""
    if cfg.backend not in ("local", "ray"):
        raise ValueError(f"unknown backend {cfg.backend!r}: choose local or ray")
    if cfg.backend == "ray":
        from navrl.backends.ray_runtime import require_ray

        require_ray()
        if cfg.workers < 1:
            raise ValueError("--backend ray runs the collectors as Ray workers: it needs --workers >= 1")


def make_collector(cfg: RunConfig, policy, seed: int):
    """In-process `Collector` for workers = 0; else the local multi-process collector with atomic weight sync,
    restarted when a worker dies (`navrl.backends.local_collectors.LocalCollectorGroup`); with `backend="ray"`,
    TorchRL's Ray collector workers (`navrl.backends.ray_collectors.RayCollectorGroup`).  Both restart up to
    `cfg.max_restarts` times."""
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    from navrl.backends.local_collectors import RESTART_SEED_STRIDE, LocalCollectorGroup, worker_env

    env_kw = {"task": task_of(cfg), "sensor_noise": cfg.sensor_noise}
    if cfg.backend == "ray":
        from navrl.backends.ray_collectors import RayCollectorGroup

        env_fn = partial(make_env, cfg.sensors, cfg.envs_per_worker, **env_kw)
        return RayCollectorGroup(env_fn, policy,
                                 num_workers=cfg.workers, frames_per_batch=cfg.frames_per_batch, seed=seed,
                                 sync=cfg.sync_collector, address=cfg.ray_address or None,
                                 max_restarts=cfg.max_restarts, connect_timeout=cfg.ray_connect_timeout,
                                 name=f"navrl/{cfg.run_name}")
    kwargs = dict(frames_per_batch=cfg.frames_per_batch, total_frames=-1, auto_register_policy_transforms=False)
    if cfg.workers == 0:
        return Collector(partial(make_env, cfg.sensors, cfg.envs_per_worker, seed, **env_kw), policy, **kwargs)
    cls = MultiSyncCollector if cfg.sync_collector else MultiAsyncCollector
    trainer_pid = os.getpid()

    def build(generation: int):
        base = seed + RESTART_SEED_STRIDE * generation
        env_fns = [partial(worker_env, make_env, trainer_pid, cfg.sensors, cfg.envs_per_worker, base + 1000 * (w + 1),
                           **env_kw) for w in range(cfg.workers)]
        # num_threads: this process keeps the threads the loop gave it (``--threads``); left out, TorchRL sets it to
        # its threads minus the workers, one on two cores.  Each worker process keeps one thread.
        # sync (the scheme's default): the trainer waits until the worker has applied new weights before it asks
        # for the next batch, so the next batch starts with them. Without the wait (sync=False: about half of the
        # weight sync's 0.67 s in a 37 s window, docs/benchmarks.md) the worker's thread applying them races its
        # first policy call, and an idle machine's runs no longer repeat each other (docs/training.md).
        return cls(env_fns, policy, weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
                   num_threads=torch.get_num_threads(), num_sub_threads=1, **kwargs)

    return LocalCollectorGroup(build, max_restarts=cfg.max_restarts, name=cfg.run_name)
