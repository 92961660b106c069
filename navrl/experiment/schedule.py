"""Many stacked runs on a few cores: which runs share a stack, which process trains which stacks, and the processes.

A stack (`train_many`) is one Python process driving one network evaluation per step for all its runs; on one
torch thread it keeps one core busy.  On a machine with P cores the study therefore runs P processes side by side,
one thread each, every process training its stacks one after another (collection stays in-process, so each run is
exactly what it would be in that stack alone: deterministic for a given plan).

How long a stack takes.  One stacked step over K live runs costs about ``a + b K`` (``bench_multirun.py``: a fixed
part for the Python step, the compiled-graph launches and Adam's call, and a part per run for the matmuls and the
memory kernels); a run that reached its budget freezes and stops costing ``b``.  So a stack of runs owing
``s_1 … s_K`` gradient steps costs ``a max(s_i) + b Σ s_i``, and a process the sum over its stacks.  A run's steps
are ``episodes × transitions per episode / F``, with the transitions per episode of each sensor set taken from
measured single runs (`TRANSITIONS_PER_EPISODE`).  `plan_processes` tries every way of dealing each sensor set's
runs to the processes (runs of one observation size that land in one process form one stack) and keeps the plan
whose slowest process is fastest; ties go to the plan with fewer stacks.

Whether stacking pays depends on the machine.  A stack of one trains with the single run's fused step, which on
some CPUs outruns a stack's per-run share: on a 2-core Zen 3 EPYC (AVX2) a stack of 2, 3 or 5 made 0.58, 0.68 and
0.81 times the gradient steps of the same runs one after another, each alone (`bench_multirun.py --ks 1 2 3 5`;
docs/benchmarks.md, results/benchmarks/stacking_zen3/).  There ``max_stack=1`` (`reproduce.py --max-stack 1`)
trains each process's runs one after another instead, each alone; the plan balances the processes the same way.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing as mp
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass

from navrl.experiment.config import VRACERConfig

from .child_processes import ctrl_c_goes_to_children
from .factories import observation_dim
from .stacked_runs import train_many

__all__ = ["STEP_COST_MS", "TRANSITIONS_PER_EPISODE", "ProcessPlan", "estimated_steps", "plan_processes",
           "stack_cost", "train_in_processes"]

#: measured transitions per training episode over a default 20,000-episode run (results/training/*_seed0.json:
#: flow-blind 1,012,480 / 20,001; vorticity 1,324,032 / 20,000; velocity 1,802,752 and, before the fused step,
#: 1,543,168 / 20,000 (git show 0fd319e:results/training/velocity_seed0_idle_before_fused.json), their mean); any
#: other sensor set is assumed to cost what velocity does
TRANSITIONS_PER_EPISODE = {"flow_blind": 51.0, "vorticity": 66.0, "velocity": 84.0}
#: the stacked step's cost model ``a + b K`` in ms on one thread (fitted to `bench_multirun.py` rows on this 2-core
#: machine: K = 1, 5, 10, one stack per process); only the ratio a / b matters to the plan.  A stack of one run
#: trains alone, with the single run's fused step (`train_many`), so ``a + b`` overestimates it (not re-fitted)
STEP_COST_MS = (1.1, 0.55)


def estimated_steps(cfg: VRACERConfig) -> float:
    """Gradient steps a run will take: episodes × transitions per episode / F (an estimate, for planning only)."""
    per_episode = TRANSITIONS_PER_EPISODE.get(cfg.sensors, TRANSITIONS_PER_EPISODE["velocity"])
    return cfg.episodes * per_episode / cfg.frames_per_gradient_step


def stack_cost(configs: Sequence[VRACERConfig], step_cost_ms: tuple[float, float] = STEP_COST_MS) -> float:
    """Estimated seconds of one stack: ``a max(s_i) + b Σ s_i`` (see the module docstring)."""
    if not configs:
        return 0.0
    steps = [estimated_steps(c) for c in configs]
    a, b = step_cost_ms
    return 1e-3 * (a * max(steps) + b * sum(steps))


@dataclass
class ProcessPlan:
    """What one process trains: its stacks, one after another, and their estimated cost."""

    stacks: list[list[VRACERConfig]]
    estimated_seconds: float

    def describe(self) -> str:
        parts = []
        for stack in self.stacks:
            names = dict.fromkeys(c.sensors for c in stack)
            parts.append(" + ".join(f"{s} x{sum(c.sensors == s for c in stack)}" for s in names))
        return "; then ".join(parts) + f" (estimate {self.estimated_seconds / 60:.0f} min)"


def _compositions(n: int, parts: int):
    """Every way of writing n as an ordered sum of `parts` non-negative integers."""
    for cuts in itertools.combinations_with_replacement(range(n + 1), parts - 1):
        bounds = (0, *cuts, n)
        yield tuple(bounds[i + 1] - bounds[i] for i in range(parts))


def _chunks(runs: list[VRACERConfig], size: int | None) -> list[list[VRACERConfig]]:
    """`runs` in consecutive stacks of at most `size` (None: one stack)."""
    size = size or len(runs)
    return [runs[i:i + size] for i in range(0, len(runs), size)]


def plan_processes(configs: Sequence[VRACERConfig], processes: int, max_plans: int = 200_000,
                   max_stack: int | None = None) -> list[ProcessPlan]:
    """Deal the runs to `processes` processes (see the module docstring); returns one `ProcessPlan` per process
    that has work, slowest first.  Runs keep their order inside a stack.  `max_stack`: at most this many runs a
    stack, a process's runs of one observation size split into consecutive stacks (None: no limit; 1: every run
    alone, with the single run's fused step)."""
    configs = list(configs)
    if processes < 1:
        raise ValueError(f"processes must be at least 1, got {processes}")
    if max_stack is not None and max_stack < 1:
        raise ValueError(f"max_stack must be at least 1 (1: every run alone) or None (no limit), got {max_stack}")
    if not configs:
        return []
    kinds = list(dict.fromkeys(c.sensors for c in configs))
    by_kind = {s: [c for c in configs if c.sensors == s] for s in kinds}
    choices = [list(_compositions(len(by_kind[s]), processes)) for s in kinds]
    if math.prod(len(c) for c in choices) > max_plans:  # too many to try: round robin within each sensor set
        choices = [[tuple(len(by_kind[s][p::processes]) for p in range(processes))] for s in kinds]
    best, best_key = None, None
    for split in itertools.product(*choices):
        groups: list[dict[int, list[VRACERConfig]]] = [{} for _ in range(processes)]
        for s, counts in zip(kinds, split, strict=True):
            runs = iter(by_kind[s])
            for p, n in enumerate(counts):
                for _ in range(n):
                    groups[p].setdefault(observation_dim(s), []).append(next(runs))
        stacks = [[part for st in g.values() for part in _chunks(st, max_stack)] for g in groups]
        costs = [sum(stack_cost(st) for st in g) for g in stacks]
        key = (round(max(costs), 6), sum(len(g) for g in stacks), round(sum(costs), 6))
        if best_key is None or key < best_key:
            best, best_key = (stacks, costs), key
    stacks, costs = best
    plans = [ProcessPlan([sorted(st, key=configs.index) for st in g], cost)
             for g, cost in zip(stacks, costs, strict=True) if g]
    return sorted(plans, key=lambda p: -p.estimated_seconds)


def _train_plan(plan: ProcessPlan, position: int = 0) -> list[dict]:
    """Train one process's stacks in turn; returns each stack's runs and wall time."""
    walls = []
    for stack in plan.stacks:
        t = time.perf_counter()
        train_many(stack, position=position)
        walls.append({"runs": [c.run_name for c in stack], "wall_seconds": time.perf_counter() - t})
    return walls


def _worker(plan: ProcessPlan, position: int, results) -> None:
    """A spawned process: `_train_plan`, reporting its stacks' wall times (or the error) to the parent."""
    try:
        results.put((position, {"stacks": _train_plan(plan, position)}))
    except BaseException as err:  # noqa: BLE001 - the parent reports it with the run names
        results.put((position, {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()}))
        raise


def train_in_processes(plans: Sequence[ProcessPlan]) -> list[dict]:
    """Train every plan in its own process (spawned: a clean interpreter each); returns per process its stacks' wall
    times and the process's wall time.  One plan trains in this process.  Raises `RuntimeError` naming the runs
    of a process that failed, after the others finished (their checkpoints let ``--resume`` continue)."""
    if len(plans) <= 1:
        out = []
        for plan in plans:
            t = time.perf_counter()
            walls = _train_plan(plan)
            out.append({"plan": plan.describe(), "estimated_seconds": plan.estimated_seconds, "stacks": walls,
                        "wall_seconds": time.perf_counter() - t})
        return out
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    t0 = time.perf_counter()
    procs = [ctx.Process(target=_worker, args=(plan, i, results), name=f"navrl-study-{i}", daemon=False)
             for i, plan in enumerate(plans)]
    for p in procs:
        p.start()
    reports: dict[int, dict] = {}
    ended: dict[int, float] = {}
    # a Ctrl-C reaches the processes themselves: each stops after its batch and saves its checkpoints; this one
    # only waits for them (its clean-up below would otherwise terminate them before they save)
    with ctrl_c_goes_to_children():
        try:
            while len(ended) < len(procs):
                while not results.empty():
                    i, report = results.get()
                    reports[i] = report
                for i, p in enumerate(procs):
                    if i not in ended and not p.is_alive():
                        ended[i] = time.perf_counter() - t0
                time.sleep(0.5)
            while not results.empty():
                i, report = results.get()
                reports[i] = report
        finally:
            for p in procs:
                if p.is_alive():
                    p.terminate()
                p.join()
    failed = []
    out = []
    for i, (plan, p) in enumerate(zip(plans, procs, strict=True)):
        report = reports.get(i, {"error": f"process exited with code {p.exitcode} before reporting"})
        if "error" in report:
            failed.append(f"process {i} ({plan.describe()}): {report['error']}")
        out.append({"plan": plan.describe(), "estimated_seconds": plan.estimated_seconds,
                    "stacks": report.get("stacks", []), "wall_seconds": ended.get(i)})
    if failed:
        raise RuntimeError("training failed in " + "; ".join(failed) + ". The finished runs and the last checkpoints "
                           "are kept: rerun the same command with --resume to continue.")
    return out
