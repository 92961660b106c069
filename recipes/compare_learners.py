"""V-RACER, SAC and PPO side by side on the same swimmers: equal wall-clock budgets on one core each.

    python recipes/compare_learners.py run --minutes 30                   # 3 learners x 2 swimmers x 3 seeds
    python recipes/compare_learners.py run --minutes 30 --swimmers vorticity --seeds 0 1 2   # more, later
    python recipes/compare_learners.py table                              # results/learners/: CSV, JSON, figures
    python recipes/compare_learners.py run --minutes 1 --seeds 0 -- --final-eval-episodes 64   # a rehearsal
    python recipes/compare_learners.py full                                # SAC at 20,000 episodes, blind swimmers

`run` trains every (learner, swimmer, seed) on the published task with the learner's own recipe
(`recipes/train_velocity.py`, `recipes/sac/train_sac.py`, `recipes/ppo/train_ppo.py`), each collecting in its own
process (`--workers 0 --threads 1`: one core) and stopping at the letter's 20,000 episodes or after `--minutes` of
wall clock, whichever comes first (`--max-minutes`); `--processes` runs (default 2, one per core of our machines)
train at once.  Run it on an otherwise idle machine: its figures are timings.  A killed `run` resumes where it
stopped when rerun (each run from its checkpoint, the wall clock counted over its sessions; finished runs are
skipped).  `table` reads the runs back: the final deterministic success on the common 2,500 evaluation episodes,
the episodes each reached, gradient steps per second, and the periodic evaluations (500 episodes) against wall
clock and against episodes; it commits the policies and summaries, never the checkpoints.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from navrl.experiment.export import export_run_outputs, tensorboard_scalars
from navrl.experiment.provenance import provenance
from navrl.studies.study import mean_std

ROOT = Path(__file__).resolve().parents[1]

#: each learner's own training recipe
RECIPES = {"vracer": ROOT / "recipes/train_velocity.py", "sac": ROOT / "recipes/sac/train_sac.py",
           "ppo": ROOT / "recipes/ppo/train_ppo.py"}
SWIMMERS = ("velocity", "flow_blind")


def run_name(learner: str, swimmer: str, seed: int) -> str:
    return f"{learner}_{swimmer}_seed{seed}"


def command(learner: str, swimmer: str, seed: int, minutes: float, runs: Path, task: str,
            extra: list[str] = ()) -> list[str]:
    name = run_name(learner, swimmer, seed)
    cmd = [sys.executable, str(RECIPES[learner]), "--task", task, "--sensors", swimmer, "--seed", str(seed),
           "--episodes", "20000", "--max-minutes", f"{minutes:g}", "--workers", "0", "--threads", "1",
           "--out-dir", str(runs), "--name", name, "--no-progress"]
    return cmd + list(extra) + (["--resume"] if (runs / name / "checkpoint.pt").exists() else [])


#: the swimmers SAC trains at the letter's budget (the table's two middle rows), and where V-RACER's rows are
FULL_SWIMMERS = ("flow_blind", "vorticity")
FULL_EPISODES = 20_000
VRACER_STUDY = ROOT / "results" / "study_published"


def full_command(swimmer: str, seeds: list[int], runs: Path, task: str, extra: list[str] = ()) -> list[str]:
    """One swimmer's SAC seeds as one stack in one process on one core; resumes whatever it finds (a run without
    a checkpoint starts fresh)."""
    return [sys.executable, str(RECIPES["sac"]), "--task", task, "--sensors", swimmer, "--seeds", *map(str, seeds),
            "--episodes", str(FULL_EPISODES), "--threads", "1", "--out-dir", str(runs), "--resume", *extra]


def train_full(args: argparse.Namespace) -> int:
    jobs = [s for s in args.swimmers if not all((args.runs / run_name("sac", s, k) / "summary.json").exists()
                                                and _episodes(args.runs / run_name("sac", s, k)) >= FULL_EPISODES
                                                for k in args.seeds)]
    args.runs.mkdir(parents=True, exist_ok=True)
    print(f"SAC at {FULL_EPISODES:,} episodes, seeds {' '.join(map(str, args.seeds))}: "
          f"{len(args.swimmers) - len(jobs)} of {len(args.swimmers)} swimmers finished; training "
          f"{', '.join(jobs) or 'nothing'} ({args.processes} stack(s) at once, one core each; logs in {args.runs}/)",
          flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def one(swimmer: str) -> int:
        log = args.runs / f"sac_{swimmer}.log"
        t0 = time.time()
        with open(log, "a") as fh:
            rc = subprocess.run(full_command(swimmer, args.seeds, args.runs, args.task,
                                             [x for x in args.recipe_args if x != "--"]),
                                env=env, stdout=fh, stderr=subprocess.STDOUT).returncode
        print(f"sac {swimmer} x{len(args.seeds)}: {'done' if rc == 0 else f'failed (exit {rc}, see {log})'} in "
              f"{(time.time() - t0) / 3600:.1f} h", flush=True)
        return rc

    results = _run_queue(one, jobs, max(1, args.processes))
    return 130 if results is None else int(any(results))


def _episodes(run: Path) -> int:
    return int(json.loads((run / "summary.json").read_text())["episodes"])


def train_all(args: argparse.Namespace) -> int:
    jobs = [(lr, s, k) for s in args.swimmers for k in args.seeds for lr in args.learners
            if not (args.runs / run_name(lr, s, k) / "summary.json").exists()]
    args.runs.mkdir(parents=True, exist_ok=True)
    total = len(args.learners) * len(args.swimmers) * len(args.seeds)
    print(f"{total - len(jobs)} of {total} runs finished before; {len(jobs)} to train, {args.processes} at a time, "
          f"each at most {args.minutes:g} min (about {len(jobs) * args.minutes / args.processes / 60:.1f} h)",
          flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def one(job) -> tuple[str, int]:
        learner, swimmer, seed = job
        name = run_name(*job)
        log = args.runs / f"{name}.log"
        t0 = time.time()
        with open(log, "a") as fh:
            cmd = command(learner, swimmer, seed, args.minutes, args.runs, args.task,
                          [x for x in args.recipe_args if x != "--"])
            rc = subprocess.run(cmd, env=env,
                                stdout=fh, stderr=subprocess.STDOUT).returncode
        print(f"{name}: {'done' if rc == 0 else f'failed (exit {rc}, see {log})'} in {(time.time() - t0) / 60:.1f} min",
              flush=True)
        return name, rc

    results = _run_queue(one, jobs, args.processes)
    return 130 if results is None else int(any(rc for _, rc in results))


def _run_queue(one, jobs: list, processes: int) -> list | None:
    """``[one(job) for job in jobs]``, `processes` at a time on threads; None after a Ctrl-C.  The terminal's Ctrl-C
    reached the trainings too, and each stops after its batch with a checkpoint; the pool's threads wait for them (a
    thread's wait is not interrupted), and `Executor.map` cancels the jobs not yet begun when the KeyboardInterrupt
    leaves it.  Unlike `navrl.experiment.child_processes`' parents this one cannot ignore SIGINT while it waits: the
    trainings it starts later would inherit the ignoring."""
    try:
        with ThreadPoolExecutor(processes) as pool:
            return list(pool.map(one, jobs))
    except KeyboardInterrupt:
        print("stopped by Ctrl-C: the runs that were training saved their checkpoints, the queued ones were not "
              "started; the same command continues", flush=True)
        return None


def table(args: argparse.Namespace, origin: dict) -> int:
    names = sorted(p.parent.name for p in args.runs.glob("*/summary.json"))
    if names:
        summary = equal_time_table(args, names, origin)
    elif (args.out / "summary.json").exists() and any(args.full_runs.glob("sac_*/summary.json")):
        print(f"no equal-time runs under {args.runs}: {args.out}/ kept as committed; the full-budget table only")
        summary = json.loads((args.out / "summary.json").read_text())["groups"]
    else:
        print(f"error: no finished runs under {args.runs} or {args.full_runs}", file=sys.stderr)
        return 2
    full = full_table(args.full_runs, args.out / "full_budget", origin)
    if full:
        print("\n| swimmer | ten minutes: SAC, V-RACER | 20,000 episodes: SAC (runs there), V-RACER | published |")
        print("|---|---|---|---|")
        short = {(g["learner"], g["swimmer"]): g for g in summary}
        for swimmer, g in full.items():
            ten = [short.get((lr, swimmer)) for lr in ("sac", "vracer")]
            ten_text = ", ".join(f"{t['success_mean']:.1f} %" if t else "n/a" for t in ten)
            budget = f"; {g['sac_runs_at_budget']} of {g['sac']['n']} at {FULL_EPISODES:,}"
            print(f"| {swimmer} | {ten_text} | {_pm(g['sac'])}{budget}, {_pm(g['vracer'])} | {_pm(g['published'])} |")
    return 0


def equal_time_table(args: argparse.Namespace, names: list[str], origin: dict) -> list[dict]:
    """`results/learners/` from the equal-wall-clock runs; returns its per-(learner, swimmer) groups."""
    args.out.mkdir(parents=True, exist_ok=True)
    export_run_outputs(args.runs, names, args.out)
    rows, curves = [], []
    for name in names:
        s = json.loads((args.runs / name / "summary.json").read_text())
        learner, swimmer = name.split("_", 1)[0], s["sensors"]
        rows.append({"run": name, "learner": learner, "swimmer": swimmer, "seed": s["seed"],
                     "success_rate": s["evaluation"]["success_rate"], "episodes": s["episodes"],
                     "frames": s["frames"], "gradient_steps": s["gradient_steps"],
                     "gradient_steps_per_second": s["gradient_steps_per_second"],
                     "wall_minutes": s.get("wall_seconds", s["wall_seconds_this_session"]) / 60,
                     "stopped_by": s.get("stopped_by", "episodes"), "reached_20000": s["episodes"] >= 20000})
        tb = args.runs / "tensorboard" / name
        success = dict(tensorboard_scalars(tb, "eval/success_rate"))
        wall = dict(tensorboard_scalars(tb, "eval/wall_seconds"))
        curves += [{"run": name, "learner": learner, "swimmer": swimmer, "training_episode": ep,
                    "wall_seconds": wall.get(ep, float("nan")), "eval_success_rate": v} for ep, v in success.items()]
    with open(args.out / "runs.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(args.out / "learning_curves.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(curves[0]) if curves else ["run"])
        w.writeheader()
        w.writerows(curves)
    groups = {}
    for r in rows:
        groups.setdefault((r["learner"], r["swimmer"]), []).append(r)
    summary = []
    print("| learner | swimmer | seeds | success (2,500 episodes) | episodes reached | wall min | gradient steps/s |")
    print("|---|---|---|---|---|---|---|")
    for (learner, swimmer), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        sr = mean_std([100 * r["success_rate"] for r in rs])
        ep = mean_std([r["episodes"] for r in rs])
        summary.append({"learner": learner, "swimmer": swimmer, "seeds": len(rs), "success_mean": sr[0],
                        "success_std": sr[1], "episodes_mean": ep[0], "wall_minutes_mean":
                        sum(r["wall_minutes"] for r in rs) / len(rs), "gradient_steps_per_second_mean":
                        sum(r["gradient_steps_per_second"] for r in rs) / len(rs),
                        "reached_20000": sum(r["reached_20000"] for r in rs)})
        g = summary[-1]
        spread = f" ± {sr[1]:.1f}" if sr[1] is not None else ""
        print(f"| {learner} | {swimmer} | {len(rs)} | {sr[0]:.1f}{spread} % | {ep[0]:,.0f} "
              f"({g['reached_20000']} of {len(rs)} at 20,000) | {g['wall_minutes_mean']:.1f} | "
              f"{g['gradient_steps_per_second_mean']:.0f} |")
    (args.out / "summary.json").write_text(json.dumps({"groups": summary, "runs": rows, "provenance": origin},
                                                      indent=2))
    fig_curves(curves, args.out / "success_vs_wall_and_episodes.png")
    print(f"wrote {args.out}/ (runs.csv, learning_curves.csv, summary.json, success_vs_wall_and_episodes.png, "
          "policies/, run_summaries/)")
    return summary


def _pm(ms: dict | None) -> str:
    if not ms:
        return "n/a"
    return f"{ms['mean']:.1f}" + (f" ± {ms['std']:.1f}" if ms.get("std") is not None else "") + f" % ({ms['n']})"


def full_table(runs: Path, out: Path, origin: dict) -> dict:
    """SAC at the full budget against V-RACER's study rows (module docstring); {} when no such run finished."""
    from navrl.studies.published_results import PUBLISHED

    names = [run_name("sac", s, k) for s in FULL_SWIMMERS for k in range(100)
             if (runs / run_name("sac", s, k) / "summary.json").exists()]
    if not names:
        return {}
    out.mkdir(parents=True, exist_ok=True)
    export_run_outputs(runs, names, out)
    rows = []
    for name in names:
        s = json.loads((runs / name / "summary.json").read_text())
        ev = s["evaluation"]
        rows.append({"run": name, "swimmer": s["sensors"], "seed": s["seed"], "success_rate": ev["success_rate"],
                     **{k: ev["outcomes"][k] for k in ("exit", "collision", "timeout")},
                     "trip_time_mean": ev["trip_time_success"]["mean"] if ev.get("trip_time_success") else None,
                     "training_episodes": s["episodes"], "transitions": s["frames"],
                     "mean_episode_length": s["frames"] / max(1, s["episodes"]), "gradient_steps": s["gradient_steps"],
                     "wall_hours": s.get("wall_seconds", s["wall_seconds_this_session"]) / 3600,
                     "reached_budget": s["episodes"] >= FULL_EPISODES})
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    study = _study_rows()
    groups = {}
    for swimmer in FULL_SWIMMERS:
        mine = [r for r in rows if r["swimmer"] == swimmer]
        if not mine:
            continue
        theirs = [r for r in study if r["swimmer"] == swimmer]
        sac, vracer = (_ms([100 * float(r["success_rate"]) for r in rs]) for rs in (mine, theirs))
        pub_mean, pub_std = PUBLISHED[swimmer]
        gap = pub_mean - vracer["mean"] if vracer else None
        groups[swimmer] = {
            "sac": sac, "vracer": vracer, "published": {"mean": pub_mean, "std": pub_std, "n": 5},
            "sac_minus_vracer_in_published_std": (sac["mean"] - vracer["mean"]) / pub_std if vracer else None,
            "sac_minus_published_in_published_std": (sac["mean"] - pub_mean) / pub_std,
            "gap_closed_fraction": (sac["mean"] - vracer["mean"]) / gap if gap else None,
            "sac_ends": {k: sum(r[k] for r in mine) / len(mine) for k in ("exit", "collision", "timeout")},
            "sac_mean_episode_length": sum(r["mean_episode_length"] for r in mine) / len(mine),
            "sac_runs_at_budget": sum(r["reached_budget"] for r in mine)}
    (out / "summary.json").write_text(json.dumps({"episodes_budget": FULL_EPISODES, "groups": groups, "runs": rows,
                                                  "vracer_rows": str(VRACER_STUDY.relative_to(ROOT)),
                                                  "provenance": origin}, indent=2) + "\n")
    fig_full(out / "periodic_evaluations.csv", out / "success_vs_episodes.png")
    print(f"wrote {out}/ (runs.csv, summary.json, success_vs_episodes.png, policies/, run_summaries/)")
    return groups


def _ms(values: list[float]) -> dict | None:
    if not values:
        return None
    m, sd = mean_std(values)
    return {"mean": m, "std": sd, "n": len(values)}


def _study_rows() -> list[dict]:
    path = VRACER_STUDY / "runs.csv"
    return list(csv.DictReader(open(path))) if path.exists() else []


def fig_full(sac_curves: Path, path: Path) -> None:
    """Periodic deterministic success (500 episodes) against training episodes: SAC's runs at the full budget
    beside V-RACER's study runs, one panel per swimmer, one line per seed."""
    from envs.navigation.render import pyplot
    from navrl.studies.published_results import PUBLISHED, swimmer_label

    curves = {"SAC": list(csv.DictReader(open(sac_curves))) if sac_curves.exists() else [],
              "V-RACER (study)": list(csv.DictReader(open(VRACER_STUDY / "periodic_evaluations.csv")))
              if (VRACER_STUDY / "periodic_evaluations.csv").exists() else []}
    plt = pyplot()
    fig, axes = plt.subplots(1, len(FULL_SWIMMERS), figsize=(11, 4), sharey=True)
    colours = {"SAC": plt.get_cmap("tab10").colors[1], "V-RACER (study)": plt.get_cmap("tab10").colors[0]}
    for ax, swimmer in zip(axes, FULL_SWIMMERS, strict=True):
        for learner, rows in curves.items():
            prefix = "sac_" if learner == "SAC" else ""
            runs = dict.fromkeys(r["run"] for r in rows if re.fullmatch(rf"{prefix}{swimmer}_seed\d+", r["run"]))
            for i, run in enumerate(runs):
                pts = [(int(r["training_episode"]), 100 * float(r["eval_success_rate"])) for r in rows
                       if r["run"] == run]
                ax.plot(*zip(*pts, strict=True), color=colours[learner], lw=1.1, alpha=0.75,
                        label=learner if i == 0 else None)
        mean, std = PUBLISHED[swimmer]
        ax.axhspan(mean - std, mean + std, color="grey", alpha=0.2, label="published, ± 1 std")
        ax.set(title=swimmer_label(swimmer), xlabel="training episodes")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("deterministic success (%), 500 episodes")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig_curves(curves: list[dict], path: Path) -> None:
    """Periodic deterministic success against wall clock (left) and against episodes (right): one colour per
    learner, one line style per swimmer, one line per seed."""
    from envs.navigation.render import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    colours = dict(zip(RECIPES, plt.get_cmap("tab10").colors, strict=False))
    styles = dict(zip(("velocity", "flow_blind", "vorticity"), ("-", "--", ":"), strict=False))
    labelled = set()
    for run in dict.fromkeys(c["run"] for c in curves):
        cs = [c for c in curves if c["run"] == run]
        learner, swimmer = cs[0]["learner"], cs[0]["swimmer"]
        label = None if (learner, swimmer) in labelled else f"{learner}, {swimmer}"
        labelled.add((learner, swimmer))
        kw = {"color": colours.get(learner), "ls": styles.get(swimmer, "-"), "lw": 1.2, "alpha": 0.8}
        success = [100 * c["eval_success_rate"] for c in cs]
        axes[0].plot([c["wall_seconds"] / 60 for c in cs], success, label=label, **kw)
        axes[1].plot([c["training_episode"] for c in cs], success, **kw)
    axes[0].set(xlabel="wall clock (min, one core)", ylabel="deterministic success (%), 500 episodes")
    axes[1].set(xlabel="training episodes")
    axes[0].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train every (learner, swimmer, seed)")
    run.add_argument("--minutes", type=float, default=30.0, help="wall-clock budget of each run, one core")
    run.add_argument("--learners", nargs="+", choices=tuple(RECIPES), default=list(RECIPES))
    run.add_argument("--swimmers", nargs="+", default=list(SWIMMERS))
    run.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    run.add_argument("--task", default="published")
    run.add_argument("--processes", type=int, default=2, help="runs at once (one core each)")
    run.add_argument("--runs", type=Path, default=ROOT / "runs" / "learners", help="run directories (git-ignored)")
    run.add_argument("recipe_args", nargs=argparse.REMAINDER, help="after --: more arguments for every recipe")
    full = sub.add_parser("full", help="SAC at 20,000 episodes on the blind swimmers, a stack of seeds per swimmer")
    full.add_argument("--swimmers", nargs="+", choices=FULL_SWIMMERS, default=list(FULL_SWIMMERS))
    full.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    full.add_argument("--task", default="published")
    full.add_argument("--processes", type=int, default=2, help="stacks at once (one core each)")
    full.add_argument("--runs", type=Path, default=ROOT / "runs" / "learners_full", help="run directories")
    full.add_argument("recipe_args", nargs=argparse.REMAINDER, help="after --: more arguments for train_sac.py")
    tab = sub.add_parser("table", help="tabulate and plot the finished runs")
    tab.add_argument("--runs", type=Path, default=ROOT / "runs" / "learners")
    tab.add_argument("--full-runs", type=Path, default=ROOT / "runs" / "learners_full",
                     help="the runs of `full` (their table goes to OUT/full_budget/ when any finished)")
    tab.add_argument("--out", type=Path, default=ROOT / "results" / "learners")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before any output is written
    if args.command == "run":
        if args.minutes <= 0 or args.processes < 1:
            p.error("--minutes must be positive and --processes at least 1")
        return train_all(args)
    if args.command == "full":
        return train_full(args)
    return table(args, origin)


if __name__ == "__main__":
    sys.exit(main())
