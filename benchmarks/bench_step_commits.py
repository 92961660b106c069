"""The default V-RACER gradient step of two commits, timed interleaved in one benchmark run.

Each commit's code runs in its own worker process (a temporary ``git worktree`` of ``--before``, and this checkout
or ``--after``), which builds the step a default run takes on the CPU (`bench_vracer_step.make_full_step`: the fused
step, four steps a graph, C++ host code, a full synthetic memory of 2^16 steps, B = 256, 4 observations, 1 action),
compiles it, and then waits.  The parent lets the two take turns, one burst of ``--steps`` gradient steps each,
leading alternately, so that this machine's drift (up to a third within minutes) biases both alike; the figure is
the median of the per-pair ratios after / before, beside each side's median rate and the load average.

    python benchmarks/bench_step_commits.py --before bc4a137 [--after HEAD] [--pairs 24] [--steps 128] [--threads 2]

Only the step is timed (no collector, evaluation or logging): what a change to the step's code costs.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the worker: builds the step from its own tree, says "ready", then times one burst per line it reads
WORKER = r"""
import argparse, sys, time
tree, threads, memory, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
sys.path[:0] = [tree, tree + "/benchmarks"]
import torch
torch.set_num_threads(threads)
from bench_vracer_step import make_full_step
torch.manual_seed(0)
shape = argparse.Namespace(memory=memory, batch=256, episode_steps=400, obs_dim=4, action_dim=1,
                           activation="softsign")
burst = make_full_step(shape, True, True, "fused", fused=True, steps_per_call=steps)
t = time.perf_counter(); burst(); burst()
print(f"ready {time.perf_counter() - t:.1f}", flush=True)
for line in sys.stdin:
    t = time.perf_counter(); burst()
    print(f"{time.perf_counter() - t:.6f}", flush=True)
"""


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def start(tree: Path, args: argparse.Namespace) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(args.threads)}
    return subprocess.Popen([sys.executable, "-c", WORKER, str(tree), str(args.threads), str(args.memory),
                             str(args.steps)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                            cwd=tree)


def ask(worker: subprocess.Popen) -> float:
    worker.stdin.write("burst\n")
    worker.stdin.flush()
    line = worker.stdout.readline()
    if not line:
        raise RuntimeError("a worker died; run it alone to see why")
    return float(line)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", required=True, help="the commit to compare against (e.g. main before a change)")
    p.add_argument("--after", default="", help="the other commit (default: this checkout as it is, edits included)")
    p.add_argument("--pairs", type=int, default=24)
    p.add_argument("--steps", type=int, default=128, help="gradient steps a burst")
    p.add_argument("--memory", type=int, default=2**16, help="stored steps (the default run's N)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, {args.threads} threads, python "
          f"{platform.python_version()}; load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for side, commit in (("before", args.before), ("after", args.after)):
            if not commit:
                trees[side] = ROOT
                print(f"{side}: this checkout, {git('rev-parse', 'HEAD')}{' + uncommitted edits' if dirty else ''}")
                continue
            tree = Path(tmp) / side
            git("worktree", "add", "--detach", str(tree), commit)
            trees[side] = tree
            print(f"{side}: {git('rev-parse', 'HEAD', cwd=tree)}")
        workers = {}
        try:
            for side, tree in trees.items():  # one at a time: each compiles alone
                workers[side] = start(tree, args)
                ready = workers[side].stdout.readline().split()
                if not ready or ready[0] != "ready":
                    raise RuntimeError(f"the {side} worker did not start")
                print(f"{side}: built and compiled, first two bursts {ready[1]} s")
            rates = {side: [] for side in trees}
            order = list(trees)
            for pair in range(args.pairs):
                for side in (order if pair % 2 == 0 else order[::-1]):  # alternate who leads
                    rates[side].append(args.steps / ask(workers[side]))
            ratios = [a / b for a, b in zip(rates["after"], rates["before"], strict=True)]
            for side, r in rates.items():
                print(f"{side:6s}: median {statistics.median(r):6.0f} gradient steps/s (min {min(r):.0f}, max "
                      f"{max(r):.0f}; {len(r)} bursts of {args.steps})")
            q = statistics.quantiles(ratios, n=4)
            print(f"per-pair ratio after / before: median {statistics.median(ratios):.3f} (quartiles {q[0]:.3f}-"
                  f"{q[2]:.3f}; after faster in {sum(x > 1 for x in ratios)} of {len(ratios)} pairs)")
            print(f"load average after: {os.getloadavg()[0]:.2f}; {time.strftime('%Y-%m-%d %H:%M %Z')}")
        finally:
            for worker in workers.values():
                worker.stdin.close()
                worker.wait(timeout=60)
            for tree in trees.values():
                if tree != ROOT:
                    git("worktree", "remove", "--force", str(tree))


if __name__ == "__main__":
    main()
