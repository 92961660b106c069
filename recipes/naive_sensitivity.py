"""Naive success under every way of judging arrival: radius, end of step vs along the step, time limit, area.

    python recipes/naive_sensitivity.py                                   # 12,500 episodes per row, ~30 s
    python recipes/naive_sensitivity.py --episodes 2500 --out /tmp/naive  # quicker

Evaluation only (no training): the naive heading atan2(Δy, Δx) on the common evaluation episodes, once per task
variant (`navrl.studies.sensitivity`).  Writes `<out>/naive_sensitivity.json`, `.csv` and `.png` and prints the
table.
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
from navrl.studies.figures import fig_naive_sensitivity
from navrl.studies.published_results import LETTER, PUBLISHED
from navrl.studies.sensitivity import naive_sensitivity, sensitivity_variants


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=12_500, help="episodes per row (default %(default)s)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="evaluation seed (default: the common one)")
    p.add_argument("--out", type=Path, default=Path("results/naive_sensitivity"), help="output folder")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before any output is written
    if args.episodes < 1:
        p.error("--episodes must be positive")
    torch.set_num_threads(args.threads)
    t = time.perf_counter()
    rows = naive_sensitivity(args.episodes, args.seed, variants=sensitivity_variants(), progress=not args.no_progress)
    wall = time.perf_counter() - t
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "naive_sensitivity.json").write_text(json.dumps(
        {"episodes_per_row": args.episodes, "seed": args.seed, "wall_seconds": wall, "rows": rows,
         "command": ["recipes/naive_sensitivity.py", *(sys.argv[1:] if argv is None else argv)],
         "provenance": origin}, indent=2))
    with open(args.out / "naive_sensitivity.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["factor", "variant", "success_percent", "successes", "episodes", "exit_percent",
                    "collision_percent", "timeout_percent"])
        for r in rows:
            o = r["outcomes"]
            w.writerow([r["factor"], r["label"], f"{100 * r['success_rate']:.3f}", r["successes"], r["episodes"],
                        f"{100 * o['exit']:.2f}", f"{100 * o['collision']:.2f}", f"{100 * o['timeout']:.2f}"])
    fig = fig_naive_sensitivity(rows)
    fig.savefig(args.out / "naive_sensitivity.png", dpi=110)
    print(f"\n{'factor':18s} {'variant':58s} {'success':>9s} {'timeout':>8s}")
    for r in rows:
        timeout = 100 * r["outcomes"]["timeout"]
        print(f"{r['factor']:18s} {r['label']:58s} {100 * r['success_rate']:8.2f}% {timeout:7.2f}%")
    (mean, std), letter = PUBLISHED["naive"], LETTER["naive"][0]
    print(f"published {mean} ± {std} %, letter {letter} %; {wall:.0f} s; wrote {args.out}/")
    return rows


if __name__ == "__main__":
    main()
