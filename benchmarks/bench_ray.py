"""Collection throughput of the local and the Ray backend at 1 and 2 workers, the driver's cost per weight sync,
and the learner's gradient-step rate it has to be compared with.

    python benchmarks/bench_ray.py [--seconds 8] [--workers 1 2] [--sensors velocity] [--compile]

Why these numbers: with V-RACER the learner consumes F transitions per gradient step, so a run is learner-bound
as soon as its collectors deliver more than F x (gradient steps/s); docs/benchmarks.md (Ray) reasons from
exactly these three measurements.

Each collection row is the recipe's own collector (`navrl.experiment.factories.make_collector`, the default
`VRACERConfig`: 64 swimmers per worker, 256 transitions per batch) with the recipe's weight push after every
batch, but no learner: transitions/s counts what reaches the driver over `--seconds` after a warm-up of a few batches
(start-up of processes, actors and Ray itself excluded).  "sync ms" is the driver-side wall time of one
`update_policy_weights_()` call (mean over the window).  The learner row times `VRACERTrainer.step` (B = 256)
on a memory filled with collected episodes, eager unless `--compile`.  One local Ray instance, started after the
local rows, serves every Ray row.  The machine's load average is printed: on a shared machine the numbers move.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import statistics
import time

import torch

from envs.navigation import NavigationEnv
from navrl.backends.ray_runtime import ray_runtime, require_ray
from navrl.experiment.config import VRACERConfig, task_of
from navrl.experiment.factories import make_collector, make_learner
from navrl.vracer.networks import make_actor_critic

WARMUP_BATCHES = 4


def collection_rate(cfg: VRACERConfig, seconds: float) -> tuple[float, float, int]:
    """(transitions/s at the driver, mean ms per weight push, batches) for one backend and worker count."""
    torch.manual_seed(0)
    ac = make_actor_critic(NavigationEnv(1, sensors=cfg.sensors).swimmers.obs_dim, 1, **cfg.net_kwargs())
    collector = make_collector(cfg, ac.policy, seed=0)
    frames, syncs, batches, t0 = 0, [], 0, None
    try:
        for i, data in enumerate(collector):
            if i == WARMUP_BATCHES:
                t0 = time.perf_counter()
            elif i > WARMUP_BATCHES:
                frames += data.numel()
                batches += 1
            with torch.no_grad():  # a stand-in for the learner's update, so the pushed weights really change
                for p in ac.net.parameters():
                    p.add_(1e-6)
            t = time.perf_counter()
            collector.update_policy_weights_()
            if i >= WARMUP_BATCHES:
                syncs.append(time.perf_counter() - t)
            if t0 is not None and time.perf_counter() - t0 >= seconds:
                break
        wall = time.perf_counter() - t0
    finally:
        collector.shutdown()
    return frames / wall, 1e3 * statistics.fmean(syncs), batches


def learner_rate(cfg: VRACERConfig, seconds: float) -> float:
    """Gradient steps/s of the recipe's V-RACER step on a memory holding collected episodes."""
    ac, trainer = make_learner(dataclasses.replace(cfg, seed=0, warmup_frames=4096), task_of(cfg))
    buffer = trainer.buffer
    collector = make_collector(dataclasses.replace(cfg, backend="local", workers=0), ac.policy, seed=0)
    try:
        for data in collector:
            trainer.observe(data)
            if len(buffer) >= 4096:
                break
    finally:
        collector.shutdown()
    for _ in range(20):  # warm-up (and compilation with --compile)
        trainer.step()
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        trainer.step()
        steps += 1
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=8.0, help="measurement window per row")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--sensors", default="velocity")
    p.add_argument("--compile", action="store_true", help="time the compiled learner step (adds compile time)")
    args = p.parse_args()
    require_ray()
    torch.set_num_threads(1)
    mp.set_start_method("fork", force=True)  # as the recipe does for its local workers
    base = VRACERConfig(sensors=args.sensors, compile=args.compile, progress=False)
    print(f"load average (1, 5, 15 min) at the start: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{args.sensors} swimmers, {base.envs_per_worker} per worker, {base.frames_per_batch} transitions per "
          f"batch, {args.seconds:g} s per row; torch {torch.__version__}, ray {require_ray().__version__}")
    # the learner first: after Ray's shutdown its daemons take a while to exit, and would share the cores
    steps, f = learner_rate(base, args.seconds), base.frames_per_gradient_step
    print(f"learner ({'compiled' if args.compile else 'eager'}, B={base.batch_size}): {steps:.0f} gradient steps/s "
          f"= {steps * f:.0f} transitions/s consumed at F={f:g}")
    print(f"{'backend':>8s} {'workers':>7s} {'transitions/s':>14s} {'per worker':>11s} {'sync ms':>8s} "
          f"{'batches':>8s}")

    def row(backend: str, w: int) -> None:
        cfg = dataclasses.replace(base, backend=backend, workers=w, name=f"bench_{backend}_w{w}")
        rate, sync_ms, batches = collection_rate(cfg, args.seconds)
        print(f"{backend:>8s} {w:7d} {rate:14.0f} {rate / w:11.0f} {sync_ms:8.2f} {batches:8d}", flush=True)

    for w in args.workers:
        row("local", w)
    with ray_runtime(num_cpus=max(args.workers)):  # started after the local rows: its daemons idle meanwhile
        for w in args.workers:
            row("ray", w)
    print(f"load average (1, 5, 15 min) at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
