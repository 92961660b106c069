"""Judge a trained swimmer against the time-optimal planner on every evaluation episode.

    python recipes/compare_optimal.py runs/velocity_seed0/policy.pt                 # 500 episodes over 10 targets
    python recipes/compare_optimal.py CHECKPOINT --episodes 1000 --targets 20 --cache runs/planner_cache

For K targets drawn from the target disk, one backward Hamilton–Jacobi solve each gives T_opt for every start and
phase (continuous time, full flow knowledge). The RL policy and the planner's oracle (its optimal feedback heading)
then swim the same episodes through the same environment (Euler, Δt = 0.3). Prints the distribution of
T_RL / T_opt and T_oracle / T_opt over the episodes both reach, T_RL / T_oracle (same dynamics), and the episodes
RL fails but the oracle reaches; draws the letter's Fig. 5 view for a short, a medium and a long trip.  The episodes
and the planner's end constraint follow the policy's own task (`--task` to choose another): D/12 for the letter's,
D/6 for the published one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from envs.navigation import TASKS, task_record
from navrl.experiment.checkpoint import CheckpointError
from navrl.experiment.evaluation import evaluate, evaluation_swimmers
from navrl.experiment.export import env_for, load_policy
from navrl.experiment.provenance import provenance
from navrl.planning import oracle_policy, sample_episodes
from navrl.planning.evaluate import solve_targets, t_opt
from navrl.planning.wake import default_spacing
from navrl.studies.figures import fig_rl_vs_optimal

COMPARE_SEED = 5_150_000


def quantiles(x: torch.Tensor) -> dict[str, float]:
    if x.numel() == 0:
        return {"n": 0, "median": math.nan, "p10": math.nan, "p90": math.nan, "mean": math.nan}
    q = torch.quantile(x.double(), torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64))
    return {"n": int(x.numel()), "p10": float(q[0]), "median": float(q[1]), "p90": float(q[2]),
            "mean": float(x.double().mean())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="exported policy file or training checkpoint")
    ap.add_argument("--episodes", type=int, default=500, help="episodes in all (≥ 500 for docs/planner.md)")
    ap.add_argument("--targets", type=int, default=10, help="targets drawn from the target disk, one solve each")
    ap.add_argument("--seed", type=int, default=COMPARE_SEED, help="episode seed")
    ap.add_argument("--spacing", type=float, default=None,
                    help="planner grid spacing (default: the task's: 1/16 D on the wake, L/192 on the gyre)")
    ap.add_argument("--cache", type=Path, default=Path("runs/planner_cache"), help="keep solves here between runs")
    ap.add_argument("--out", type=Path, default=Path("results/optimal"), help="JSON and figure go here")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--task", choices=tuple(TASKS), default=None, help="task preset (default: the policy's own)")
    ap.add_argument("--flow", default=None, help="another flow (a name or a navrl HDF5 wake; default: the task's)")
    args = ap.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before any output is written
    torch.set_num_threads(args.threads)
    try:
        policy, payload = load_policy(args.checkpoint, device=args.device)
    except (FileNotFoundError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    per_target = math.ceil(args.episodes / args.targets)
    n = per_target * args.targets
    env = env_for(payload, evaluation_swimmers(n), device=args.device, task=args.task, flow=args.flow)
    task = env.config
    flow = env.flow
    eps = sample_episodes(args.targets, per_target, flow.shedding_period, args.seed, config=task)
    start = time.perf_counter()
    plans = solve_targets(flow, eps["targets"], args.cache, config=task, spacing=args.spacing or default_spacing(task))
    solve_s = time.perf_counter() - start
    topt = t_opt(plans, eps)
    finite = torch.isfinite(topt)

    fixed = {"start": eps["start"], "target": eps["target"], "start_time": eps["phase"]}
    rl = evaluate(env, policy, n, seed=args.seed, fixed=fixed, keep_trajectories=n)
    oracle_pi = oracle_policy(plans, flow, dt=task.dt, capture_dt=task.dt)  # its Euler steps are the task's
    oracle = evaluate(env, oracle_pi, n, seed=args.seed, fixed=fixed, keep_trajectories=n)
    both = rl.success & oracle.success & finite
    rl_only_fail = ~rl.success & oracle.success & finite
    res = {
        "checkpoint": str(args.checkpoint), "sensors": payload["sensors"], "task": task_record(task),
        "episodes": n, "targets": args.targets,
        "seed": args.seed, "solve_seconds": solve_s, "finite_t_opt": int(finite.sum()),
        "rl_success_rate": float(rl.success[finite].float().mean()),
        "oracle_success_rate": float(oracle.success[finite].float().mean()),
        "rl_fails_oracle_reaches": int(rl_only_fail.sum()),
        "t_opt": quantiles(topt[finite]),
        "rl_over_t_opt": quantiles(rl.trip_time[both] / topt[both]),
        "oracle_over_t_opt": quantiles(oracle.trip_time[both] / topt[both]),
        "rl_over_oracle": quantiles(rl.trip_time[both] / oracle.trip_time[both]),
        "dynamics": f"T_opt: continuous time (HJ solve); RL and oracle: the env's Euler steps, Δt = {task.dt:g}",
        "provenance": origin,
    }
    print(f"policy {payload['sensors']} ({args.checkpoint}); {n} episodes over {args.targets} targets "
          f"({res['finite_t_opt']} with finite T_opt); planner solves {solve_s:.0f} s")
    print(f"success: RL {res['rl_success_rate']:.1%}, oracle {res['oracle_success_rate']:.1%}; "
          f"RL fails where the oracle arrives: {res['rl_fails_oracle_reaches']}")
    print(f"{'ratio over jointly successful':32s} {'median':>8s} {'p10':>8s} {'p90':>8s} {'n':>6s}")
    for key in ("rl_over_t_opt", "oracle_over_t_opt", "rl_over_oracle"):
        q = res[key]
        print(f"{key:32s} {q['median']:8.3f} {q['p10']:8.3f} {q['p90']:8.3f} {q['n']:6d}")

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare_optimal.json").write_text(json.dumps(res, indent=2))
    if both.sum() >= 3:
        idx = torch.nonzero(both).reshape(-1)
        order = idx[torch.argsort(topt[idx])]
        picks = [(lab, int(order[int(q * (len(order) - 1))])) for lab, q in (("short", 0.1), ("medium", 0.5),
                                                                               ("long", 0.9))]
        fig = fig_rl_vs_optimal(flow, env.config, picks, eps, plans, rl, oracle, topt)
        fig.savefig(args.out / "rl_vs_optimal.png", dpi=110)
        print(f"figure: {args.out / 'rl_vs_optimal.png'}")
    print(f"summary: {args.out / 'compare_optimal.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
