"""Score the oracle against T_opt on sampled episodes of the navigation task (the planner's own acceptance check).

For K targets drawn from the target disk, one solve each; for each target E episodes (start in the start disk,
start phase in [0, T_shed)); T_opt from the solve; the oracle rolled out through the environment's Euler dynamics
(Δt = 0.3) in each of its variants; and the continuous-time path under the same field, whose achieved arrival time
bounds the true optimum from above and so checks the solver's T.

    python -m navrl.planning.evaluate --targets 4 --episodes 100 --seed 0 --cache runs/planner_cache
    python -m navrl.planning.evaluate --task published      # end constraint D/6 (the published version's)
"""

from __future__ import annotations

import argparse
import hashlib
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from envs.navigation.config import NavigationConfig

from .oracle import OracleHeading
from .rollout import HIT_OBSTACLE, LEFT_AREA, RUNNING, euler_rollout, extract_path
from .time_to_reach import TimeToReach
from .wake import (
    DEFAULT_TASK,
    default_spacing,
    draw_disk,
    obstacles_of,
    sample_episodes,
    solve_wake_target,
    start_disk_of,
    wake_grid,
)

#: the oracle variants scored, as `OracleHeading` keywords; a capture_dt that is not None means "capture on": the
#: rule looks one env step ahead, so `oracle_for` sets it (and the lookahead's step) to the task's Δt
VARIANTS = {
    "gradient": {"mode": "gradient", "capture_dt": None},
    "gradient+capture": {"mode": "gradient", "capture_dt": DEFAULT_TASK.dt},
    "lookahead+capture": {"mode": "lookahead", "capture_dt": DEFAULT_TASK.dt},
}


def oracle_for(plans: Sequence[TimeToReach], flow, variant: dict, config: NavigationConfig = DEFAULT_TASK
               ) -> OracleHeading:
    """The oracle of one variant on the task `config`: its Euler steps (lookahead, capture) are the task's Δt."""
    kw = {**variant, "dt": config.dt}
    if kw.get("capture_dt") is not None:
        kw["capture_dt"] = config.dt
    return OracleHeading(plans, flow, **kw)


def t_opt(plans: Sequence[TimeToReach], episodes: dict[str, torch.Tensor]) -> torch.Tensor:
    """T_opt per episode from its target's solve (+inf where unreachable within the solve's max_trip)."""
    out = torch.empty(episodes["start"].shape[0], dtype=torch.float64)
    for k, p in enumerate(plans):
        m = episodes["plan"] == k
        s = episodes["start"][m]
        out[m] = p.value(s[:, 0].to(p.values.dtype), s[:, 1].to(p.values.dtype), episodes["phase"][m]).double().cpu()
    return out


def _quantiles(x: torch.Tensor) -> dict[str, float]:
    if x.numel() == 0:
        return {"median": float("nan"), "p10": float("nan"), "p90": float("nan")}
    q = torch.quantile(x.double(), torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64))
    return {"p10": float(q[0]), "median": float(q[1]), "p90": float(q[2])}


def path_times(flow, plans: Sequence[TimeToReach], episodes: dict[str, torch.Tensor], dt: float | None = None,
               config: NavigationConfig = DEFAULT_TASK) -> torch.Tensor:
    """Arrival time of the continuous-time feedback path of every episode (+inf where it does not arrive), with
    Heun steps of `dt` (default Δt / 15 of the task: 0.02 on the wake).

    A realised trajectory of the true dynamics, so an upper bound on the true optimum; on the wake it is ~4 %
    below the Δx = 1/16 grid value (whose numerical diffusion is pessimistic) and close to the 1/32 one.
    """
    dt = dt if dt is not None else config.dt / 15
    out = torch.full((episodes["start"].shape[0],), float("inf"), dtype=torch.float64)
    for k, p in enumerate(plans):
        idx = torch.nonzero(episodes["plan"] == k).reshape(-1)
        if idx.numel():
            r = extract_path(p, flow, episodes["start"][idx], episodes["phase"][idx], dt=dt, max_time=p.max_trip,
                             obstacles=obstacles_of(config))
            out[idx] = r["arrival"].cpu()
    return out


def evaluate_oracle(
    flow,
    plans: Sequence[TimeToReach],
    episodes: dict[str, torch.Tensor],
    variants: dict[str, dict] | None = None,
    paths: bool = True,
    config: NavigationConfig = DEFAULT_TASK,
) -> dict:
    """Euler-rollout every episode under each oracle variant; ratios T_oracle / T_opt over the successes.

    The rollouts are the env's dynamics for the task `config` (default: the letter's), which must be the task the
    plans were solved for (their end radius is its success radius). Two yardsticks: "hj", the solver's T_opt (the
    grid value); and, with `paths`, "best" = min(T_hj, T_path), where T_path is the continuous feedback path's
    arrival time (`path_times`). Success rates count episodes with a finite T_hj. Returns {"t_opt": stats,
    "variants": {name: {...}}, "paths": {...}}.
    """
    variants = variants if variants is not None else VARIANTS
    radii = {p.target.radius for p in plans}
    if radii != {config.success_radius}:
        raise ValueError(f"the plans were solved for end radii {sorted(radii)}, but the task's success radius is "
                         f"{config.success_radius}: pass the plans' task as config")
    topt = t_opt(plans, episodes)
    finite = torch.isfinite(topt)
    out: dict = {"n_episodes": int(topt.numel()), "n_finite": int(finite.sum()),
                 "t_opt": {**_quantiles(topt[finite]), "max": float(topt[finite].max()) if finite.any() else 0.0},
                 "variants": {}}
    yardsticks = {"hj": topt}
    if paths:
        tp = path_times(flow, plans, episodes, config=config)
        reached = torch.isfinite(tp) & finite
        out["paths"] = {"n": int(finite.sum()), "reached": int(reached.sum()),
                        **{f"ratio_{k}": v for k, v in _quantiles(tp[reached] / topt[reached]).items()}}
        yardsticks["best"] = torch.minimum(topt, tp)
    dev = plans[0].device
    start, target, phase = (episodes[k].to(dev) for k in ("start", "target", "phase"))
    for name, kw in variants.items():
        oracle = oracle_for(plans, flow, kw, config)
        t0 = time.perf_counter()
        res = euler_rollout(oracle.heading, flow, start, target, phase, config=config)
        trip = res.trip_time.cpu()
        ok = res.success.cpu() & finite
        status = res.status.cpu()[finite]
        entry = {
            "success_rate": float(ok.sum()) / max(int(finite.sum()), 1),
            "failures": {"truncated": int((status == RUNNING).sum()), "left_area": int((status == LEFT_AREA).sum()),
                         "hit_cylinder": int((status == HIT_OBSTACLE).sum())},
            "wall_s": time.perf_counter() - t0,
        }
        for yname, ref in yardsticks.items():
            ratio = trip[ok] / ref[ok]
            entry[yname] = {**_quantiles(ratio), "mean": float(ratio.mean()) if ratio.numel() else float("nan")}
        out["variants"][name] = entry
    return out


def discrete_crosscheck(
    flow, plan: TimeToReach, *, n_steps: int = 215, n_phases: int = 15, starts_per_phase: int = 8, seed: int = 0,
    oracle_kwargs: dict | None = None, progress: bool = False, config: NavigationConfig = DEFAULT_TASK,
) -> dict:
    """Same-dynamics yardstick for one target: exact DP on the Euler dynamics along one time chain t_n = n Δt.

    Episodes start at the chain's first `n_phases` times (spacing Δt, so they sweep ~Δt·n_phases of the shedding
    cycle) from random points of the start disk. For each: T_dp (DP value), T_dp_roll (the DP's greedy policy
    rolled out — an achieved discrete trip time), T_oracle (oracle rollout), T_hj and T_path. Returns quantiles of
    the ratios that separate the two effects: continuous vs Euler dynamics (T_dp_roll / T_path) and the oracle vs
    the discrete optimum (T_oracle / T_dp_roll).
    """
    from .discrete import solve_discrete

    if n_phases >= n_steps:
        raise ValueError("the chain must be longer than the number of start phases")
    t0 = time.perf_counter()
    dp = solve_discrete(flow, plan.target, wake_grid(plan.grid.dx, config=config), obstacles_of(config), t0=0.0,
                        dt=config.dt, speed=plan.speed, n_steps=n_steps, progress=progress)
    dp_s = time.perf_counter() - t0
    g = torch.Generator().manual_seed(seed)
    ns = torch.arange(n_phases).repeat_interleave(starts_per_phase)
    start = draw_disk(start_disk_of(config), ns.numel(), g).to(plan.values.dtype)
    phase = ns.double() * config.dt
    tgt = torch.tensor(plan.target.center, dtype=start.dtype).expand(ns.numel(), 2)
    t_dp = torch.empty(ns.numel(), dtype=torch.float64)
    for m in range(n_phases):
        sel = ns == m
        t_dp[sel] = dp.value(start[sel, 0], start[sel, 1], m).double()
    radius = plan.target.radius
    roll = euler_rollout(dp.policy, flow, start, tgt, phase, config=config, max_steps=n_steps - n_phases,
                         target_radius=radius)
    oracle = oracle_for([plan], flow, oracle_kwargs or VARIANTS["lookahead+capture"], config)
    orc = euler_rollout(oracle.heading, flow, start, tgt, phase, config=config, target_radius=radius)
    t_hj = plan.value(start[:, 0], start[:, 1], phase).double()
    t_path = extract_path(plan, flow, start, phase, dt=config.dt / 15, max_time=plan.max_trip,
                          obstacles=obstacles_of(config))
    t_path = t_path["arrival"].cpu()
    t_roll, t_orc = roll.trip_time.cpu(), orc.trip_time.cpu()

    def ratio(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
        ok = torch.isfinite(a) & torch.isfinite(b)
        return {**_quantiles(a[ok] / b[ok]), "n": int(ok.sum())}

    return {
        "n": int(ns.numel()), "dp_wall_s": dp_s,
        "finite": {"dp": int(torch.isfinite(t_dp).sum()), "dp_rollout": int(torch.isfinite(t_roll).sum()),
                   "oracle": int(torch.isfinite(t_orc).sum()), "hj": int(torch.isfinite(t_hj).sum()),
                   "path": int(torch.isfinite(t_path).sum())},
        "dp_rollout/dp": ratio(t_roll, t_dp), "dp_rollout/path": ratio(t_roll, t_path),
        "dp_rollout/hj": ratio(t_roll, t_hj), "oracle/dp_rollout": ratio(t_orc, t_roll),
        "oracle/hj": ratio(t_orc, t_hj), "path/hj": ratio(t_path, t_hj),
    }


def format_report(res: dict, config: NavigationConfig = DEFAULT_TASK) -> str:
    """A plain-text table of `evaluate_oracle`'s result on the task `config` (for its Δt and units)."""
    unit = "D/U∞" if config.length_unit == "D" else "L/U_swim"
    lines = [f"episodes {res['n_episodes']}, finite T_opt {res['n_finite']}; T_opt (HJ grid value) median "
             f"{res['t_opt']['median']:.2f}, p10 {res['t_opt']['p10']:.2f}, p90 {res['t_opt']['p90']:.2f}, "
             f"max {res['t_opt']['max']:.2f} {unit}"]
    if "paths" in res:
        p = res["paths"]
        lines.append(f"continuous feedback paths (Heun, dt {config.dt / 15:.3g}): arrived {p['reached']}/{p['n']}, "
                     "T_path/T_hj "
                     f"median {p['ratio_median']:.4f} (p10 {p['ratio_p10']:.4f}, p90 {p['ratio_p90']:.4f})")
    head = f"{f'oracle (Euler, Δt {config.dt:g})':<20} {'success':>8}"
    ys = [k for k in ("hj", "best") if k in next(iter(res["variants"].values()))]
    for y in ys:
        head += f" | T/T_{y}: {'p10':>6} {'median':>7} {'p90':>7} {'mean':>7}"
    lines.append(head + "  failures")
    for name, v in res["variants"].items():
        row = f"{name:<20} {100 * v['success_rate']:7.1f}%"
        for y in ys:
            row += f" | {'':>7} {v[y]['p10']:6.4f} {v[y]['median']:7.4f} {v[y]['p90']:7.4f} {v[y]['mean']:7.4f}"
        lines.append(row + f"  {v['failures']}")
    return "\n".join(lines)


#: the task's numbers a solve depends on besides its keyword arguments (the success radius is its target radius)
_SOLVE_FIELDS = ("swim_speed", "area", "cylinder_radius", "dt", "max_steps", "start_center", "start_radius", "flow")


def solve_key(config: NavigationConfig, **kwargs) -> str:
    """The cache-file key of a solve's settings: its keyword arguments and the task's numbers it depends on.

    The target radius is always in it (the config's success radius unless given); the other task numbers add a
    short hash only where they differ from the letter's, so the letter and published tasks keep plain keys.
    """
    items = {"target_radius": config.success_radius, **kwargs}
    key = "_".join(f"{k}{v}" for k, v in sorted(items.items()) if k not in ("progress", "config"))
    differ = {f: getattr(config, f) for f in _SOLVE_FIELDS if getattr(config, f) != getattr(DEFAULT_TASK, f)}
    if differ:
        key += "_task" + hashlib.sha1(repr(sorted(differ.items())).encode()).hexdigest()[:10]
    return key


def solve_targets(flow, targets: torch.Tensor, cache: Path | None = None, config: NavigationConfig = DEFAULT_TASK,
                  **kwargs) -> list[TimeToReach]:
    """One solve per target of the task `config` (read from / written to `cache` when given, keyed by target and
    settings: `solve_key`); keyword arguments go to `solve_wake_target`."""
    plans = []
    for tx, ty in targets.tolist():
        f = None
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
            f = cache / f"ttr_{tx:.6f}_{ty:.6f}_{solve_key(config, **kwargs)}.pt"
            if f.exists():
                plans.append(TimeToReach.load(f, device=flow.device))
                continue
        p = solve_wake_target(flow, (tx, ty), config=config, **kwargs)
        if f is not None:
            p.save(f)
        plans.append(p)
    return plans


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", type=int, default=4, help="targets drawn from the target disk (one solve each)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes per target")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spacing", type=float, default=None,
                    help="grid spacing (default: the task's, navrl.planning.wake.default_spacing: 1/16 D on the wake)")
    ap.add_argument("--order", type=int, default=2, choices=(1, 2))
    ap.add_argument("--no-paths", action="store_true", help="skip the continuous-path yardstick")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the cores are shared)")
    ap.add_argument("--cache", type=Path, default=None, help="directory to keep solves in between runs")
    ap.add_argument("--dataset", type=Path, default=None, help="flow dataset (default: the packaged wake)")
    ap.add_argument("--task", choices=("letter", "published", "double_gyre"), default="letter",
                    help="task preset: its success radius is the planner's end constraint (letter D/12, published "
                         "D/6, double_gyre L/50)")
    ap.add_argument("--dp", type=int, default=0, metavar="STEPS",
                    help="also the discrete-DP cross-check for every target, on a chain of STEPS env steps")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from envs.navigation import task_preset
    from envs.navigation.flows import build_flow

    task = task_preset(args.task)
    flow = build_flow(task, ("u", "v"), args.dataset)
    eps = sample_episodes(args.targets, args.episodes, flow.period, args.seed, config=task)
    t0 = time.perf_counter()
    spacing = args.spacing or default_spacing(task)
    plans = solve_targets(flow, eps["targets"], args.cache, config=task, spacing=spacing, order=args.order,
                          compile=not args.no_compile)
    print(f"task {args.task}: end constraint within {task.success_radius:.4g} {task.length_unit} of the target")
    print(f"solved {len(plans)} targets in {time.perf_counter() - t0:.1f} s "
          f"(steps per solve: {[p.info.get('steps') for p in plans]})")
    res = evaluate_oracle(flow, plans, eps, paths=not args.no_paths, config=task)
    print(format_report(res, task))
    for p in plans if args.dp else ():
        c = discrete_crosscheck(flow, p, n_steps=args.dp, seed=args.seed, config=task)
        print(f"DP cross-check, target {tuple(round(v, 3) for v in p.target.center)} ({c['dp_wall_s']:.0f} s): "
              f"finite {c['finite']}")
        for k in ("dp_rollout/path", "dp_rollout/hj", "oracle/dp_rollout", "oracle/hj", "path/hj", "dp_rollout/dp"):
            r = c[k]
            print(f"  {k:<18} median {r['median']:.4f}  p10 {r['p10']:.4f}  p90 {r['p90']:.4f}  (n {r['n']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
