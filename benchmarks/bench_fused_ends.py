"""The fused step refreshing ``V(s_T)`` on ``ends_per_step`` rows a minibatch (16, the default) against every row
(256: what it cost before 2026-12-23), in one process, in alternating bursts.

This machine's speed drifts by up to a third within minutes, more than the difference measured, so the two
trainers take turns in short bursts and the figure is the median of the per-pair ratios (each pair ran within
a second or two of itself), with the medians of each.  Both step a full synthetic memory
(``bench_vracer_step.synthetic_batch``: 400-step episodes, every other one truncated, so about 0.32 truncated ends
a minibatch of 256), B = 256, 4 observations, 2 actions, four steps a graph, C++ host code: the trainer of
``bench_vracer_step.make_full_step``.

    python benchmarks/bench_fused_ends.py [--memory 65536] [--pairs 24] [--steps 128] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from bench_vracer_step import make_full_step


def batch_of_steps(memory: int, ends: int, steps: int):
    """``steps`` fused steps a call (`bench_vracer_step.make_full_step`'s trainer, as a run builds it)."""
    torch.manual_seed(0)
    shape = argparse.Namespace(memory=memory, batch=256, episode_steps=400, obs_dim=4, action_dim=2,
                               activation="softsign")
    return make_full_step(shape, True, True, "fused", fused=True, steps_per_call=steps, ends_per_step=ends)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--memory", type=int, default=2**16)
    p.add_argument("--pairs", type=int, default=24)
    p.add_argument("--steps", type=int, default=128, help="gradient steps a burst")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {os.cpu_count()} cpus, {args.threads} threads, memory {args.memory}, "
          f"load average {os.getloadavg()[0]:.2f}")
    bursts = {16: batch_of_steps(args.memory, 16, args.steps), 256: batch_of_steps(args.memory, 256, args.steps)}
    for ends, burst in bursts.items():
        t = time.perf_counter()
        burst()
        print(f"ends_per_step={ends}: first {args.steps} steps (compilation included) {time.perf_counter() - t:.1f} s")
    rates: dict[int, list[float]] = {ends: [] for ends in bursts}
    for pair in range(args.pairs):
        for ends, burst in (bursts.items() if pair % 2 == 0 else reversed(bursts.items())):  # alternate who leads
            t = time.perf_counter()
            burst()
            rates[ends].append(args.steps / (time.perf_counter() - t))
    ratios = [a / b for a, b in zip(rates[16], rates[256], strict=True)]
    for ends, r in rates.items():
        print(f"ends_per_step={ends:3d}: median {statistics.median(r):6.0f} steps/s "
              f"(min {min(r):.0f}, max {max(r):.0f}, {len(r)} bursts of {args.steps})")
    print(f"per-pair ratio 16 / 256: median {statistics.median(ratios):.3f} "
          f"(quartiles {statistics.quantiles(ratios, n=4)[0]:.3f}-{statistics.quantiles(ratios, n=4)[2]:.3f}; "
          f"16 faster in {sum(x > 1 for x in ratios)} of {len(ratios)} pairs)")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
