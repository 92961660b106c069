"""Run the study's ablations and tabulate them against the baseline study (`navrl.studies.ablations`).

    python recipes/ablations.py list                                  # the ablations and what each changes
    OMP_NUM_THREADS=1 python recipes/ablations.py run flow_blind_paper   # 5 seeds -> results/ablations/<name>/
    python recipes/ablations.py run flow_blind_large_area --wake-threads 2 -- --seeds 2 --processes 2 --threads 1
    python recipes/ablations.py table                                 # every finished ablation vs its baseline
    python recipes/ablations.py wakes                                 # success against Re, the four swimmers
    python recipes/ablations.py status [NAME ...]                     # where unfinished ones stand, seed by seed

`run` is `recipes/reproduce.py` on the ablation's swimmer with its change (extra arguments after `--` go to
reproduce.py, e.g. `-- --resume` or `-- --processes 1`); the baseline of an ablation on task T is
`results/study_<T>/`.  `table` writes `results/ablations/ablations.csv`, `summary.json` and
`figures/ablation_curves.png`, and prints the table as Markdown.  A flow ablation (e.g. `flow_blind_tall_domain`)
first generates its wake with our solver into the wake cache (`~/.cache/navrl/wakes/`, or `$NAVRL_WAKES`;
resumable; `envs.flow.wakes`), then trains and evaluates on it, naming the wake by its name
(`cylinder_re400_n32_d-8_22_16`) in every record.
`wakes` gathers the wake's share (`navrl.studies.ablations.wake_share`: the Re = 100 and 200 ablations, the study,
the Reynolds family's velocity results and `results/reynolds/middle_rows/`, the study's flow-blind and vorticity
policies unchanged on the other wakes) into `results/ablations/wake_share.csv`, `.json` and
`figures/wake_share.png`, and prints it as Markdown.  `status` says where training ablations stand from their
files alone (the wake's solver checkpoint, each seed's training checkpoint and its last periodic evaluation), for
one trained over several sittings: by default every one with a seed begun and not in its landed row.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from navrl.experiment.child_processes import run_child
from navrl.experiment.provenance import provenance
from navrl.studies.ablations import (
    ABLATIONS,
    WAKE_SHARE_RE,
    ablation_status,
    compare,
    evaluate_ablation,
    evaluation_curves,
    wake_share,
)
from navrl.studies.figures import fig_ablation_curves, fig_wake_share
from navrl.studies.published_results import PUBLISHED, swimmer_label

ROOT = Path(__file__).resolve().parents[1]
#: where a flow ablation's wake is generated: None for the wake cache (`envs.flow.wakes.wake_cache`)
WAKES: Path | None = None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the ablations")
    run = sub.add_parser("run", help="train and evaluate one ablation (5 seeds)")
    run.add_argument("name", choices=sorted(ABLATIONS))
    run.add_argument("--wake-threads", type=int, default=1, metavar="N",
                     help="threads of the solver that generates a flow ablation's wake (default 1: one core, as "
                          "beside another job; 2 on an otherwise idle 2-core machine)")
    run.epilog = "Arguments after -- (or any this command does not know) go to reproduce.py, e.g. -- --resume."
    table = sub.add_parser("table", help="tabulate the finished ablations against their baselines")
    table.add_argument("--results", type=Path, default=ROOT / "results", help="where studies and ablations live")
    wakes = sub.add_parser("wakes", help="the wake's share: success against Re for the four swimmers")
    wakes.add_argument("--results", type=Path, default=ROOT / "results", help="where studies and ablations live")
    status = sub.add_parser("status", help="where training ablations stand: wake, seeds, landed")
    status.add_argument("names", nargs="*", metavar="NAME", help="ablations (default: every one begun, not landed)")
    status.add_argument("--results", type=Path, default=ROOT / "results", help="where studies and ablations live")
    status.add_argument("--wakes", type=Path, default=WAKES, help="where flow ablations' wakes are generated "
                        "(default: the wake cache, ~/.cache/navrl/wakes or $NAVRL_WAKES)")
    given = argv
    argv = sys.argv[1:] if argv is None else list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    head, tail = argv[:cut], argv[cut + 1:]  # after --: reproduce.py's arguments
    args, unknown = p.parse_known_args(head)
    if unknown and args.command != "run":
        p.error(f"unrecognized arguments: {' '.join(unknown)}")
    # where the summaries written here come from, taken before any is written (a training ablation's is its
    # reproduce.py study's own)
    writes = args.command in ("table", "wakes") or (args.command == "run" and not ABLATIONS[args.name].trains)
    origin = provenance(given, script=__file__) if writes else {}

    if args.command == "list":
        for a in ABLATIONS.values():
            print(f"{a.name:24s} {a.swimmer:11s} {a.task:10s} {a.what}")
        return 0
    if args.command == "status":
        return print_status(args.names, args.results, args.wakes)
    if args.command == "run":
        a = ABLATIONS[args.name]
        if not a.trains:  # evaluation only: the baseline study's policies on the changed task
            rows = evaluate_ablation(a, ROOT / "results" / f"study_{a.task}", ROOT / "results" / "ablations" / a.name,
                                     data_dir=WAKES, origin=origin)
            for r in rows:
                print(f"{a.swimmer} seed {r['seed']}: {100 * r['success_rate']:.2f} %")
            return 0
        extra = [*unknown, *tail]
        if args.wake_threads < 1:
            p.error(f"--wake-threads must be at least 1, got {args.wake_threads}")
        if a.wake is not None:  # a flow ablation: its wake first (our solver, resumable; 20-90 min on one core)
            a.flow_path(WAKES, generate=True, threads=args.wake_threads)
        cmd = [sys.executable, "recipes/reproduce.py", *a.command(Path("results") / "ablations" / a.name), *extra]
        print(" ".join(cmd[1:]), flush=True)
        # the study's own script, with this ablation's arguments, from the repository root: its records then name
        # the files relative to it (and the wake by its name), not where this checkout is
        # a Ctrl-C reaches the study itself, which saves its checkpoints; this process only waits for it
        return run_child(cmd, cwd=ROOT)

    if args.command == "wakes":
        return wake_table(args.results, origin)
    out = args.results / "ablations"
    rows, panels = [], []
    for a in ABLATIONS.values():
        folder, baseline = out / a.name, args.results / f"study_{a.task}"
        if not (folder / "runs.csv").exists():
            continue
        row = compare(a, folder, baseline)
        rows.append(row)
        if a.trains:  # evaluation-only ablations trained nothing: no curves to draw
            panels.append((row, evaluation_curves(folder, a.swimmer), evaluation_curves(baseline, a.swimmer)))
    if not rows:
        print(f"no finished ablation under {out}/ (run one: python recipes/ablations.py run NAME)")
        return 1
    (out / "figures").mkdir(parents=True, exist_ok=True)
    if panels:
        fig_ablation_curves(panels).savefig(out / "figures" / "ablation_curves.png", dpi=110)
    (out / "summary.json").write_text(json.dumps({"rows": rows, "provenance": origin}, indent=2))
    keys = ["name", "swimmer", "task", "what", "runs", "success_mean_percent", "success_std_percent",
            "baseline_mean_percent", "baseline_std_percent", "difference_in_baseline_std",
            "published_mean_percent", "difference_in_published_std", "gap_share",
            "peak_to_final_drop_points", "baseline_peak_to_final_drop_points", "exit_percent", "timeout_percent",
            "training_episode_length", "baseline_exit_percent", "baseline_timeout_percent",
            "baseline_training_episode_length"]
    with open(out / "ablations.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    print("| ablation | what changed | ours (5 seeds) | baseline | difference (baseline std) | against published "
          "(published std) | share of the gap closed | fall from peak (points, ours / baseline) | exits / timeouts "
          "| training episode length |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        diff = "n/a" if r["difference_in_baseline_std"] is None else f"{r['difference_in_baseline_std']:+.1f}"
        pub = "n/a" if r["difference_in_published_std"] is None else f"{r['difference_in_published_std']:+.1f}"
        gap = "n/a" if r["gap_share"] is None else f"{100 * r['gap_share']:+.0f} %"
        fall = ("n/a" if r["peak_to_final_drop_points"] is None else
                f"{r['peak_to_final_drop_points']:.1f} / {r['baseline_peak_to_final_drop_points']:.1f}")
        seeds = "" if r["runs"] == 5 else f" ({r['runs']} seeds so far)"  # a row trained a few seeds a sitting
        print(f"| {r['name']} | {r['what']} | {r['success_mean_percent']:.1f} ± {r['success_std_percent'] or 0:.1f} %"
              f"{seeds} | {r['baseline_mean_percent']:.1f} ± {r['baseline_std_percent'] or 0:.1f} % | {diff} "
              f"| {pub} | {gap} | {fall} | " + ("n/a" if r["exit_percent"] is None else
                                                f"{r['exit_percent']:.0f} / {r['timeout_percent']:.0f} %")
              + " | " + ("n/a |" if r["training_episode_length"] is None else f"{r['training_episode_length']:.0f} |"))
    print(f"wrote {out}/ablations.csv, summary.json, figures/ablation_curves.png")
    return 0


def print_status(names: list[str], results: Path, wakes: Path) -> int:
    """Print `ablation_status` for the named ablations, or for every training ablation with a seed begun and not in
    its landed row (a row landed at 2 seeds whose seeds 2-4 train, or have finished and wait to be landed)."""
    unknown = [n for n in names if n not in ABLATIONS]
    if unknown:
        print(f"unknown ablation(s): {', '.join(unknown)} (see: python recipes/ablations.py list)", file=sys.stderr)
        return 2
    chosen = [ABLATIONS[n] for n in names] or [a for a in ABLATIONS.values() if a.trains]
    shown = 0
    for a in chosen:
        st = ablation_status(a, results, wakes)
        wake_begun = st["wake"] not in (None, "not started") and not st["landed"]
        unlanded = [k for k, v in st["runs"].items() if v != "not started" and k not in (st["landed"] or [])]
        if not names and not (wake_begun or unlanded):  # not begun, or every seed begun is in the landed row
            continue
        runs = "; ".join(f"seed {k}: {v}" for k, v in st["runs"].items())
        landed = st["landed"]
        print(f"{a.name}: " + (f"landed (seeds {', '.join(map(str, landed))})" if landed else "not landed")
              + (f"; wake {st['wake']}" if st["wake"] is not None else "") + f"; {runs}")
        shown += 1
    if not shown:
        print("no training ablation under way (every seed begun is in its landed row)")
    return 0


def wake_table(results: Path, origin: dict) -> int:
    """Write and print the wake's share (`wake_share`): one line per swimmer and training, one column per Re."""
    rows = wake_share(results)
    if not any(r["trained_on"] == "same" and r["re"] != 400.0 for r in rows):
        print(f"no Re = 100 or 200 ablation under {results}/ablations/ yet "
              "(run one: python recipes/ablations.py run flow_blind_re100)")
        return 1
    out = results / "ablations"
    (out / "figures").mkdir(parents=True, exist_ok=True)
    fig_wake_share(rows).savefig(out / "figures" / "wake_share.png", dpi=110)
    (out / "wake_share.json").write_text(json.dumps({"rows": rows, "provenance": origin}, indent=2))
    keys = ["swimmer", "trained_on", "re", "runs", "success_mean_percent", "success_std_percent", "per_seed_percent"]
    with open(out / "wake_share.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows({**r, "per_seed_percent": " ".join(f"{v:.2f}" for v in r["per_seed_percent"])}
                         for r in rows)
    how = {"none": "no training", "same": "trained on the wake it swims", "400": "trained at Re = 400",
           "200": "trained at Re = 200", "100": "trained at Re = 100", "100+200+400": "trained on all three"}
    print("| swimmer | training | " + " | ".join(f"Re = {re:g}" for re in WAKE_SHARE_RE) + " | published (Re = 400) |")
    print("|---|---|" + "---|" * (len(WAKE_SHARE_RE) + 1))
    for key in dict.fromkeys((r["swimmer"], r["trained_on"]) for r in rows):
        cells = []
        for re in WAKE_SHARE_RE:
            wanted = (key[0], "same" if key[1] == f"{re:g}" else key[1], re)  # trained there: its study/ablation
            r = next((r for r in rows if (r["swimmer"], r["trained_on"], r["re"]) == wanted), None)
            cells.append("" if r is None else f"{r['success_mean_percent']:.1f}" + (
                f" ± {r['success_std_percent']:.1f}" if r["success_std_percent"] is not None else "") + " %" + (
                f" ({r['runs']} seeds)" if r["trained_on"] == "same" and r["re"] != 400.0 and r["runs"] != 5 else ""))
        m, s = PUBLISHED[key[0]]
        print(f"| {swimmer_label(key[0])} | {how.get(key[1], key[1])} | " + " | ".join(cells) +
              f" | {m:.1f} ± {s:.1f} % |")
    print(f"wrote {out}/wake_share.csv, wake_share.json, figures/wake_share.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
