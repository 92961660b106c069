"""What one SAC gradient step of `recipes/sac/train_sac.py` costs on this CPU, and where: sampling, the
`SACLoss` forward, and the whole step (sample, loss, backward, finite check, Adam, Polyak update).

    python benchmarks/bench_sac_step.py [--hidden 256 256] [--steps 100] [--threads 1]
    python benchmarks/bench_sac_step.py --compare --rounds 5 --record results/benchmarks/sac_step/compare.json

``--compare`` times, interleaved round by round, the recipe's eager step against the update TorchRL's
``sota-implementations/sac`` compiles (loss, backward, Adam and the Polyak update in one ``torch.compile``d
function, on a second learner of the same seed), after the compiled one's warm-up, and prints each round and the
medians; ``--record`` writes them with the machine, the load average before and after, and the commit.

The learner is the recipe's own (`SACLearner`, TorchRL's defaults unless `--hidden` says otherwise), its memory
filled by a 16-step rollout of 64 velocity swimmers on the published task.  Prints milliseconds per call (mean
over `--steps` after 20 warm-up steps) and the load average, which should be low for a figure to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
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
    p.add_argument("--compare", action="store_true", help="eager step against the compiled update, interleaved")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds of --steps each (--compare)")
    p.add_argument("--record", type=Path, default=None, help="write the --compare figures to this JSON file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT / "recipes" / "sac"))  # the recipe's modules, as the script itself imports them
    from sac_factories import TRANSITION_KEYS, SACConfig
    from train_sac import SACLearner

    from navrl.experiment.config import task_of
    from navrl.experiment.factories import make_env
    from navrl.experiment.provenance import provenance

    cfg = SACConfig(task="published", init_random_frames=0, hidden=tuple(args.hidden))

    def filled_learner() -> SACLearner:
        torch.manual_seed(cfg.seed)
        learner = SACLearner(cfg, task_of(cfg))
        with torch.no_grad():
            data = make_env("velocity", 64, 0, task="published").rollout(16, learner.policy,
                                                                          break_when_any_done=False)
        learner.buffer.extend(data.reshape(-1).select(*TRANSITION_KEYS))
        return learner

    learner = filled_learner()
    if args.compare:
        return compare(learner, filled_learner(), args, provenance(argv, script=__file__))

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


def compiled_update(learner):
    """The update of TorchRL's sota SAC recipe, compiled whole: loss, backward, Adam, Polyak (no finite check: it
    would break the graph; the recipe's eager step has one)."""
    from train_sac import LOSS_KEYS

    def update(sample):
        losses = learner.loss(sample)
        sum(losses[k] for k in LOSS_KEYS).backward()
        learner.optimizer.step()
        learner.optimizer.zero_grad(set_to_none=True)
        learner.target_update.step()
        return losses.detach()

    fn = torch.compile(update)
    return lambda: fn(learner.buffer.sample())


def compare(eager, other, args, origin: dict) -> int:
    load_before = os.getloadavg()
    compiled = compiled_update(other)
    start = time.perf_counter()
    for _ in range(5):
        compiled()
    warmup = time.perf_counter() - start
    for _ in range(20):
        eager.step()
    rounds = {"eager": [], "compiled": []}
    print(f"load average {load_before}; compiled update warmed up in {warmup:.0f} s; {args.threads} thread(s)")
    for r in range(args.rounds):
        for name, fn in (("eager", eager.step), ("compiled", compiled)):
            t = time.perf_counter()
            for _ in range(args.steps):
                fn()
            rounds[name].append((time.perf_counter() - t) / args.steps * 1e3)
        print(f"round {r}: eager {rounds['eager'][-1]:6.2f} ms   compiled {rounds['compiled'][-1]:6.2f} ms")
    med = {k: statistics.median(v) for k, v in rounds.items()}
    print(f"median: eager {med['eager']:.2f} ms ({1e3 / med['eager']:.0f} steps/s), compiled {med['compiled']:.2f} ms"
          f" ({1e3 / med['compiled']:.0f} steps/s); compiled / eager time {med['compiled'] / med['eager']:.2f}")
    if args.record:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        args.record.write_text(json.dumps({
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
            "torch": torch.__version__, "threads": args.threads, "hidden": args.hidden, "steps_per_round": args.steps,
            "load_average_before": load_before, "load_average_after": os.getloadavg(),
            "compile_warmup_seconds": warmup, "milliseconds_per_step": rounds, "median_milliseconds": med,
            "date": time.strftime("%Y-%m-%d %H:%M %Z"), "provenance": origin}, indent=2) + "\n")
        print(f"record: {args.record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
