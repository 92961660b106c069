"""Success against sensor noise: every trained policy of a study evaluated with Gaussian noise on its flow sensors.

    OMP_NUM_THREADS=1 python recipes/noise_robustness.py results/study_published          # 12,500 episodes per point
    python recipes/noise_robustness.py results/study_published --episodes 2500 --out /tmp/noise   # quicker
    python recipes/noise_robustness.py results/study_published/policies/velocity_seed*.pt results/study_noise0.1 \
        --out results/noise/trained_sigma0.1        # exact-trained against noise-trained velocity swimmers

Arguments are a study folder (its `policies/*.pt`) or policy files.  At each σ (`--sigmas`, default 0, 0.02, 0.05,
0.1, 0.2, 0.5) every policy faces the same common evaluation episodes with noise N(0, (σ s_c)²) on each flow
channel c, s_c = U∞ for u and v and the RMS vorticity for ω (`navrl.studies.noise`).  Writes
`<out>/noise_runs.csv` (one row per policy and σ), `noise_summary.csv` / `.json` (mean ± std over seeds) and
`noise_robustness.png`, and prints the table.  A swimmer trained with noise (`--sensor-noise σ`) is kept apart
from one trained on exact sensors of the same set: its own curve, labelled with its training σ.

``--on fixes`` puts the noise on the position fixes instead, σ in D (Δx, Δy and a ``track`` swimmer's remembered
fix; default levels 0, 0.01, 0.02, 0.05, 0.1, 0.2), every swimmer affected, the flow-blind one too:

    python recipes/noise_robustness.py results/study_track results/study_published/policies/velocity_seed*.pt \
        --on fixes --out results/noise/fixes
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import torch

from navrl.experiment.config import EVAL_SEED
from navrl.experiment.provenance import provenance
from navrl.studies.figures import fig_noise_robustness
from navrl.studies.noise import FIX_NOISE_LEVELS, NOISE_LEVELS, NOISE_TARGETS, noise_sweep, summarize_sweep


def policy_files(sources: list[Path]) -> list[Path]:
    """The policy files named, or found in each study folder's `policies/`."""
    files: list[Path] = []
    for src in sources:
        if src.is_dir():
            found = sorted((src / "policies").glob("*.pt")) or sorted(src.glob("*.pt"))
            if not found:
                raise SystemExit(f"error: no policies in {src}/policies/ or {src}/")
            files += found
        elif src.is_file():
            files.append(src)
        else:
            raise SystemExit(f"error: {src} is neither a policy file nor a study folder")
    return files


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="+", type=Path, help="study folders or policy files")
    p.add_argument("--on", choices=NOISE_TARGETS, default="flow",
                   help="what is noisy: the flow sensors (σ × each channel's scale) or the position fixes (σ in D)")
    p.add_argument("--sigmas", type=float, nargs="+", default=None,
                   help="noise levels σ (default: 0 0.02 0.05 0.1 0.2 0.5 on the flow, 0 0.01 0.02 0.05 0.1 0.2 on "
                        "the fixes)")
    p.add_argument("--episodes", type=int, default=12_500, help="episodes per policy and σ (default %(default)s)")
    p.add_argument("--task", default=None, help="evaluate on this task preset (default: each policy's own)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="evaluation seed (default: the common one)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default <first study>/noise)")
    p.add_argument("--cache", type=Path, default=None,
                   help="keep each measured point here; a rerun reads them back (default <out>/cache)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before any output is written
    if args.sigmas is None:
        args.sigmas = list(FIX_NOISE_LEVELS if args.on == "fixes" else NOISE_LEVELS)
    if args.episodes < 1 or any(s < 0 for s in args.sigmas):
        p.error("--episodes must be positive and --sigmas non-negative")
    files = policy_files(args.sources)
    out = args.out or (args.sources[0] / "noise" if args.sources[0].is_dir() else Path("results/noise"))
    torch.set_num_threads(args.threads)
    task = None
    if args.task:
        from envs.navigation import task_preset

        task = task_preset(args.task)
    t = time.perf_counter()
    rows = noise_sweep(files, sorted(args.sigmas), args.episodes, task=task, seed=args.seed,
                       progress=not args.no_progress, cache=args.cache or out / "cache", on=args.on)
    summary = summarize_sweep(rows)
    wall = time.perf_counter() - t
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "noise_runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "trained_sigma", "seed", "sigma", "success_percent", "episodes", "timeout_percent",
                    "exit_percent", "collision_percent", "policy"])
        for r in rows:
            o = r["outcomes"]
            w.writerow([r["swimmer"], r["trained_sigma"], r["seed"], r["sigma"], f"{100 * r['success_rate']:.3f}",
                        r["episodes"],
                        f"{100 * o['timeout']:.2f}", f"{100 * o['exit']:.2f}", f"{100 * o['collision']:.2f}",
                        r["policy"]])
    with open(out / "noise_summary.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "trained_sigma", "sigma", "runs", "success_mean_percent", "success_std_percent",
                    "mean_curve_monotone", "every_seed_monotone"])
        for r in summary:
            w.writerow([r["swimmer"], r["trained_sigma"], r["sigma"], r["runs"], f"{r['success_mean_percent']:.2f}",
                        "" if r["success_std_percent"] is None else f"{r['success_std_percent']:.2f}",
                        r["mean_curve_monotone"], r["every_seed_monotone"]])
    cached = sum(bool(r.get("from_cache")) for r in rows)  # their time is an earlier run's
    command = ["recipes/noise_robustness.py", *(sys.argv[1:] if argv is None else argv)]
    (out / "noise_summary.json").write_text(json.dumps(
        {"command": command, "noise_on": args.on, "episodes_per_point": args.episodes, "seed": args.seed,
         "wall_seconds": wall,
         "points_read_from_cache": cached,
         "summary": summary, "runs": rows, "provenance": origin}, indent=2))
    folders = ", ".join(dict.fromkeys(str(f.parent) for f in files))  # not every file: a glob can be long
    fig_noise_robustness(summary, f"{args.episodes:,} episodes per point; {len(files)} policies from "
                                  f"{folders}", on=args.on).savefig(
        out / "noise_robustness.png", dpi=110)
    width = max(12, *(len(r["label"]) for r in summary))
    print(f"\n{'swimmer':{width}s} {'sigma':>6s} {'success (mean ± std over seeds)':>32s}  monotone")
    for r in summary:
        std = "" if r["success_std_percent"] is None else f" ± {r['success_std_percent']:.1f}"
        print(f"{r['label']:{width}s} {r['sigma']:6.2f} {r['success_mean_percent']:27.1f}{std:>6s} %  "
              f"{'yes' if r['mean_curve_monotone'] else 'NO'}")
    print(f"wrote {out}/noise_runs.csv, noise_summary.csv, noise_summary.json, noise_robustness.png "
          f"({wall / 60:.1f} min" + (f"; {cached} of {len(rows)} points read from {args.cache or out / 'cache'})"
                                     if cached else ")"))
    return summary


if __name__ == "__main__":
    main()
