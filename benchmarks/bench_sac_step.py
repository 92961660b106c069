"""What one SAC gradient step of `recipes/sac/train_sac.py` costs on this CPU, and where: sampling, the
`SACLoss` forward, and the whole step (sample, loss, backward, finite check, Adam, Polyak update).

    python benchmarks/bench_sac_step.py [--hidden 256 256] [--steps 100] [--threads 1]
    python benchmarks/bench_sac_step.py --compare --rounds 5 --record results/benchmarks/sac_step/compare.json
    python benchmarks/bench_sac_step.py --stacked 5 --rounds 5 --record results/benchmarks/sac_step/stacked_5.json

``--compare`` times, interleaved round by round, the recipe's eager step against the update TorchRL's
``sota-implementations/sac`` compiles (loss, backward, Adam and the Polyak update in one ``torch.compile``d
function, on a second learner of the same seed), after the compiled one's warm-up, and prints each round and the
medians; ``--stacked K`` times, interleaved the same way, K runs' eager steps one after another (K recipe
learners, seeds 0..K-1) against one step of the same K runs stacked (``sac_learner.StackedSACGroup``, what
``train_sac.py --seeds`` trains), per run step; ``--record`` writes them with the machine, the load average
before and after, and the commit.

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
    p.add_argument("--stacked", type=int, default=0, metavar="K",
                   help="K runs' eager steps against one stacked step of K runs, interleaved")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds of --steps each (--compare, --stacked)")
    p.add_argument("--record", type=Path, default=None, help="write the --compare or --stacked figures here (JSON)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT / "recipes" / "sac"))  # the recipe's modules, as the script itself imports them
    from sac_factories import SACConfig
    from sac_learner import SACLearner

    from navrl.experiment.config import task_of
    from navrl.experiment.provenance import provenance

    cfg = SACConfig(task="published", init_random_frames=0, hidden=tuple(args.hidden))

    def filled_learner() -> SACLearner:
        torch.manual_seed(cfg.seed)
        learner = SACLearner(cfg, task_of(cfg))
        fill(learner)
        return learner

    if args.stacked:
        return stacked(cfg, args, provenance(argv, script=__file__))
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


def fill(learner) -> None:
    """The learner's memory: a 16-step rollout of 64 velocity swimmers on the published task with its policy."""
    from sac_factories import TRANSITION_KEYS

    from navrl.experiment.factories import make_env

    with torch.no_grad():
        data = make_env("velocity", 64, 0, task="published").rollout(16, learner.policy, break_when_any_done=False)
    learner.buffer.extend(data.reshape(-1).select(*TRANSITION_KEYS))


def stacked(cfg, args, origin: dict) -> int:
    """K single learners' eager steps, one after another, against the stacked step of K runs, interleaved."""
    import dataclasses

    from sac_learner import SACLearner, StackedSACGroup

    from navrl.experiment.config import task_of

    k = args.stacked
    configs = [dataclasses.replace(cfg, seed=s, workers=0) for s in range(k)]
    singles = [SACLearner(c, task_of(c)) for c in configs]
    group = StackedSACGroup(configs, task_of(cfg))
    for learner in [*singles, *group.members]:
        fill(learner)
    runs = list(range(k))
    arms = {"singles": lambda: [s.step() for s in singles], "stacked": lambda: group.step(runs)}
    load_before = os.getloadavg()
    for fn in arms.values():
        for _ in range(10):
            fn()
    print(f"load average {load_before}; {k} runs, hidden {tuple(args.hidden)}, {args.threads} thread(s); "
          f"milliseconds per run step")
    rounds = interleaved(arms, args, per=k)
    med = {name: statistics.median(v) for name, v in rounds.items()}
    speedup = med["singles"] / med["stacked"]
    print(f"median per run step: single {med['singles']:.2f} ms ({1e3 / med['singles']:.0f} steps/s), stacked "
          f"{med['stacked']:.2f} ms ({1e3 / med['stacked']:.0f} steps/s): {speedup:.2f}x")
    write_record(args, origin, load_before, runs=k, milliseconds_per_run_step=rounds,
                 median_milliseconds_per_run_step=med, speedup=speedup)
    return 0


def interleaved(arms: dict, args, per: int = 1) -> dict[str, list[float]]:
    """``--rounds`` rounds of ``--steps`` calls of each arm in turn; milliseconds per call (over `per`) by arm."""
    rounds = {name: [] for name in arms}
    for r in range(args.rounds):
        for name, fn in arms.items():
            t = time.perf_counter()
            for _ in range(args.steps):
                fn()
            rounds[name].append((time.perf_counter() - t) / args.steps / per * 1e3)
        print(f"round {r}: " + "   ".join(f"{name} {v[-1]:6.2f} ms" for name, v in rounds.items()), flush=True)
    return rounds


def write_record(args, origin: dict, load_before, **figures) -> None:
    """``--record``: the figures with the machine, torch, threads, widths, load before and after, date, commit."""
    if not args.record:
        return
    args.record.parent.mkdir(parents=True, exist_ok=True)
    args.record.write_text(json.dumps({
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
        "torch": torch.__version__, "threads": args.threads, "hidden": args.hidden, "steps_per_round": args.steps,
        "load_average_before": load_before, "load_average_after": os.getloadavg(), **figures,
        "date": time.strftime("%Y-%m-%d %H:%M %Z"), "provenance": origin}, indent=2) + "\n")
    print(f"record: {args.record}")


def compiled_update(learner):
    """The update of TorchRL's sota SAC recipe, compiled whole: loss, backward, Adam, Polyak (no finite check: it
    would break the graph; the recipe's eager step has one)."""
    from sac_learner import LOSS_KEYS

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
    print(f"load average {load_before}; compiled update warmed up in {warmup:.0f} s; {args.threads} thread(s)")
    rounds = interleaved({"eager": eager.step, "compiled": compiled}, args)
    med = {k: statistics.median(v) for k, v in rounds.items()}
    print(f"median: eager {med['eager']:.2f} ms ({1e3 / med['eager']:.0f} steps/s), compiled {med['compiled']:.2f} ms"
          f" ({1e3 / med['compiled']:.0f} steps/s); compiled / eager time {med['compiled'] / med['eager']:.2f}")
    write_record(args, origin, load_before, compile_warmup_seconds=warmup, milliseconds_per_step=rounds,
                 median_milliseconds=med)
    return 0


if __name__ == "__main__":
    sys.exit(main())
