"""The gauge of a run's overhead: a short default run against its own gradient step alone, interleaved batch by
batch, as a ratio.

    python benchmarks/bench_run_overhead.py [--steps 60000] [--rounds 3] [--seed 0]
    python benchmarks/bench_run_overhead.py --trees . ../navrl_before      # two trees, round by round
    python benchmarks/bench_run_overhead.py --arms threads=1 threads=2     # two configs, round by round
    python benchmarks/bench_run_overhead.py --record results/benchmarks/run_overhead/<name>.json

A run's wall time is set by how many gradient steps its trajectory takes and by the machine's speed that minute;
what the code controls is how close the run comes to the speed of its own step.  Each round, in a fresh process
per tree (``PYTHONPATH`` set to the tree), trains **the run**: the default velocity run (``recipes/train_velocity.py``'s
config: its collector process, periodic evaluations, checkpoints, logs, progress bar, two learner threads) through
the one training loop (`navrl.experiment.training.train_runs`), for a window of ``--steps`` gradient steps that
opens once it has taken ``--warm-steps`` (past the memory's warm-up, the step's compilation or cache load and its
first periodic memory passes).

**The step alone** is a twin learner, built the same way from a copy of the run's state when the window opens (a
resume, in effect): after each of the run's batches it takes, with no collector, evaluation or log around it, as
many gradient steps as that batch took, in one call as the run did (`VRACERTrainer.take_steps`).  Run and twin
take turns every ~50 ms, so the machine's speed, which drifts by a third within minutes here, is the same for both;
the twin's memory stays as it was copied (its steps cost what the run's cost: the same shapes and the same graph
calls, its counters in step with the run's).  The collector's worker, one batch ahead at most, has finished
collecting before the twin's turn: the twin's steps are the step without the worker beside it.

The run's rate is its gradient steps over the window's wall seconds less the twin's turns; the ratio run / alone is
1 for a run that costs nothing around its step.  The window is split into its parts (learn: the group's update,
i.e. storing the batch and its gradient steps; of it, storing; the collector's wait; the weight sync; the episodes'
records and logs; diagnostics; evaluations; checkpoints; other).  The parent prints each round, the medians and the
load average before and after; ``--record`` writes them with the machine and each tree's commit.  Run it on an
idle machine: the figures are timings.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


#: what the run's window is split into (seconds and calls of each, in the window): learn (the group's update:
#: store + gradient steps), store (of it: the batch into the memory), the collector's wait, the weight sync, the
#: episodes' record and TensorBoard logs, the diagnostics (of the diagnostics logs: their computation), the
#: periodic evaluations (with their figures) and checkpoints; "other" is the rest (the loop's own code, the bar)
PARTS = ("learn", "store", "collector wait", "weight sync", "episode records", "episode logs", "diagnostics logs",
         "diagnostics", "evaluations", "checkpoints")


class _Enough(Exception):
    """The run took the gradient steps the round asked for."""


def one_round(steps: int, seed: int, out_dir: str, warm_steps: int, overrides: dict) -> dict:
    """Both measurements of one round in this process (this tree's navrl); the figures as a dict."""
    import torch

    from navrl.experiment import training
    from navrl.experiment.factories import make_vracer_learner
    from navrl.experiment.learner import SingleLearner

    sys.path.insert(0, str(Path.cwd() / "recipes"))  # the measured tree's recipe (the child runs in its tree)
    from train_velocity import CONFIG

    cfg = replace(CONFIG, **overrides, seed=seed, out_dir=out_dir, name=f"overhead_seed{seed}")
    t: dict[str, float] = dict.fromkeys(PARTS, 0.0)
    n: dict[str, int] = dict.fromkeys(PARTS, 0)
    mark: dict[str, float | int] = {}
    twin_time = [0.0, 0]  # the twin's seconds and steps in the window

    def timed(fn, part):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                if "t0" in mark:
                    t[part] += time.perf_counter() - t0
                    n[part] += 1
        return wrapper

    class Timed(SingleLearner):
        def update(self, batches):
            learner = self.members[0]
            t0 = time.perf_counter()
            before = learner.steps_done
            super().update(batches)
            t1 = time.perf_counter()
            took = learner.steps_done - before
            if took and "t0" not in mark and learner.steps_done >= warm_steps:  # the window opens
                holder["twin"] = twin = twin_of(learner)
                twin.trainer.take_steps(took)  # its compilation (or cache load), outside the window
                mark.update(t0=time.perf_counter(), steps0=learner.steps_done, episodes0=holder["run"].record.count)
                return
            if "t0" in mark:
                t["learn"] += t1 - t0
                n["learn"] += 1
                if took:
                    t2 = time.perf_counter()
                    holder["twin"].trainer.take_steps(took)
                    twin_time[0] += time.perf_counter() - t2
                    twin_time[1] += took
                if learner.steps_done - mark["steps0"] >= steps:
                    mark.update(t1=time.perf_counter(), steps1=learner.steps_done, episodes1=holder["run"].record.count)
                    raise _Enough

    class Collector(_Iterable):
        def __iter__(self):
            it = iter(self._collector)
            while True:
                t0 = time.perf_counter()
                data = next(it)
                if "t0" in mark:
                    t["collector wait"] += time.perf_counter() - t0
                    n["collector wait"] += 1
                yield data

        def update_policy_weights_(self):
            return timed(self._collector.update_policy_weights_, "weight sync")()

    holder: dict = {}
    make_collector = training.make_collector
    patched = [(training, "make_collector", lambda *a, **k: Collector(make_collector(*a, **k)))]
    for part, name in (("episode logs", "log_episodes"), ("evaluations", "periodic_evaluation"),
                       ("checkpoints", "save"), ("diagnostics logs", "log_diagnostics"),
                       ("episode records", "record_batch")):
        patched.append((training.Run, name, timed(getattr(training.Run, name), part)))
    run_init = training.Run.__init__

    def init(self, *args, **kwargs):
        run_init(self, *args, **kwargs)
        holder["run"] = self

    patched.append((training.Run, "__init__", init))
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in patched]

    def twin_of(learner):
        """A second learner of the run's config, from a copy of its state (as a resume loads a checkpoint)."""
        buf = io.BytesIO()
        torch.save({"policy": learner.policy_payload(), "learner": learner.state_dict()}, buf)
        buf.seek(0)
        twin = make_vracer_learner(cfg, holder["task"])
        twin.load(torch.load(buf, weights_only=False))
        return twin

    def make_group(configs, task):
        holder["task"] = task
        learner = holder["learner"] = make_vracer_learner(configs[0], task)
        learner.trainer.observe = timed(learner.trainer.observe, "store")
        learner.diagnostics = timed(learner.diagnostics, "diagnostics")
        return Timed(learner)

    for obj, name, fn in patched:
        setattr(obj, name, fn)
    try:
        training.train_runs([cfg], make_group)  # with its progress bar, as the default run shows it
    except _Enough:
        pass
    finally:
        for obj, name, fn in saved:
            setattr(obj, name, fn)
    if "t1" not in mark:
        raise RuntimeError(f"the run finished its budget before taking {steps} gradient steps: lower --steps")
    window = mark["t1"] - mark["t0"] - twin_time[0]
    run_steps = mark["steps1"] - mark["steps0"]
    inside = {"store", "diagnostics"}  # timed inside learn, and inside diagnostics logs
    rest = window - sum(v for k, v in t.items() if k not in inside)
    alone = twin_time[1] / twin_time[0]
    return {"run_steps_per_s": run_steps / window, "alone_steps_per_s": alone, "ratio": run_steps / window / alone,
            "window_s": window, "steps": run_steps, "alone_steps": twin_time[1],
            "episodes": mark["episodes1"] - mark["episodes0"], "alone_s": twin_time[0],
            "parts_s": t | {"other": rest}, "calls": n, "threads": torch.get_num_threads()}


class _Iterable:
    """A collector seen through a subclass's methods; everything else is the collector's own."""

    def __init__(self, collector):
        self._collector = collector

    def __getattr__(self, name):
        return getattr(self._collector, name)


def _commit(tree: Path) -> dict:
    """The commit of `tree` and whether its tree was clean (`navrl.experiment.provenance`'s two git fields)."""
    from navrl.experiment.provenance import provenance

    record = provenance([], root=tree)
    return {"git_commit": record["git_commit"], "git_clean": record["git_clean"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=60_000, help="gradient steps each run and step alone take")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warm-steps", type=int, default=4096, help="gradient steps before the window opens")
    p.add_argument("--trees", type=Path, nargs="+", default=[ROOT], help="checkouts to measure, round by round")
    p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                   help="override fields of the run's config in every tree, e.g. --set workers=0")
    p.add_argument("--arms", nargs="+", default=[""], metavar="NAME=VALUE[,NAME=VALUE]",
                   help="configs to measure in each tree, round by round, each over --set, e.g. --arms threads=1 "
                        "threads=2")
    p.add_argument("--record", type=Path, default=None, help="write the figures to this JSON file")
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # a round, in the child process
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        p.error("--steps and --rounds must be at least 1")
    if args.one:
        from navrl.studies.study import parse_overrides

        with tempfile.TemporaryDirectory() as out:
            fig = one_round(args.steps, args.seed, out, args.warm_steps, parse_overrides(args.set))
            print("ROUND " + json.dumps(fig), flush=True)
        return 0
    trees = [t.resolve() for t in args.trees]
    for tree in trees:
        if not (tree / "navrl" / "experiment" / "training.py").is_file():
            p.error(f"{tree} is not a navrl checkout (no navrl/experiment/training.py)")
    load0 = os.getloadavg()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus; load average {load0}; "
          f"{args.steps:,} steps a round, seed {args.seed}")
    from navrl.studies.study import parse_overrides

    for arm in args.arms:
        try:
            parse_overrides([*args.set, *filter(None, arm.split(","))])
        except ValueError as err:
            p.error(f"--set/--arms: {err}")
    arms = [(tree, arm) for tree in trees for arm in args.arms]
    label = {a: a[0].name + (f" [{a[1]}]" if a[1] else "") for a in arms}
    rounds: dict[tuple, list[dict]] = {a: [] for a in arms}
    for r in range(args.rounds):
        for tree, arm in arms if r % 2 == 0 else arms[::-1]:  # alternate who leads
            env = {**os.environ, "PYTHONPATH": str(tree)}
            child = [sys.executable, __file__, "--one", "--steps", str(args.steps), "--seed", str(args.seed),
                     "--warm-steps", str(args.warm_steps), "--set", *args.set, *filter(None, arm.split(","))]
            done = subprocess.run(child, env=env, capture_output=True, text=True, cwd=tree)
            lines = [ln for ln in done.stdout.splitlines() if ln.startswith("ROUND ")]
            if done.returncode != 0 or not lines:
                sys.stderr.write(done.stdout[-3000:] + done.stderr[-3000:])
                raise SystemExit(f"round {r} in {tree} failed (exit {done.returncode})")
            fig = json.loads(lines[-1][6:]) | {"load_after": os.getloadavg()[0]}
            rounds[tree, arm].append(fig)
            parts = ", ".join(f"{k} {v:.2f}" for k, v in fig["parts_s"].items() if v > 0)
            print(f"round {r} {label[tree, arm]}: run {fig['run_steps_per_s']:6.0f} steps/s, alone "
                  f"{fig['alone_steps_per_s']:6.0f}, ratio {fig['ratio']:.3f}; load {fig['load_after']:.2f}; "
                  f"window {fig['window_s']:.1f} s, {fig['steps']:,} steps, {fig['episodes']:,} episodes: {parts}",
                  flush=True)
    summary = {}
    for a, figs in rounds.items():
        med = {k: statistics.median(f[k] for f in figs) for k in ("ratio", "run_steps_per_s", "alone_steps_per_s")}
        summary[a] = med
        ratios = ", ".join(f"{f['ratio']:.3f}" for f in figs)
        print(f"{label[a]}: median ratio {med['ratio']:.3f} (run {med['run_steps_per_s']:.0f}, alone "
              f"{med['alone_steps_per_s']:.0f} steps/s; ratios {ratios})")
    load1 = os.getloadavg()
    print(f"load average after: {load1}")
    if args.record is not None:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        from navrl.experiment.provenance import relative_argv

        given = argv if argv is not None else sys.argv[1:]
        record = {"command": ["python", *relative_argv([__file__, *given], ROOT)],  # no path of this machine
                  "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                              "platform": platform.platform()},
                  "load_before": load0, "load_after": load1, "steps": args.steps, "seed": args.seed,
                  "arms": [{"tree": t.name, "set": [*args.set, *filter(None, arm.split(","))], **_commit(t),
                            "median": summary[t, arm], "rounds": rounds[t, arm]} for t, arm in rounds]}
        args.record.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {args.record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
