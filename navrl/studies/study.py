"""The reproduction study's pieces: its runs, their training and evaluation, and its tables and summary.

`recipes/reproduce.py` tells the study top to bottom (train every swimmer x seed, evaluate, draw, export,
summarise); what each step is built from lives here, the figures in `navrl.studies.figures`, the wake
measurement in `navrl.studies.wake_analysis` and the numbers it is judged against in
`navrl.studies.published_results`.  Errors are raised as exceptions; the recipe turns them into its exit
message.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

from envs.navigation import NavigationConfig, NavigationEnv, task_name, task_record
from navrl.experiment.config import EVAL_SEED, VRACERConfig, smarties_2020
from navrl.experiment.evaluation import EXIT_SIDES, EvaluationResult, evaluate, evaluation_swimmers
from navrl.experiment.export import env_for, is_restored, load_policy, restore_run_outputs, run_evaluations, run_record
from navrl.experiment.monitor import ResumableTensorboardLogger
from navrl.experiment.policies import naive_policy
from navrl.experiment.schedule import plan_processes, train_in_processes

from .published_results import SWIMMERS, letter_for, published_for, swimmer_label

__all__ = ["evaluate_naive", "evaluate_policy_file", "evaluate_runs", "evaluation_curves", "finite", "make_study_dirs",
           "is_finished", "mean_std", "parse_overrides", "print_table", "representative_runs", "runs_to_train",
           "save_figure",
           "study_configs", "success_table", "summarize", "train_study", "versus_published", "write_tables"]

#: per swimmer, its runs' evaluations: (config, result) for each seed
Evaluations = dict[str, list[tuple[VRACERConfig, EvaluationResult]]]


# ---------------------------------------------------------------------------------------------------- the runs
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def parse_overrides(items: list[str]) -> dict:
    """`NAME=VALUE` pairs as typed `VRACERConfig` fields (bools: true/false; tuples: comma-separated numbers of
    the field's type, e.g. ``hidden=64,64`` or ``area=-2,28,-10,10``).

    Raises `ValueError` for an item that is not ``NAME=VALUE`` with ``NAME`` a field."""
    defaults = dataclasses.asdict(VRACERConfig())
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in defaults:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE with NAME a VRACERConfig field")
        kind = type(defaults[name])
        if kind is bool:
            if text.lower() not in _TRUE + _FALSE:
                raise ValueError(f"--set {item!r}: {name} is true or false (one of {', '.join(_TRUE + _FALSE)})")
            out[name] = text.lower() in _TRUE
        elif kind is tuple:
            of = next(f for f in dataclasses.fields(VRACERConfig) if f.name == name).metadata.get("type", int)
            out[name] = tuple(of(v) for v in text.split(","))
        else:
            out[name] = kind(text)
    return out


def study_configs(args: argparse.Namespace) -> dict[str, list[VRACERConfig]]:
    """One config per (swimmer, seed): `VRACERConfig()` defaults (or smarties' 2020 defaults for that swimmer's
    sensors, ``args.smarties_2020``) with ``args.overrides``, the study's budget, collection in-process."""
    runs_dir = args.out / "runs"
    preset = getattr(args, "smarties_2020", False)  # values that follow from the sensor set: per swimmer
    bases = {s: dataclasses.replace(VRACERConfig(), task=args.task,
                                    **{**(smarties_2020(s) if preset else {}), **args.overrides})
             for s in args.swimmers}
    return {s: [dataclasses.replace(bases[s], sensors=s, seed=args.first_seed + i, episodes=args.episodes, workers=0,
                                    out_dir=str(runs_dir), name="", resume=args.resume, threads=args.threads,
                                    progress=not args.no_progress)
                for i in range(args.seeds)]
            for s in args.swimmers}


def make_study_dirs(out: Path, configs: dict[str, list[VRACERConfig]], resume: bool) -> Path:
    """Create ``<out>/figures`` and ``<out>/runs`` (git-ignored: checkpoints are too large to commit); returns the
    runs folder.  Raises `FileExistsError` if runs of this study are there already and `resume` is not set, so a
    second study never overwrites the first by accident.

    With `resume`, a run that has no folder in ``runs/`` but whose outputs ``<out>`` holds (an earlier session's,
    committed by `export_run_outputs`: its policy, summary and training episodes) is restored from them as a
    finished run (`restore_run_outputs`): the study evaluates and draws it beside the runs it trains, and
    `runs_to_train` leaves it out.  So a study too long for one sitting can be trained a few seeds at a time
    (``--seeds 2``, then ``--seeds 4 --resume``, then ``--seeds 5 --resume``), committing its outputs each time."""
    runs_dir = out / "runs"
    existing = [c.run_name for cfgs in configs.values() for c in cfgs if (runs_dir / c.run_name).exists()]
    if existing and not resume:
        raise FileExistsError(f"{runs_dir} already holds runs ({', '.join(existing)}); pass --resume to continue "
                              "them or choose another --out")
    (out / "figures").mkdir(parents=True, exist_ok=True)
    runs_dir.mkdir(parents=True, exist_ok=True)
    (runs_dir / ".gitignore").write_text("# training runs: checkpoints and logs, too large to commit\n*\n")
    if resume:
        restored = [c.run_name for cfgs in configs.values() for c in cfgs
                    if not (runs_dir / c.run_name).exists() and restore_run_outputs(out, runs_dir, c.run_name)]
        if restored:
            print(f"restored from {out}'s committed outputs, finished: {', '.join(restored)}", flush=True)
    return runs_dir


def is_finished(run_dir: Path, episodes: int) -> bool:
    """Whether the run in `run_dir` has trained its budget of `episodes` and written its outputs (its
    ``summary.json`` says so; a larger budget than the summary's is not finished)."""
    try:
        return json.loads((Path(run_dir) / "summary.json").read_text())["episodes"] >= episodes
    except (OSError, ValueError, KeyError, TypeError):
        return False


def runs_to_train(configs: dict[str, list[VRACERConfig]], runs_dir: Path) -> dict[str, list[VRACERConfig]]:
    """The configs less the runs that need no training: restored from committed outputs, or finished in
    `runs_dir` (a resumed study).  Only these are dealt to processes, so finished runs take no process's share:
    dealt with the others, they had made a process of them and stacked the unfinished runs in another."""
    return {s: [c for c in cfgs if not is_restored(runs_dir / c.run_name)
                and not is_finished(runs_dir / c.run_name, c.episodes)] for s, cfgs in configs.items()}


def train_study(configs: dict[str, list[VRACERConfig]], backend: str, ray_address: str | None,
                processes: int = 1, max_stack: int | None = None) -> dict:
    """Train every run; returns where the training time went: per process its plan, estimate, stacks' wall times
    and its own wall time (the whole Ray sweep for `ray`).  `max_stack`: at most this many runs a stack (1: each
    run alone, one after another in its process; `navrl.experiment.schedule`).

    Raises `ImportError` (naming the extra to install) for ``ray`` without Ray, and `RuntimeError` naming the runs
    that failed (the others' checkpoints let ``--resume`` continue)."""
    runs = [c for cfgs in configs.values() for c in cfgs]
    if backend == "ray":
        from navrl.studies.ray_sweep import run_on_ray  # imports Ray only when called

        t = time.perf_counter()
        run_on_ray(runs, address=ray_address)  # one train() per Ray task, 1 + workers (= 1) Ray CPUs each
        return {"ray": {"wall_seconds": time.perf_counter() - t}}
    plans = plan_processes(runs, processes, max_stack=max_stack)
    for i, plan in enumerate(plans):
        print(f"process {i}: {plan.describe()}", flush=True)
    return {"processes": train_in_processes(plans)}


# ---------------------------------------------------------------------------------------------------- evaluation
def evaluate_policy_file(path: Path, episodes: int, task: NavigationConfig, keep: int = 30) -> EvaluationResult:
    """The exported policy (of any learner) on the common evaluation episodes of `task` (they depend only on the
    seed and the count: these are the episodes of the run's own final evaluation)."""
    policy, payload = load_policy(path)
    env = env_for(payload, evaluation_swimmers(episodes), config=task)
    return evaluate(env, policy, episodes, seed=EVAL_SEED, keep_trajectories=keep)


def evaluate_naive(episodes: int, task: NavigationConfig, keep: int = 30) -> EvaluationResult:
    """The naive heading (straight at the target) on the same common evaluation episodes."""
    env = NavigationEnv(evaluation_swimmers(episodes), sensors="flow_blind", config=task)
    return evaluate(env, naive_policy(), episodes, seed=EVAL_SEED, keep_trajectories=keep)


def evaluate_runs(configs: dict[str, list[VRACERConfig]], runs_dir: Path, episodes: int, task: NavigationConfig
                  ) -> tuple[list[dict], Evaluations, dict[str, list[tuple[int, torch.Tensor]]]]:
    """Every trained run on `episodes` common evaluation episodes: (one row per run for the tables, each
    swimmer's (config, result) pairs, each swimmer's (seed, training returns) for the training curves)."""
    rows, evals, records = [], {}, {}
    for swimmer, cfgs in configs.items():
        for cfg in cfgs:
            run_dir = runs_dir / cfg.run_name
            res = evaluate_policy_file(run_dir / "policy.pt", episodes, task)
            summary = json.loads((run_dir / "summary.json").read_text())
            returns = run_record(run_dir)["returns"]
            evals.setdefault(swimmer, []).append((cfg, res))
            records.setdefault(swimmer, []).append((cfg.seed, returns))
            tt = res.trip_time_stats()["mean"]
            rows.append({"swimmer": swimmer, "seed": cfg.seed, "run": cfg.run_name,
                         "success_rate": res.success_rate, "outcomes": res.failure_breakdown(),
                         "exit_sides": res.end_breakdown(),
                         "trip_time_mean": tt if math.isfinite(tt) else None,
                         "evaluation_episodes": res.episodes, "training_episodes": summary["episodes"],
                         "transitions": summary["frames"], "gradient_steps": summary["gradient_steps"],
                         "training_backend": summary.get("backend", "local")})
    return rows, evals, records


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (ddof = 1; None for a single value)."""
    a = np.asarray(values, dtype=float)
    return float(a.mean()), (float(a.std(ddof=1)) if a.size > 1 else None)


def success_table(naive: EvaluationResult, evals: Evaluations) -> dict[str, dict]:
    """Per policy (naive first, then each swimmer): runs, episodes, success mean and std over seeds."""
    table = {"naive": {"runs": 1, "episodes": naive.episodes, "success_mean": naive.success_rate,
                       "success_std": None}}
    for swimmer, pairs in evals.items():
        m, s = mean_std([res.success_rate for _, res in pairs])
        table[swimmer] = {"runs": len(pairs), "episodes": sum(res.episodes for _, res in pairs), "success_mean": m,
                          "success_std": s}
    return table


def representative_runs(
    evals: Evaluations, runs_dir: Path
) -> tuple[dict[str, tuple[EvaluationResult, str]], dict[str, tuple[TensorDictModuleBase, str]]]:
    """Each swimmer's median-success seed, the run its figures show: (its evaluation and a note, its policy and a
    note), per swimmer."""
    representative, policies = {}, {}
    for swimmer, pairs in evals.items():
        cfg, res = sorted(pairs, key=lambda p: p[1].success_rate)[len(pairs) // 2]
        representative[swimmer] = (res, f"(seed {cfg.seed}, median of {len(pairs)})")
        policies[swimmer] = (load_policy(runs_dir / cfg.run_name / "policy.pt")[0], f"seed {cfg.seed}")
    return representative, policies


def evaluation_curves(configs: dict[str, list[VRACERConfig]], runs_dir: Path
                      ) -> dict[str, list[tuple[int, list[tuple[int, float]]]]]:
    """Each run's periodic-evaluation success rate read back from its TensorBoard files (or restored outputs): per
    swimmer, (seed, [(training episode, success rate), ...]) for every seed."""
    return {swimmer: [(cfg.seed, run_evaluations(runs_dir, cfg.run_name)) for cfg in cfgs]
            for swimmer, cfgs in configs.items()}


# ---------------------------------------------------------------------------------------------------- outputs
def save_figure(fig, path: Path, logger: ResumableTensorboardLogger, tag: str) -> Path:
    """Write the figure as PNG and log it to TensorBoard under ``study/<tag>`` (which closes it)."""
    fig.savefig(path, dpi=110)
    logger.log_figure(f"study/{tag}", fig, step=0)  # closes the figure
    return path


def versus_published(table: dict[str, dict], task: str = "published") -> dict[str, dict]:
    """Ours minus the published mean, in percentage points and in units of the published std over trainings;
    `beyond_two_std` flags the differences the README must explain.  Policies the publication has no number
    for on this task (`published_for`) are left out."""
    out, published = {}, published_for(task)
    for name, row in table.items():
        if name not in published:
            continue
        mean, std = published[name]
        diff = 100 * row["success_mean"] - mean
        out[name] = {"difference_points": diff, "difference_in_published_std": diff / std,
                     "beyond_two_std": abs(diff) > 2 * std}
    return out


def summarize(args: argparse.Namespace, origin: dict, configs: dict[str, list[VRACERConfig]],
              task: NavigationConfig, *, table: dict[str, dict], runs: list[dict], naive: EvaluationResult,
              wake: dict | None, figures: dict[str, Path], outputs: dict[str, str], wall_seconds: dict) -> dict:
    """Everything the study found, machine-readable (``summary.json``): its settings, where the time went, ours
    beside the letter's and the published success rates, every run, the checks the README states, the files, and
    where it came from (`origin`: `navrl.experiment.provenance.provenance` of the command, taken as it started;
    ``study.command`` is its ``argv``)."""
    out: Path = args.out
    order = [n for n in ("naive", *SWIMMERS) if n in table]  # the ordering check is the letter's swimmers'
    means = [table[n]["success_mean"] for n in order]
    first = next(iter(configs.values()))
    name = task_name(task)
    letter, published = letter_for(name), published_for(name)
    return {
        "study": {"swimmers": list(configs), "seeds": [c.seed for c in first],
                  "training_episodes": args.episodes, "evaluation_episodes_per_run": args.eval_episodes,
                  "naive_episodes": args.naive_episodes, "evaluation_seed": EVAL_SEED, "quick": args.quick,
                  "backend": args.backend, "processes": args.processes,
                  "max_stack": args.max_stack, "task": task_record(task),
                  "overrides": {k: (list(v) if isinstance(v, tuple) else v) for k, v in args.overrides.items()},
                  "config": dataclasses.asdict(first[0]), "command": origin["argv"],
                  "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count()},
        "wall_seconds": wall_seconds,
        "letter_percent": {n: {"value": letter[n][0], "states": letter[n][1]} for n in order if n in letter},
        "published_percent": {n: {"mean": published[n][0], "std": published[n][1]} for n in order if n in published},
        "versus_published": versus_published(table, name),
        "swimmers": table,
        "runs": runs,
        "naive": naive.summary(),
        "checks": {"ordering_" + "<".join(order): all(a < b for a, b in zip(means, means[1:], strict=False)),
                   "velocity_mean_at_least_95_percent": table.get("velocity", {}).get("success_mean", 0.0) >= 0.95},
        "wake_convection_speed": wake,
        "figures": {k: str(v.relative_to(out)) for k, v in figures.items()},
        "outputs": outputs,
        "provenance": origin,
    }


def finite(obj):
    """NaN/inf floats as None, recursively (strict JSON has no NaN; e.g. the trip time of a run with no success)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def write_tables(out: Path, runs: list[dict], table: dict[str, dict], task: str = "published") -> None:
    """``runs.csv`` (one row per run) and ``swimmers.csv`` (mean ± std over seeds beside the letter's and the
    published values of the task, blank where the texts give none)."""
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        sides = [f"exit_{name}" for name in EXIT_SIDES]
        w.writerow(["swimmer", "seed", "success_rate", "exit", "collision", "timeout", "trip_time_mean",
                    "training_episodes", "transitions", "gradient_steps", *sides])
        for r in runs:
            o = r["outcomes"]
            w.writerow([r["swimmer"], r["seed"], f"{r['success_rate']:.5f}", f"{o['exit']:.5f}",
                        f"{o['collision']:.5f}", f"{o['timeout']:.5f}",
                        "" if r["trip_time_mean"] is None else f"{r['trip_time_mean']:.3f}",
                        r["training_episodes"], r["transitions"], r["gradient_steps"],
                        *("" if r.get("exit_sides", {}).get(k) is None else f"{r['exit_sides'][k]:.5f}"
                          for k in sides)])
    write_swimmers_table(out / "swimmers.csv", table, task)


def write_swimmers_table(path: Path, table: dict[str, dict], task: str = "published",
                         source: dict[str, str] | None = None) -> None:
    """``swimmers.csv``: per swimmer of `table` the mean ± std over seeds beside the letter's and the published
    values of the task (blank where the texts give none); with `source` (swimmer -> the study it comes from, for a
    table of several studies) a last column ``study``."""
    letter, published, gaps = letter_for(task), published_for(task), versus_published(table, task)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "runs", "evaluation_episodes", "success_mean_percent", "success_std_percent",
                    "letter_percent", "letter_states", "published_mean_percent", "published_std_percent",
                    "difference_in_published_std", *(["study"] if source is not None else [])])
        for name, row in table.items():
            std = row["success_std"]
            lv, ls = letter.get(name, ("", ""))
            pm, ps = published.get(name, ("", ""))
            gap = f"{gaps[name]['difference_in_published_std']:.2f}" if name in gaps else ""
            w.writerow([name, row["runs"], row["episodes"], f"{100 * row['success_mean']:.2f}",
                        "" if std is None else f"{100 * std:.2f}", lv, ls, pm, ps, gap,
                        *([source[name]] if source is not None else [])])


def print_table(table: dict[str, dict], summary: dict) -> None:
    """The success table, the checks and the wall times, for the terminal."""
    task = summary["study"]["task"]["name"]
    letter, published = letter_for(task), published_for(task)
    print(f"\ntask: {task}")
    print(f"{'swimmer':12s} {'ours (mean ± std over seeds)':>30s} {'letter':>12s} {'published':>13s} {'gap/std':>8s}")
    gaps = summary["versus_published"]
    for name, row in table.items():
        std = "" if row["success_std"] is None else f" ± {100 * row['success_std']:.1f}"
        ours = f"{100 * row['success_mean']:.1f}{std} % ({row['runs']} run{'s' if row['runs'] > 1 else ''})"
        pub = f"{published[name][0]:g} ± {published[name][1]:g} %" if name in published else "-"
        gap = f"{gaps[name]['difference_in_published_std']:+8.1f}" if name in gaps else f"{'-':>8s}"
        print(f"{swimmer_label(name):12s} {ours:>30s} {letter.get(name, (0, '-'))[1]:>12s} {pub:>13s} {gap}")
    for check, ok in summary["checks"].items():
        print(f"{check}: {'yes' if ok else 'NO'}")
    w = summary["wall_seconds"]
    wake = summary["wake_convection_speed"]
    speed = f"wake convection speed {wake['speed']:.3f} U∞; " if wake else ""
    print(f"{speed}wall time {w['total'] / 60:.1f} "
          f"min (training {w['training_total'] / 60:.1f}, evaluation {w['evaluation'] / 60:.1f}, figures "
          f"{w['figures'] / 60:.1f})")
