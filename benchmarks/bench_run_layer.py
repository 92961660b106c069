"""V-RACER through the run layer, this tree against another (e.g. the commit before the run layer knew other
learners), interleaved: a single run's and a stacked run's gradient steps per second.

    git worktree add --detach ../navrl_before 299801a
    python benchmarks/bench_run_layer.py --before ../navrl_before [--rounds 3] [--episodes 1500] [--stack 3]

Each round runs, in each tree in turn (fresh processes, `PYTHONPATH` set to the tree, one torch thread): a single
V-RACER run of `--episodes` velocity episodes collecting in-process (`recipes/train_velocity.py --workers 0`,
periodic evaluation off, a 2,048-transition warm-up so that short budgets step too), and a stack of `--stack`
such runs in one process (`train_many`).  Steps per second are what each run measures over its own loop
(`summary.json`, compilation included: the first round also warms torch's compile cache for the tree that runs
second, so use at least 2 rounds); the best round of each is printed, with the load average before and after
(run it on an idle machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STACK = """
import json, sys
from navrl.experiment import config, stacked_runs
base = getattr(config, "VRACERConfig", None) or config.SwimmerConfig
cfg = base(sensors="velocity", episodes={episodes}, eval_every=10**9, final_eval_episodes=100, out_dir={out!r},
           warmup_frames=2048, progress=False, threads=1)
summaries = stacked_runs.train_many(stacked_runs.configs_for_seeds(cfg, list(range({stack}))))
print(json.dumps([s["gradient_steps_per_second"] for s in summaries]))
"""


def single(tree: Path, episodes: int, out: str) -> float:
    cmd = [sys.executable, str(tree / "recipes/train_velocity.py"), "--episodes", str(episodes), "--workers", "0",
           "--eval-every", str(10**9), "--final-eval-episodes", "100", "--warmup-frames", "2048", "--out-dir", out,
           "--no-progress", "--threads", "1"]  # one thread in both trees (the default became 2 with issue 27)
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    subprocess.run(cmd, env=env, check=True, capture_output=True, cwd=tree)
    return json.loads((Path(out) / "velocity_seed0" / "summary.json").read_text())["gradient_steps_per_second"]


def stacked(tree: Path, episodes: int, stack: int, out: str) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", STACK.format(episodes=episodes, out=out, stack=stack)], env=env,
                          check=True, capture_output=True, text=True, cwd=tree)
    return sum(json.loads(done.stdout.strip().splitlines()[-1]))  # model-steps per second of the whole stack


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", type=Path, required=True, help="the other tree (a git worktree)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=1500, help="episodes per run")
    p.add_argument("--stack", type=int, default=3, help="runs in the stack")
    args = p.parse_args(argv)
    trees = {"before": args.before.resolve(), "after": ROOT}
    if not (trees["before"] / "recipes/train_velocity.py").exists():
        p.error(f"{trees['before']} is not a navrl tree")
    print(f"load average before: {os.getloadavg()}", flush=True)
    best: dict[tuple[str, str], float] = {}
    for r in range(args.rounds):
        for name, tree in trees.items():
            with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
                s = single(tree, args.episodes, a)
                k = stacked(tree, args.episodes, args.stack, b)
            best[(name, "single")] = max(best.get((name, "single"), 0.0), s)
            best[(name, "stacked")] = max(best.get((name, "stacked"), 0.0), k)
            print(f"round {r + 1} {name:6s}: single {s:6.0f} steps/s, stack of {args.stack} {k:6.0f} model-steps/s",
                  flush=True)
    print(f"load average after: {os.getloadavg()}")
    for kind in ("single", "stacked"):
        b, a = best[("before", kind)], best[("after", kind)]
        change = f"{100 * (a / b - 1):+.1f} %" if b > 0 else "no steps: raise --episodes past the warm-up"
        print(f"best {kind:7s}: before {b:6.0f}, after {a:6.0f} ({change})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
