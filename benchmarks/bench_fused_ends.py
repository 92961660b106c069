"""The fused step refreshing ``V(s_T)`` on ``ends_per_step`` rows a minibatch (16, the default) against every row
(256: what it cost before 2026-12-23), in one process, in alternating bursts.

This machine's speed drifts by up to a third within minutes, more than the difference measured, so the two
trainers take turns in short bursts and the figure is the median of the per-pair ratios (each pair ran within
a second or two of itself), with the medians of each.  Both step a full synthetic memory
(``bench_vracer_step.synthetic_batch``: 400-step episodes, every other one truncated, so about 0.32 truncated ends
a minibatch of 256), B = 256, 4 observations, 2 actions, four steps a graph, C++ host code.

    python benchmarks/bench_fused_ends.py [--memory 65536] [--pairs 24] [--steps 128] [--threads 2]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch
from bench_vracer_step import synthetic_batch

from navrl.vracer.fused_step import FusedVRACERStep
from navrl.vracer.learner import VRACERTrainer
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer


def trainer(memory: int, ends: int, seed: int = 0) -> VRACERTrainer:
    torch.manual_seed(seed)
    episode = 400
    ac = make_actor_critic(4, 2, activation="softsign")
    buffer = ReFERReplayBuffer(memory, batch_size=256, max_episode_steps=episode, value_network=ac.value,
                               obs_normalizer=ac.net.normalizer, compile=False)
    buffer.extend(synthetic_batch(math.ceil(memory / episode) + 1, episode, episode, 4, 2, 0))
    loss = VRACERLoss(ac.net, compile=False)
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=1e-4, fused=True)
    tr = VRACERTrainer(buffer, loss, optimizer, warmup_frames=0, fused=False)
    tr._fused = FusedVRACERStep(loss, buffer, optimizer, ends_per_step=ends)
    return tr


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
    trainers = {16: trainer(args.memory, 16), 256: trainer(args.memory, 256)}
    for ends, tr in trainers.items():
        t = time.perf_counter()
        tr.take_steps(128)
        print(f"ends_per_step={ends}: first 128 steps (compilation included) {time.perf_counter() - t:.1f} s")
    rates: dict[int, list[float]] = {ends: [] for ends in trainers}
    for pair in range(args.pairs):
        for ends, tr in (trainers.items() if pair % 2 == 0 else reversed(trainers.items())):  # alternate who leads
            t = time.perf_counter()
            tr.take_steps(args.steps)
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
