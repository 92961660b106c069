"""Evaluate a trained swimmer (or the naive baseline) on a fixed set of random episodes.

    python recipes/evaluate.py runs/velocity_seed0/policy.pt            # 2,500 episodes -> JSON + PNG beside it
    python recipes/evaluate.py runs/velocity_seed0/policy.pt --out runs/eval   # the two files into runs/eval/
    python recipes/evaluate.py runs/velocity_seed0/policy.pt --no-write        # print only
    python recipes/evaluate.py --policy naive --episodes 12500 --out runs/naive   # the letter's naive baseline
    python recipes/evaluate.py --policy naive --episodes 12500 --task published   # success within D/6
    python recipes/evaluate.py CHECKPOINT --json out.json --png paths.png      # files of your choosing

Prints success rate, how the failures ended (which edge each exit crosses and where along it, where timed-out
swimmers loop) and trip-time statistics; writes a JSON summary (with the same under "ends", and the command, commit
and clean tree it came from: `navrl.experiment.provenance`) and a PNG of example trajectories over the vorticity
field: `<policy stem>_evaluation.json` and `<policy stem>_trajectories.png` next to the policy file (e.g.
`runs/velocity_seed0/policy_evaluation.json`), or in `--out`; `--json` / `--png` name either file, `--no-write`
writes neither.  The naive policy has no file to sit beside: its outputs need `--out` (or `--json` / `--png`).
The evaluation seed is fixed (distinct from training seeds), so every policy faces the same episodes. A trained
policy is evaluated on the task it was trained on unless `--task` names another; the summary says which.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from envs.navigation import ARRIVAL_RULES, TASKS, NavigationEnv, sensor_set_names, task_preset, task_record
from navrl.experiment.checkpoint import CheckpointError
from navrl.experiment.evaluation import evaluate, evaluation_swimmers
from navrl.experiment.export import env_for, load_policy, task_config
from navrl.experiment.figures import plot_evaluation
from navrl.experiment.policies import naive_policy
from navrl.experiment.provenance import provenance

EVAL_SEED = 20_210_412


def print_ends(ends: dict) -> None:
    """Where the failures ended: exits by edge (and where along it), timeouts by where they loop."""
    print("where the failures end:")
    for name, e in ends.items():
        if not e["fraction"]:
            continue
        if name == "timeout":
            x, y = e["loop_centre_x_p10_p50_p90"], e["loop_centre_y_p10_p50_p90"]
            print(f"  {name:16s} {e['fraction']:7.2%}  loop centre x {x[1]:.2f} [{x[0]:.2f}, {x[2]:.2f}], "
                  f"y {y[1]:.2f} [{y[0]:.2f}, {y[2]:.2f}] (median [10 %, 90 %])")
        else:
            a = e["along_edge_p10_p50_p90"]
            print(f"  {name:16s} {e['fraction']:7.2%}  crossing at {e['along']} = {a[1]:.2f} [{a[0]:.2f}, {a[2]:.2f}]")


def output_paths(args: argparse.Namespace) -> tuple[Path | None, Path | None, str]:
    """Where the summary and the figure go (None: not written) and, if a default file is not written, why.

    ``--json`` / ``--png`` name a file each; otherwise ``<stem>_evaluation.json`` and ``<stem>_trajectories.png``
    go into ``--out``, else beside the policy file when its folder is writable (a read-only checkout or a shared
    folder of policies is evaluated all the same, with a word on where to write instead)."""
    json_path, png_path = args.json, args.png
    if args.no_write or (json_path is not None and png_path is not None):
        return json_path, png_path, ""
    if args.policy == "naive" or not args.checkpoint:
        stem, folder = "naive", args.out
    else:
        stem, folder = Path(args.checkpoint).stem, args.out or Path(args.checkpoint).parent
    nothing = "no other file written" if json_path or png_path else "no files written"
    if folder is None:
        return json_path, png_path, f"{nothing}: pass --out DIR for naive_evaluation.json and naive_trajectories.png"
    if args.out is None and not os.access(folder, os.W_OK):
        return json_path, png_path, (f"{nothing}: {folder} is not writable; pass --out DIR (or --json / --png) to "
                                     "write the summary and the figure elsewhere")
    return (json_path or folder / f"{stem}_evaluation.json", png_path or folder / f"{stem}_trajectories.png", "")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", nargs="?", help="exported policy file or training checkpoint")
    p.add_argument("--policy", choices=["checkpoint", "naive"], default="checkpoint",
                   help="what to evaluate (default: the checkpoint)")
    p.add_argument("--sensors", default="flow_blind", choices=sensor_set_names(),
                   help="sensor set for --policy naive (irrelevant to its heading)")
    p.add_argument("--episodes", type=int, default=2500, help="number of episodes (default %(default)s)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="evaluation seed (default %(default)s)")
    p.add_argument("--task", choices=tuple(TASKS), default=None,
                   help="task preset (default: the policy's own task; letter for --policy naive)")
    p.add_argument("--flow", default=None, help="evaluate in another flow: a name (cylinder_re400, double_gyre) or a "
                                                "navrl HDF5 dataset, e.g. a wake at another Re (default: the task's)")
    p.add_argument("--arrival", choices=ARRIVAL_RULES, default=None,
                   help="how arrival is judged: step_end (the position after each step) or segment (anywhere along "
                        "the step); default: the task's own")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for <stem>_evaluation.json and <stem>_trajectories.png (default: the policy's own "
                        "folder, if writable)")
    p.add_argument("--json", type=Path, default=None, help="write the summary here (instead of the default name)")
    p.add_argument("--png", type=Path, default=None, help="write the trajectories figure here (instead of the "
                                                           "default name)")
    p.add_argument("--no-write", action="store_true", help="write no file, print only (--json / --png still write)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before any file is written
    if args.threads:
        torch.set_num_threads(args.threads)

    batch = evaluation_swimmers(args.episodes)  # the episodes depend only on --seed and --episodes
    payload = None
    if args.policy == "naive":
        policy, name = naive_policy(), "naive"
    else:
        if not args.checkpoint:
            p.error("give a CHECKPOINT, or --policy naive")
        try:
            policy, payload = load_policy(args.checkpoint, device=args.device)
        except (FileNotFoundError, CheckpointError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        name = f"{payload['sensors']} ({args.checkpoint})"
    # the task: the named preset, else the policy's own (the letter's for the naive heading); then --arrival
    config = task_preset(args.task) if args.task else task_config(payload) if payload else task_preset("letter")
    if args.arrival:
        config = replace(config, arrival=args.arrival)
    if payload is None:
        env = NavigationEnv(batch, sensors=args.sensors, device=args.device, config=config, flow=args.flow)
    else:
        env = env_for(payload, batch, device=args.device, config=config, flow=args.flow)

    start = time.perf_counter()
    result = evaluate(env, policy, args.episodes, seed=args.seed, progress=True)
    wall = time.perf_counter() - start
    summary = {"policy": name, "task": task_record(env.config), "flow": args.flow or env.config.flow,
               "wall_seconds": wall, **result.summary(), "provenance": origin}

    print(f"policy: {name}")
    print(f"task: {summary['task']['name']} (success within {env.config.success_radius:.4g} "
          f"{env.config.length_unit}), flow {args.flow or env.config.flow}")
    print(f"episodes: {result.episodes} (seed {args.seed}), {wall:.1f} s")
    print(f"success rate: {result.success_rate:.2%}")
    for k, v in result.failure_breakdown().items():
        print(f"  {k:10s} {v:7.2%}")
    print_ends(result.ends())
    tt = result.trip_time_stats()
    print("trip time of successes (D/U∞): mean {mean:.2f} ± {std:.2f}, median {median:.2f}, "
          "10-90 % [{p10:.2f}, {p90:.2f}]".format(**tt))
    json_path, png_path, why_not = output_paths(args)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(summary, indent=2))
        print(f"summary: {json_path}")
    if png_path is not None:
        fig = plot_evaluation(result, env.flow, env.config, title=f"{name}: success {result.success_rate:.1%}")
        png_path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png_path, dpi=110)
        print(f"figure: {png_path}")
    if why_not:
        print(why_not)
    return 0


if __name__ == "__main__":
    sys.exit(main())
