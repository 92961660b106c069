"""Compare training runs from their TensorBoard event files, e.g. the defaults against `--letter-vracer`.

    python recipes/plot_runs.py default=runs/tensorboard/velocity_seed0 paper=runs/tensorboard/velocity_paper \
        --out curves.png [--tags train/success_rate_avg201 eval/success_rate]
"""

from __future__ import annotations

import argparse

from navrl.studies.figures import plot_learning_curves


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="LABEL=TENSORBOARD_RUN_DIR")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--tags", nargs="+", default=["train/success_rate_avg201", "eval/success_rate"])
    args = p.parse_args(argv)
    runs = {}
    for item in args.runs:
        label, sep, path = item.partition("=")
        if not sep:
            p.error(f"{item!r}: give runs as LABEL=DIR")
        runs[label] = path
    plot_learning_curves(runs, tuple(args.tags)).savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
