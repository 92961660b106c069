"""The double-gyre transfer test: naive, the cylinder-trained velocity swimmers unchanged, and swimmers retrained
on the gyre, all on the gyre's common evaluation episodes, beside the published numbers.

    OMP_NUM_THREADS=1 python recipes/reproduce.py --task double_gyre --swimmers velocity --out results/study_gyre
    python recipes/double_gyre.py                                # naive + transfer (+ retrained if trained)
    python recipes/double_gyre.py --episodes 2500 --out /tmp/gyre  # quicker

Transfer: the velocity policies of `--cylinder` (default `results/study_published`, trained on the cylinder wake)
act on the gyre's observations (Δx, Δy, u, v in the gyre's units) as they are, the published version's "applied
unchanged".  Retrained: the velocity policies of `--gyre` (a `reproduce.py --task double_gyre` study), if it exists.
Writes `<out>/double_gyre.json`, `double_gyre.csv` (one row per policy) and `trajectories.png`.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import torch

from envs.navigation import NavigationEnv, task_preset, task_record
from navrl.experiment.config import EVAL_SEED
from navrl.experiment.evaluation import evaluate, evaluation_swimmers
from navrl.experiment.export import load_policy
from navrl.experiment.policies import naive_policy
from navrl.experiment.provenance import provenance
from navrl.studies.figures import fig_trajectories
from navrl.studies.published_results import DOUBLE_GYRE_PUBLISHED, DOUBLE_GYRE_TRANSFER
from navrl.studies.study import mean_std


def velocity_policies(study: Path) -> list[Path]:
    return sorted((study / "policies").glob("velocity_seed*.pt"))


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cylinder", type=Path, default=Path("results/study_published"),
                   help="study whose velocity policies (trained on the cylinder) are transferred")
    p.add_argument("--gyre", type=Path, default=Path("results/study_gyre"),
                   help="study of velocity swimmers trained on the gyre (skipped if absent)")
    p.add_argument("--episodes", type=int, default=12_500, help="evaluation episodes per policy (default %(default)s)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="evaluation seed (default: the common one)")
    p.add_argument("--out", type=Path, default=Path("results/double_gyre"), help="output folder")
    p.add_argument("--settings", action="store_true",
                   help="also the naive heading under other choices of the gyre's unstated numbers (Δt, time limit, "
                        "arrival rule, disks, phase, radius, U_swim): <out>/naive_settings.json, 4,000 episodes a row")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before any output is written
    if args.episodes < 1:
        p.error("--episodes must be positive")
    torch.set_num_threads(args.threads)
    task = task_preset("double_gyre")
    started = time.perf_counter()
    groups = {"transfer": velocity_policies(args.cylinder), "retrained": velocity_policies(args.gyre)}
    if not groups["transfer"]:
        raise SystemExit(f"error: no velocity policies in {args.cylinder}/policies/")
    env = NavigationEnv(evaluation_swimmers(args.episodes), sensors="velocity", config=task)
    naive = evaluate(NavigationEnv(env.batch_size[0], sensors="flow_blind", config=task, flow=env.flow),
                     naive_policy(), args.episodes, seed=args.seed, keep_trajectories=30)
    rows = [{"group": "naive", "policy": "", "success_rate": naive.success_rate, **naive.failure_breakdown()}]
    results = {"naive": [naive]}
    for group, files in groups.items():
        for f in files:
            module, payload = load_policy(f)
            res = evaluate(env, module, args.episodes, seed=args.seed, keep_trajectories=30)
            rows.append({"group": group, "policy": str(f), "trained_on": payload.get("task_name"),
                         "success_rate": res.success_rate, **res.failure_breakdown()})
            results.setdefault(group, []).append(res)
            print(f"{group:10s} {f.name:24s} {100 * res.success_rate:6.2f} %", flush=True)
    published = {"naive": DOUBLE_GYRE_PUBLISHED["naive"], "transfer": DOUBLE_GYRE_TRANSFER,
                 "retrained": DOUBLE_GYRE_PUBLISHED["velocity"]}
    table = {}
    for group, res in results.items():
        m, s = mean_std([100 * r.success_rate for r in res])
        table[group] = {"runs": len(res), "success_mean_percent": m, "success_std_percent": s,
                        "published_mean_percent": published[group][0], "published_std_percent": published[group][1],
                        "difference_in_published_std": (m - published[group][0]) / published[group][1]}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.settings:
        settings = naive_settings(args.seed)
        (args.out / "naive_settings.json").write_text(json.dumps({"rows": settings, "provenance": origin}, indent=2))
    summary = {"task": task_record(task), "episodes_per_policy": args.episodes, "seed": args.seed,
               "command": ["recipes/double_gyre.py", *(sys.argv[1:] if argv is None else argv)],
               "wall_seconds": time.perf_counter() - started, "table": table, "policies": rows, "provenance": origin}
    (args.out / "double_gyre.json").write_text(json.dumps(summary, indent=2))
    with open(args.out / "double_gyre.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["group", "policy", "trained_on", "success_rate", "success", "exit",
                                           "collision", "timeout"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    # the median run of each group, with 30 of its episodes
    shown = {}
    for group, res in results.items():
        med = sorted(res, key=lambda r: r.success_rate)[len(res) // 2]
        shown[group] = (med, f"(median of {len(res)})" if len(res) > 1 else "")
    fig = fig_trajectories(shown, env.flow, task, cols=len(shown), panel=(6.0, 3.6))
    fig.savefig(args.out / "trajectories.png", dpi=110)
    print(f"\n{'policy':10s} {'ours (mean ± std)':>20s} {'published':>14s} {'gap/std':>8s}")
    for group, r in table.items():
        std = "" if r["success_std_percent"] is None else f" ± {r['success_std_percent']:.1f}"
        print(f"{group:10s} {r['success_mean_percent']:13.1f}{std:>7s} % {r['published_mean_percent']:7.1f} ± "
              f"{r['published_std_percent']:.1f} % {r['difference_in_published_std']:+8.1f}")
    print(f"wrote {args.out}/double_gyre.json, double_gyre.csv, trajectories.png")
    return summary


#: the naive sensitivity rows: a label and the `task_preset("double_gyre", ...)` overrides
SETTINGS = [
    ("ours: Δt 0.01, 300 steps (T 3)", {}),
    ("Δt 0.005, T 3", {"dt": 0.005, "max_steps": 600}),
    ("Δt 0.02, T 3", {"dt": 0.02, "max_steps": 150}),
    ("Δt 0.03, T 3", {"dt": 0.03, "max_steps": 100}),
    ("Δt 0.01, T 2", {"max_steps": 200}),
    ("Δt 0.01, T 5", {"max_steps": 500}),
    ("Δt 0.01, T 10", {"max_steps": 1000}),
    ("arrival along the step", {"arrival": "segment"}),
    ("start and target disks swapped", {"start_center": (0.5, 0.5), "target_center": (1.5, 0.5)}),
    ("no random phase", {"random_phase": False}),
    ("success radius L/25", {"success_radius": 0.04}),
    ("U_swim 2 (A, ω follow), Δt 0.005", {"swim_speed": 2.0, "dt": 0.005, "max_steps": 300}),
]


def naive_settings(seed: int, episodes: int = 4000) -> list[dict]:
    """The naive heading's success under each of `SETTINGS`, on the same seed and batch (2,000 swimmers)."""
    rows = []
    for label, overrides in SETTINGS:
        env = NavigationEnv(2000, sensors="flow_blind", config=task_preset("double_gyre", **overrides))
        res = evaluate(env, naive_policy(), episodes, seed=seed, keep_trajectories=0)
        rows.append({"setting": label, "overrides": {k: list(v) if isinstance(v, tuple) else v
                                                     for k, v in overrides.items()},
                     "episodes": episodes, "success_rate": res.success_rate, **res.failure_breakdown()})
        print(f"naive, {label:36s} {100 * res.success_rate:6.2f} %", flush=True)
    return rows


if __name__ == "__main__":
    main()
