"""Reproduce the letter's study end to end: every swimmer x 5 seeds, the success table and the figures.

    OMP_NUM_THREADS=1 python recipes/reproduce.py                 # the study: 3 swimmers x 5 seeds x 20,000 episodes
                                                                  # on the published task -> runs/study_published/
    OMP_NUM_THREADS=1 python recipes/reproduce.py --task letter   # the same on the letter's task (success within D/12)
    OMP_NUM_THREADS=1 python recipes/reproduce.py --quick         # every output in < 15 min on 2 cores (small budget)
    python recipes/reproduce.py --out results/study_published     # re-make the committed study in place
    python recipes/reproduce.py --swimmers velocity --seeds 3 --episodes 5000 --out runs/velocity_only
    python recipes/reproduce.py --resume                          # continue an interrupted study
    python recipes/reproduce.py --seeds 2; then --seeds 5 --resume  # a study a few seeds a sitting (see below)
    python recipes/reproduce.py --letter-vracer --out runs/paper  # the letter's V-RACER values (lr, N, N_min, F)
    python recipes/reproduce.py --smarties-2020 --out runs/smarties  # smarties' 2020 defaults
    python recipes/reproduce.py --backend ray --ray-address auto  # one `train` per Ray task (navrl.studies.ray_sweep)
    python recipes/reproduce.py --max-stack 1                     # each process's runs one after another, each alone

Training: the runs train in stacks with stacked parameters (`navrl.experiment.stacked_runs`, equal to separate
`train(cfg)` runs up to floating-point noise), in `--processes` processes side by side (default: one per core, one
torch thread each), the runs dealt to processes and stacks so that the slowest process finishes first
(`navrl.experiment.schedule`; `--max-stack K` caps a stack at K runs: on CPUs where the single run's fused step
outruns a stack's share of it, `benchmarks/bench_multirun.py` shows it, `--max-stack 1` is faster for long runs);
every hyper-parameter is `VRACERConfig()`'s default at run time, `--set NAME=VALUE` overrides any of them, and
`--task` picks the task preset (letter: success within D/12; published: D/6).  Evaluation: each run on
`--eval-episodes` (2,500) deterministic episodes with the common evaluation seed, the naive policy on
`--naive-episodes` (12,500).

Writes under `--out` (default `runs/study_<task>/`, git-ignored: a study never overwrites the committed
`results/` unless told to, e.g. `--out results/study_published`): `summary.json` (everything, machine-readable,
with the command, the commit and whether the tree was clean: `navrl.experiment.provenance`), `runs.csv` (one row
per run), `swimmers.csv` (mean +- std over seeds beside the letter's and the published values), `figures/*.png`
(also logged to TensorBoard under `<out>/runs/tensorboard/study`), `policies/`, `run_summaries/`,
`training_episodes.npz` and `periodic_evaluations.csv` (what is committed of the runs:
`navrl.experiment.export.export_run_outputs`), and `runs/` (the training runs: checkpoints, policies, TensorBoard
logs; large, git-ignored).

`--resume` continues the runs in `<out>/runs/` and also takes, as finished, every run that has no folder there but
whose committed outputs `<out>` holds (an earlier sitting's policy, run summary and training episodes: its
`runs/` is gone): so a study longer than a sitting is trained a few seeds at a time, its outputs committed after
each, e.g. `--seeds 2`, then `--seeds 4 --resume`, then `--seeds 5 --resume`.  Only the runs left to train are
dealt to the `--processes` (finished ones, in `runs/` or restored, take none), so `--seeds 4 --processes 2
--resume` after two finished seeds trains the other two a process each.

The script is the study's story; what each step is built from lives in `navrl.studies.study` (runs, training,
evaluation, tables), `navrl.studies.figures` (the figures) and `navrl.studies.wake_analysis` (the wake's
convection speed and the path drawn in its frame).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from envs import FlowField
from envs.navigation import TASKS, NavigationEnv, sensor_set_names, task_name
from navrl.experiment.config import LETTER_VRACER, VRACERConfig, task_of
from navrl.experiment.export import export_run_outputs
from navrl.experiment.monitor import ResumableTensorboardLogger
from navrl.experiment.provenance import provenance
from navrl.studies.figures import (
    fig_episode_ends,
    fig_evaluation_curves,
    fig_heading_fields,
    fig_success_rates,
    fig_training_curves,
    fig_trajectories,
    fig_wake_frame,
)
from navrl.studies.published_results import SWIMMERS
from navrl.studies.study import (
    evaluate_naive,
    evaluate_runs,
    evaluation_curves,
    finite,
    make_study_dirs,
    parse_overrides,
    print_table,
    representative_runs,
    runs_to_train,
    save_figure,
    study_configs,
    success_table,
    summarize,
    train_study,
    write_tables,
)
from navrl.studies.wake_analysis import convection_speed, pick_wake_path

#: --quick: a smoke-sized study (2 seeds, short training, smaller evaluations) that still writes every output
QUICK = {"seeds": 2, "episodes": 1200, "eval_episodes": 1000, "naive_episodes": 5000,
         "set": {"warmup_frames": 4096, "eval_every": 400, "eval_episodes": 200, "final_eval_episodes": 200}}
FIGURES = ("training_curves", "success_rates", "trajectories", "heading_fields", "wake_frame", "evaluation_curves",
           "episode_ends")


# ---------------------------------------------------------------------------------------------------- command line
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--swimmers", nargs="+", default=list(SWIMMERS), choices=sensor_set_names(),
                   help="sensor sets to train (default: the letter's three; any registered set, e.g. track)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per swimmer, 0 … N−1 (default 5; --quick 2)")
    p.add_argument("--first-seed", type=int, default=0, help="first training seed")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"training episodes per run (default VRACERConfig().episodes = {VRACERConfig().episodes})")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes per run (default 2500)")
    p.add_argument("--naive-episodes", type=int, default=None, help="evaluation episodes of the naive policy "
                                                                    "(default 12500)")
    p.add_argument("--task", choices=tuple(TASKS), default="published",
                   help="task preset of every run and evaluation: published (success within D/6, the Nature "
                        "Communications version, the default), letter (D/12) or double_gyre")
    p.add_argument("--flow", default="", help="the flow instead of the task's own: a name (cylinder_re400, "
                                              "double_gyre) or a navrl HDF5 dataset (another Reynolds number)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default runs/study_<task>, git-ignored; the committed studies are "
                        "results/study_<task>)")
    p.add_argument("--quick", action="store_true", help="small budget, every figure, < 15 min on 2 cores")
    p.add_argument("--set", nargs="*", action="extend", default=[], metavar="NAME=VALUE",
                   help="override VRACERConfig fields of every run, e.g. --set warmup_frames=4096 lr=3e-4; "
                        "repeated --set add up (an ablation's own and yours after --), the last value of a name wins")
    preset = p.add_mutually_exclusive_group()
    preset.add_argument("--letter-vracer", action="store_true",
                        help="the letter's V-RACER values for every run (navrl.experiment.config.LETTER_VRACER: " +
                             ", ".join(f"{k}={v:g}" for k, v in LETTER_VRACER.items()) + "); --set and --quick still "
                             "win")
    preset.add_argument("--smarties-2020", action="store_true",
                        help="smarties' V-RACER defaults of 2020 for every run, N from each swimmer's sensors "
                             "(navrl.experiment.config.smarties_2020); --set and --quick still win")
    p.add_argument("--resume", action="store_true", help="continue the runs found in <out>/runs")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: stacked runs in --processes processes on this machine; ray: one train() per Ray task")
    p.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1),
                   help="local backend: training processes side by side, one torch thread each (default: one per "
                        "core, at most 2)")
    p.add_argument("--max-stack", type=int, default=None, metavar="K",
                   help="local backend: at most K runs a stack (default: no limit; 1: each run alone, one after "
                        "another in its process, with the single run's fused step: faster where "
                        "benchmarks/bench_multirun.py gives stacks a ratio below 1, as on a Zen 3 EPYC)")
    p.add_argument("--ray-address", default=None, help="Ray cluster for --backend ray (default: a local Ray)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: the two cores are shared)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path("runs") / f"study_{args.task}"
    quick = QUICK if args.quick else {}
    args.seeds = args.seeds if args.seeds is not None else quick.get("seeds", 5)
    args.episodes = args.episodes if args.episodes is not None else quick.get("episodes", VRACERConfig().episodes)
    args.eval_episodes = args.eval_episodes or quick.get("eval_episodes", VRACERConfig().final_eval_episodes)
    args.naive_episodes = args.naive_episodes or quick.get("naive_episodes", 12_500)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as err:
        p.error(str(err))
    args.overrides = {**(LETTER_VRACER if args.letter_vracer else {}), **quick.get("set", {}), **overrides,
                      **({"flow": args.flow} if args.flow else {})}
    if args.seeds < 1 or args.episodes < 1 or args.eval_episodes < 1 or args.naive_episodes < 1:
        p.error("--seeds, --episodes, --eval-episodes and --naive-episodes must be positive")
    if args.processes < 1:
        p.error("--processes must be at least 1")
    if args.max_stack is not None and args.max_stack < 1:
        p.error("--max-stack must be at least 1 (1: each run alone)")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    origin = provenance(argv, script=__file__)  # before the study writes anything (into results/, say)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    out: Path = args.out
    configs = study_configs(args)
    try:
        runs_dir = make_study_dirs(out, configs, args.resume)
    except FileExistsError as err:
        raise SystemExit(f"error: {err}") from err

    # 1. training: every swimmer x seed, stacked in --processes processes (or one train() per Ray task)
    task = task_of(next(iter(configs.values()))[0])
    print(f"task: {args.task}, flow {task.flow} (success within {task.success_radius:.4g}); "
          f"{sum(map(len, configs.values()))} "
          f"runs of {args.episodes:,} episodes", flush=True)
    try:
        train_walls = train_study(runs_to_train(configs, runs_dir), args.backend, args.ray_address,
                                  processes=args.processes, max_stack=args.max_stack)
    except (ImportError, RuntimeError) as err:  # Ray missing (the message names the extra), or runs that failed
        raise SystemExit(f"error: {err}") from err
    t_train = time.perf_counter()

    # 2. evaluation of every run and of the naive policy, on the common evaluation episodes
    run_rows, evals, records = evaluate_runs(configs, runs_dir, args.eval_episodes, task)
    naive = evaluate_naive(args.naive_episodes, task)
    table = success_table(naive, evals)
    t_eval = time.perf_counter()

    # 3. figures: each swimmer's representative run is its median-success seed; the wake path is the velocity
    #    swimmer's episode that stays longest in the wake, drawn in the frame moving with the vortex street (a
    #    cylinder wake only: the double gyre has no street to ride)
    flow = NavigationEnv(1, sensors="velocity", config=task).flow
    representative, policies = representative_runs(evals, runs_dir)
    wake = convection_speed(flow) if isinstance(flow, FlowField) and task.cylinder_radius > 0 else None
    if wake is not None:
        wake_swimmer = "velocity" if "velocity" in representative else next(iter(representative))
        wake_path = pick_wake_path(representative[wake_swimmer][0], policies[wake_swimmer][0], wake_swimmer, task)
    tname = task_name(task)
    figures = {  # each built when it is saved (which closes it): one figure in memory at a time
        "training_curves": lambda: fig_training_curves(records),
        "success_rates": lambda: fig_success_rates(table, tname),
        "trajectories": lambda: fig_trajectories({"naive": (naive, "(naive heading)"), **representative}, flow, task),
        "heading_fields": lambda: fig_heading_fields(policies, task=task),
        "wake_frame": lambda: fig_wake_frame(wake_path, flow, task, wake["speed"]),
        "evaluation_curves": lambda: fig_evaluation_curves(evaluation_curves(configs, runs_dir), table, tname),
        "episode_ends": lambda: fig_episode_ends({s: [res for _, res in pairs] for s, pairs in evals.items()}, flow,
                                                 task),
    }
    logger = ResumableTensorboardLogger("study", log_dir=str(runs_dir / "tensorboard"))
    paths = {name: save_figure(figures[name](), out / "figures" / f"{name}.png", logger, name) for name in FIGURES
             if name != "wake_frame" or wake is not None}
    for name, row in table.items():
        logger.log_scalar(f"study/success_{name}", row["success_mean"], step=0)
    logger.experiment.flush()

    # 4. what is committed of the runs (no checkpoints): policies, run summaries, training episodes, evaluations
    outputs = export_run_outputs(runs_dir, [c.run_name for cfgs in configs.values() for c in cfgs], out)

    # 5. the summary: JSON, the two CSV tables, and the table on the terminal
    walls = {"training": train_walls, "training_total": t_train - started, "evaluation": t_eval - t_train,
             "figures": time.perf_counter() - t_eval, "total": time.perf_counter() - started}
    summary = summarize(args, origin, configs, task, table=table, runs=run_rows, naive=naive, wake=wake,
                        figures=paths, outputs=outputs, wall_seconds=walls)
    (out / "summary.json").write_text(json.dumps(finite(summary), indent=2, allow_nan=False))
    write_tables(out, run_rows, table, tname)
    print_table(table, summary)
    return summary


if __name__ == "__main__":
    main()
