"""Everything a run is built from, built from its `SwimmerConfig`: env, collector, network, memory, loss, learner.

One place for the construction, so a single run (`navrl.experiment.single_run`), a stack of runs
(`navrl.experiment.stacked_runs`), the benchmarks and the tests build exactly the same objects.
"""

from __future__ import annotations

from functools import partial

import torch
from tensordict import TensorDictBase
from torchrl.envs import RewardSum, TransformedEnv

from envs.navigation import CylinderNavigationEnv

from .config import SwimmerConfig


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
    `backend="ray"`, TorchRL's Ray collector workers (see `navrl.backends.ray.RayCollectorGroup`)."""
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

