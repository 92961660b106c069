"""A family of wakes (Re = 100, 200, 400, 1000): generate and validate them, and swim trained policies through each.

    python recipes/reynolds_family.py validate                      # generate what is missing (CFD, ~10+ min per Re
                                                                    # on 2 cores), validate every wake
    python recipes/reynolds_family.py evaluate results/study_published/policies/velocity_seed*.pt
    python recipes/reynolds_family.py validate --re 200 --domain -8 22 16    # twice as tall (blockage 3.1 %)
    python recipes/reynolds_family.py evaluate POLICIES --wake runs/wakes/re100_d32.h5 cylinder_re400   # given files
    OMP_NUM_THREADS=1 python recipes/reproduce.py --task published --swimmers velocity --out results/study_mixed_re \\
        --flow runs/wakes/re100_d32.h5,runs/wakes/re200_d32.h5,cylinder_re400   # one policy over the family

Wakes other than the shipped Re = 400 are written to `--data-dir` (default `runs/wakes/`, git-ignored) by our solver
(`navrl.experiment.reynolds`); a generation that stops resumes from its checkpoint when rerun. `validate` writes
`<out>/validation.json`; `evaluate` runs each policy unchanged on each wake (2,500 episodes each by default, the
common evaluation seed) and writes `<out>/success_vs_re.csv`, `.json` and `.png`.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

from navrl.experiment.reynolds import WAKE_FAMILY, ensure_wake, success_by_wake, validate_wake, wakes_from_files
from navrl.experiment.study import mean_std


def wakes(args: argparse.Namespace) -> dict[float, Path]:
    if args.wake:  # explicit files (e.g. the wakes a mixture was trained on), each one's Re read from the file
        try:
            return wakes_from_files(args.wake)
        except ValueError as err:
            sys.exit(f"error: {err}")
    out = {}
    for re in args.re:
        try:
            out[re] = ensure_wake(re, args.data_dir, args.diameter_cells, args.threads, args.domain)
        except RuntimeError as err:
            print(f"error: {err}", file=sys.stderr)
    return out


def trained_label(swimmer: str, trained_on) -> str:
    if not trained_on:
        return f"{swimmer} (trained on another flow)"
    if len(trained_on) == 1:
        return f"{swimmer} (trained at Re = {trained_on[0]:g})"
    return f"{swimmer} (trained on Re = {', '.join(f'{re:g}' for re in trained_on)}, one per episode)"


def fig_success_vs_re(rows: list[dict]):
    """Success against the wake's Re: one curve per (swimmer, training flow), mean ± std over seeds, seeds as dots."""
    from envs.navigation.render import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    def group(r: dict) -> tuple:  # None: trained on a flow that is not a cylinder wake (labelled as such)
        return r["swimmer"], None if r["trained_on"] is None else tuple(r["trained_on"])

    for i, (swimmer, trained_on) in enumerate(dict.fromkeys(map(group, rows))):
        mine = [r for r in rows if group(r) == (swimmer, trained_on)]
        res = sorted({r["re"] for r in mine})
        stats = [mean_std([100 * r["success_rate"] for r in mine if r["re"] == re]) for re in res]
        c = plt.get_cmap("tab10").colors[i]
        for r in mine:
            ax.plot(r["re"], 100 * r["success_rate"], ".", color=c, alpha=0.5)
        ax.errorbar(res, [m for m, _ in stats], yerr=[s or 0 for _, s in stats], fmt="o-", color=c, capsize=4,
                    label=trained_label(swimmer, trained_on))
    ax.set_xscale("log")
    ax.minorticks_off()  # only the Re measured are labelled
    ax.set_xticks(sorted({r["re"] for r in rows}), [f"{re:g}" for re in sorted({r["re"] for r in rows})])
    ax.axvline(400, color="0.6", ls=":", lw=0.8)
    ax.set_xlabel("Reynolds number of the wake swum through")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 101)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("validate", "evaluate"))
    p.add_argument("policies", nargs="*", type=Path, help="evaluate: policy files")
    p.add_argument("--re", type=float, nargs="+", default=list(WAKE_FAMILY), help="Reynolds numbers")
    p.add_argument("--diameter-cells", type=int, default=32, help="solver cells per D (default %(default)s)")
    p.add_argument("--domain", type=float, nargs=3, default=None, metavar=("X_MIN", "X_MAX", "HALF_HEIGHT"),
                   help="the solver's domain in D, e.g. a taller one to measure blockage (default: the solver's)")
    p.add_argument("--wake", nargs="+", default=None, metavar="FILE",
                   help="these wake files instead of --re/--domain (each one's Re read from the file; "
                        "cylinder_re400 is the shipped wake), e.g. the wakes a mixture was trained on")
    p.add_argument("--data-dir", type=Path, default=Path("runs/wakes"), help="where generated wakes go")
    p.add_argument("--episodes", type=int, default=2500, help="evaluate: episodes per policy and Re")
    p.add_argument("--task", default=None, help="evaluate: task preset (default: each policy's own)")
    p.add_argument("--threads", type=int, default=None, help="solver threads (default: all cores)")
    p.add_argument("--out", type=Path, default=Path("results/reynolds"), help="output folder")
    args = p.parse_args(argv)
    found = wakes(args)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.command == "validate":
        report = {f"{re:g}": validate_wake(path) for re, path in found.items()}
        missing = [] if args.wake else [f"{re:g}" for re in args.re if re not in found]
        (args.out / "validation.json").write_text(json.dumps({"wakes": report, "not_generated": missing}, indent=2))
        print(f"\n{'Re':>6s} {'St':>8s} {'St ref':>8s} {'C_d':>7s} {'C_l':>7s}  checks")
        for re, v in report.items():
            r = v["results"]
            failed = [c["quantity"] for c in v["checks"] if c["passed"] is False]
            print(f"{re:>6s} {r.get('strouhal', np.nan):8.4f} {r.get('strouhal_reference', np.nan):8.4f} "
                  f"{r.get('cd_mean', np.nan):7.3f} {r.get('cl_amplitude', np.nan):7.3f}  "
                  f"{'ok' if v['ok'] else 'FAIL: ' + ', '.join(failed)}")
        print(f"wrote {args.out}/validation.json" + (f"; not generated: Re {', '.join(missing)}" if missing else ""))
        return 0 if not missing and all(v["ok"] for v in report.values()) else 1
    if not args.policies:
        p.error("evaluate needs policy files")
    torch.set_num_threads(1)
    task = None
    if args.task:
        from envs.navigation import task_preset

        task = task_preset(args.task)
    rows = success_by_wake(args.policies, found, args.episodes, task=task)
    with open(args.out / "success_vs_re.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "seed", "trained_on_re", "re", "success_percent", "episodes", "flow"])
        for r in rows:
            trained = "+".join(f"{re:g}" for re in r["trained_on"]) if r["trained_on"] else "other"
            w.writerow([r["swimmer"], r["seed"], trained, r["re"], f"{100 * r['success_rate']:.3f}", r["episodes"],
                        r["flow"]])
    command = ["recipes/reynolds_family.py", *(sys.argv[1:] if argv is None else argv)]
    (args.out / "success_vs_re.json").write_text(json.dumps({"command": command, "rows": rows}, indent=2))
    fig_success_vs_re(rows).savefig(args.out / "success_vs_re.png", dpi=110)
    print(f"wrote {args.out}/success_vs_re.csv, .json, .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
