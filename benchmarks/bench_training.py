"""End-to-end speed of the default training recipe with 0, 1 and 2 collector workers, and where the time goes.

    python benchmarks/bench_training.py [--episodes 1500] [--sensors velocity] [--workers 0 1 2] [--profile]

Each row is a real `navrl.experiment.single_run.train` run of the default `VRACERConfig` (compiled learner, the
recipe's collector) for a short episode budget, periodic evaluation off; transitions/s and gradient steps/s are measured
by the run itself over its whole loop (warm-up, compilation and collection included). `--profile` adds a cProfile
breakdown of the in-process (0-worker) run: learner step parts, collection, logging.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import tempfile

import torch

from navrl.experiment.config import VRACERConfig
from navrl.experiment.single_run import train

GROUPS = {
    "memory: sample + targets": ("replay.py", "sample"),
    "memory: post-step update": ("replay.py", "update_replayed"),
    "memory: store episodes": ("replay.py", "extend"),
    "loss forward": ("loss.py", "forward"),
    "backward": ("_tensor.py", "backward"),
    "Adam": ("adam.py", "step"),
    "collection (env + policy)": ("collectors", "iterator"),
    "TensorBoard logging": ("monitor.py", "log"),
}


def profile_breakdown(stats: pstats.Stats) -> list[tuple[str, float]]:
    total = max(v[3] for v in stats.stats.values())
    rows = []
    for label, (file_part, func) in GROUPS.items():
        cum = max((v[3] for (f, _, name), v in stats.stats.items() if file_part in f and name == func), default=0.0)
        rows.append((label, cum / total))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1500)
    p.add_argument("--sensors", default="velocity")
    p.add_argument("--workers", type=int, nargs="*", default=[0, 1, 2])
    p.add_argument("--profile", action="store_true")
    args = p.parse_args()
    base = VRACERConfig(sensors=args.sensors, episodes=args.episodes, eval_every=10**9, checkpoint_every=10**9,
                         final_eval_episodes=100, progress=False)
    print(f"default recipe, {args.sensors}, {args.episodes} episodes per row, torch {torch.__version__}")
    print(f"{'workers':>7s} {'transitions/s':>14s} {'grad steps/s':>13s} {'wall s':>8s} {'transitions':>12s}")
    for w in args.workers:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = dataclasses.replace(base, workers=w, out_dir=tmp, name=f"bench_w{w}")
            prof = cProfile.Profile() if (args.profile and w == 0) else None
            if prof:
                prof.enable()
            s = train(cfg)
            if prof:
                prof.disable()
        print(f"{w:7d} {s['frames_per_second']:14.0f} {s['gradient_steps_per_second']:13.0f} "
              f"{s['wall_seconds_this_session']:8.1f} {s['frames']:12d}")
        if prof:
            breakdown = profile_breakdown(pstats.Stats(prof))
    if args.profile and 0 in args.workers:
        print("where the time goes (0 workers, share of the whole run, cProfile cumulative):")
        for label, share in breakdown:
            print(f"  {label:28s} {share:6.1%}")


if __name__ == "__main__":
    main()
