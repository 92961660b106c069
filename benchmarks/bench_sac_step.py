"""What one SAC gradient step of `recipes/sac/train_sac.py` costs on this CPU, and where: sampling, the
`SACLoss` forward, and the whole step (sample, loss, backward, finite check, Adam, Polyak update).

    python benchmarks/bench_sac_step.py [--hidden 256 256] [--steps 100] [--threads 1]

The learner is the recipe's own (`SACLearner`, TorchRL's defaults unless `--hidden` says otherwise), its memory
filled by a 16-step rollout of 64 velocity swimmers on the published task.  Prints milliseconds per call (mean
over `--steps` after 20 warm-up steps) and the load average, which should be low for a figure to quote.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT / "recipes" / "sac"))  # the recipe's modules, as the script itself imports them
    from sac_factories import TRANSITION_KEYS, SACConfig
    from train_sac import SACLearner

    from navrl.experiment.config import task_of
    from navrl.experiment.factories import make_env

    cfg = SACConfig(task="published", init_random_frames=0, hidden=tuple(args.hidden))
    learner = SACLearner(cfg, task_of(cfg))
    with torch.no_grad():
        data = make_env("velocity", 64, 0, task="published").rollout(16, learner.policy, break_when_any_done=False)
    learner.buffer.extend(data.reshape(-1).select(*TRANSITION_KEYS))

    def timed(fn) -> float:
        for _ in range(20):
            fn()
        t = time.perf_counter()
        for _ in range(args.steps):
            fn()
        return (time.perf_counter() - t) / args.steps * 1e3

    sample = learner.buffer.sample()
    print(f"load average {os.getloadavg()}; hidden {tuple(args.hidden)}, {args.threads} thread(s)")
    print(f"whole step    {timed(learner.step):7.2f} ms")
    print(f"sample        {timed(learner.buffer.sample):7.2f} ms")
    print(f"loss forward  {timed(lambda: learner.loss(sample)):7.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
