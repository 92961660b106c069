"""Reproduce the letter's study end to end: every swimmer x 5 seeds, the success table and the figures.

    OMP_NUM_THREADS=1 python recipes/reproduce.py --task published   # the study: 3 swimmers x 5 seeds x 20,000 episodes
    OMP_NUM_THREADS=1 python recipes/reproduce.py                 # the same on the letter's task (success within D/12)
    OMP_NUM_THREADS=1 python recipes/reproduce.py --quick         # every output in < 15 min on 2 cores (small budget)
    python recipes/reproduce.py --swimmers velocity --seeds 3 --episodes 5000 --out results/velocity_only
    python recipes/reproduce.py --resume                          # continue an interrupted study
    python recipes/reproduce.py --paper --out results/paper       # the letter's V-RACER values (lr, N, N_min, F)
    python recipes/reproduce.py --backend ray --ray-address auto  # one `train` per Ray task (navrl.backends.ray)

Training: the runs train in stacks with stacked parameters (`navrl.experiment.stacked_runs`, equal to separate `train(cfg)` runs
up to floating-point noise), in `--processes` processes side by side (default: one per core, one torch thread each),
the runs dealt to processes and stacks so that the slowest process finishes first (`navrl.experiment.schedule`);
every hyper-parameter is `SwimmerConfig()`'s default at run time, `--set NAME=VALUE` overrides any of them, and
`--task` picks the task preset (letter: success within D/12; published: D/6).  Evaluation: each run on
`--eval-episodes` (2,500) deterministic episodes with the common evaluation seed, the naive policy on
`--naive-episodes` (12,500).

Writes under `--out` (default `results/`): `summary.json` (everything, machine-readable), `runs.csv` (one row
per run), `swimmers.csv` (mean +- std over seeds beside the letter's and the published values), `figures/*.png`
(also logged to TensorBoard under `<out>/runs/tensorboard/study`), `policies/`, `run_summaries/`,
`training_episodes.npz` and `periodic_evaluations.csv` (what is committed of the runs:
`navrl.experiment.export.export_run_outputs`), and `runs/` (the training runs: checkpoints, policies, TensorBoard logs;
large, git-ignored).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs.navigation import TASKS, CylinderNavigationEnv, NavigationConfig, task_preset, task_record
from envs.navigation.render import FAILURE_COLOR, SUCCESS_COLOR, _plt, draw_flow, plot_trajectories
from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.config import EVAL_SEED, PAPER, SwimmerConfig
from navrl.experiment.evaluation import EvaluationResult, evaluate
from navrl.experiment.export import export_run_outputs, load_policy, tensorboard_scalars
from navrl.experiment.figures import plot_heading_field
from navrl.experiment.monitor import EpisodeRecord, ResumableTensorboardLogger
from navrl.experiment.policies import naive_policy
from navrl.experiment.schedule import plan_processes, train_in_processes

SWIMMERS = ("flow_blind", "vorticity", "velocity")
#: the letter's success rates (percent) and how it states them
LETTER = {"naive": (1.2, "1.2 %"), "flow_blind": (40.0, "nearly 40 %"), "vorticity": (47.2, "47.2 %"),
          "velocity": (100.0, "near 100 %")}
#: the published version's success rates (percent): mean and one std over its 5 trainings, 12,500 test episodes
PUBLISHED = {"naive": (1.3, 0.4), "flow_blind": (39.4, 5.8), "vorticity": (47.2, 8.7), "velocity": (99.9, 0.1)}
LABELS = {"naive": "naive", "flow_blind": "flow-blind", "vorticity": "vorticity", "velocity": "velocity"}
#: --quick: a smoke-sized study (2 seeds, short training, smaller evaluations) that still writes every output
QUICK = {"seeds": 2, "episodes": 1200, "eval_episodes": 1000, "naive_episodes": 5000,
         "set": {"warmup_frames": 4096, "eval_every": 400, "eval_episodes": 200, "final_eval_episodes": 200}}
FIGURES = ("training_curves", "success_rates", "trajectories", "heading_fields", "wake_frame", "evaluation_curves")


# ---------------------------------------------------------------------------------------------------- command line
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--swimmers", nargs="+", default=list(SWIMMERS), choices=SWIMMERS, help="swimmer types")
    p.add_argument("--seeds", type=int, default=None, help="seeds per swimmer, 0 … N−1 (default 5; --quick 2)")
    p.add_argument("--first-seed", type=int, default=0, help="first training seed")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"training episodes per run (default SwimmerConfig().episodes = {SwimmerConfig().episodes})")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes per run (default 2500)")
    p.add_argument("--naive-episodes", type=int, default=None, help="evaluation episodes of the naive policy "
                                                                    "(default 12500)")
    p.add_argument("--task", choices=tuple(TASKS), default="letter",
                   help="task preset of every run and evaluation: letter (success within D/12, the default) or "
                        "published (D/6, the Nature Communications version)")
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results/)")
    p.add_argument("--quick", action="store_true", help="small budget, every figure, < 15 min on 2 cores")
    p.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                   help="override SwimmerConfig fields of every run, e.g. --set warmup_frames=4096 lr=3e-4")
    p.add_argument("--paper", action="store_true",
                   help="the letter's V-RACER values for every run (navrl.experiment.config.PAPER: " +
                        ", ".join(f"{k}={v:g}" for k, v in PAPER.items()) + "); --set and --quick still win")
    p.add_argument("--resume", action="store_true", help="continue the runs found in <out>/runs")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: stacked runs in --processes processes on this machine; ray: one train() per Ray task")
    p.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1),
                   help="local backend: training processes side by side, one torch thread each (default: one per "
                        "core, at most 2)"),
    p.add_argument("--ray-address", default=None, help="Ray cluster for --backend ray (default: a local Ray)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: the two cores are shared)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    quick = QUICK if args.quick else {}
    args.seeds = args.seeds if args.seeds is not None else quick.get("seeds", 5)
    args.episodes = args.episodes if args.episodes is not None else quick.get("episodes", SwimmerConfig().episodes)
    args.eval_episodes = args.eval_episodes or quick.get("eval_episodes", SwimmerConfig().final_eval_episodes)
    args.naive_episodes = args.naive_episodes or quick.get("naive_episodes", 12_500)
    args.overrides = {**(PAPER if args.paper else {}), **quick.get("set", {}), **parse_overrides(args.set)}
    if args.seeds < 1 or args.episodes < 1 or args.eval_episodes < 1 or args.naive_episodes < 1:
        p.error("--seeds, --episodes, --eval-episodes and --naive-episodes must be positive")
    if args.processes < 1:
        p.error("--processes must be at least 1")
    return args


def parse_overrides(items: list[str]) -> dict:
    """`NAME=VALUE` pairs as typed `SwimmerConfig` fields (bools: true/false; tuples: comma-separated ints)."""
    defaults = dataclasses.asdict(SwimmerConfig())
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in defaults:
            raise SystemExit(f"error: --set {item!r}: expected NAME=VALUE with NAME a SwimmerConfig field")
        kind = type(defaults[name])
        if kind is bool:
            out[name] = text.lower() in ("1", "true", "yes", "on")
        elif kind is tuple:
            out[name] = tuple(int(v) for v in text.split(","))
        else:
            out[name] = kind(text)
    return out


def study_configs(args: argparse.Namespace) -> dict[str, list[SwimmerConfig]]:
    """One config per (swimmer, seed): `SwimmerConfig()` defaults, the study's budget, collection in-process."""
    runs_dir = args.out / "runs"
    base = dataclasses.replace(SwimmerConfig(), task=args.task, **args.overrides)
    return {s: [dataclasses.replace(base, sensors=s, seed=args.first_seed + i, episodes=args.episodes, workers=0,
                                    out_dir=str(runs_dir), name="", resume=args.resume, threads=args.threads,
                                    progress=not args.no_progress)
                for i in range(args.seeds)]
            for s in args.swimmers}


# ---------------------------------------------------------------------------------------------------- training
def train_study(configs: dict[str, list[SwimmerConfig]], backend: str, ray_address: str | None,
                processes: int = 1) -> dict:
    """Train every run; returns where the training time went: per process its plan, estimate, stacks' wall times
    and its own wall time (the whole Ray sweep for `ray`)."""
    runs = [c for cfgs in configs.values() for c in cfgs]
    if backend == "ray":
        from navrl.backends.ray import run_on_ray  # imports Ray only when called

        t = time.perf_counter()
        try:  # one train() per Ray task, 1 + workers (= 1) Ray CPUs each: the cluster's CPUs bound the parallelism
            run_on_ray(runs, address=ray_address)
        except ImportError as err:  # Ray missing: its message names the extra to install
            raise SystemExit(f"error: {err}") from err
        return {"ray": {"wall_seconds": time.perf_counter() - t}}
    plans = plan_processes(runs, processes)
    for i, plan in enumerate(plans):
        print(f"process {i}: {plan.describe()}", flush=True)
    try:
        return {"processes": train_in_processes(plans)}
    except RuntimeError as err:
        raise SystemExit(f"error: {err}") from err


# ---------------------------------------------------------------------------------------------------- evaluation
def evaluate_policy_file(path: Path, episodes: int, task: NavigationConfig, keep: int = 30) -> EvaluationResult:
    """The exported policy on the common evaluation episodes of `task` (the batch `train` uses: one env of
    `episodes` swimmers up to 2,500, so these are the episodes of the run's own final evaluation)."""
    policy, payload = load_policy(path)
    env = CylinderNavigationEnv(min(episodes, 2500), sensors=payload["sensors"], config=task)
    return evaluate(env, policy, episodes, seed=EVAL_SEED, keep_trajectories=keep)


def evaluate_naive(episodes: int, task: NavigationConfig, keep: int = 30) -> EvaluationResult:
    env = CylinderNavigationEnv(min(episodes, 2500), sensors="flow_blind", config=task)
    return evaluate(env, naive_policy(), episodes, seed=EVAL_SEED, keep_trajectories=keep)


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (ddof = 1; None for a single value)."""
    a = np.asarray(values, dtype=float)
    return float(a.mean()), (float(a.std(ddof=1)) if a.size > 1 else None)


# ---------------------------------------------------------------------------------------------------- the wake
def convection_speed(flow, x_range: tuple[float, float] = (3.0, 12.0), rows: tuple[float, ...] = (-0.6, 0.0, 0.6),
                     lags: tuple[int, ...] = (2, 4, 6, 8)) -> dict:
    """Convection speed of the vortex street, measured two ways from the stored periodic flow.

    * phase velocity: the first temporal harmonic of the transverse velocity v (and of ω) along lines y = const
      in the developed wake; its phase falls linearly downstream, ``φ(x) = φ0 − k x``, so
      ``U_c = (2π / T) / k`` (weighted least-squares slope of the unwrapped phase);
    * space-time correlation: the streamwise shift that best correlates ω over the band |y| < 1.5 at t and at
      t + lag Δt (sub-cell parabolic peak), ``U_c = shift / (lag Δt)``.
    """
    x = flow.x_grid().numpy()
    y = flow.y_grid().numpy()
    sel = (x >= x_range[0]) & (x <= x_range[1])
    omega_speed = 2 * math.pi / flow.period
    phase = []
    for channel in ("v", "omega"):
        k = flow.channel_index(channel)
        for y0 in rows:
            iy = int(round((y0 - flow.y0) / flow.dy))
            c = np.fft.rfft(flow.data[:, iy, :, k].double().cpu().numpy(), axis=0)[1][sel]
            slope = np.polyfit(x[sel], np.unwrap(np.angle(c)), 1, w=np.abs(c))[0]
            phase.append(omega_speed / -slope)
    k = flow.channel_index("omega")
    band = flow.data[:, (y > -1.5) & (y < 1.5)][:, :, sel, k].double().cpu().numpy()
    correlation = []
    for lag in lags:
        shifted = np.roll(band, -lag, axis=0)
        corr = []
        for s in range(band.shape[2] // 3):
            a, b = band[:, :, : band.shape[2] - s], shifted[:, :, s:]
            a, b = a - a.mean(), b - b.mean()
            corr.append(float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum())))
        i = int(np.argmax(corr))
        d = 0.0
        if 0 < i < len(corr) - 1:
            d = 0.5 * (corr[i - 1] - corr[i + 1]) / (corr[i - 1] - 2 * corr[i] + corr[i + 1])
        correlation.append((i + d) * flow.dx / (lag * flow.dt))
    return {"phase_velocity": float(np.mean(phase)), "phase_velocity_spread": float(np.ptp(phase)),
            "correlation": float(np.mean(correlation)), "speed": float(np.mean(phase)), "x_range": list(x_range),
            "method": "phase velocity of the first shedding harmonic of v and omega on y = -0.6, 0, 0.6 over "
                      f"x in [{x_range[0]:g}, {x_range[1]:g}]; checked by omega space-time correlation"}


@torch.no_grad()
def rollout(policy, sensors: str, start, target, start_time: float,
            task: NavigationConfig | None = None) -> dict[str, np.ndarray]:
    """One deterministic episode from a given start, target and flow time: positions, headings, times."""
    env = CylinderNavigationEnv(1, sensors=sensors, compile_flow=False, config=task)
    td = env.reset(TensorDict({"start": torch.as_tensor(start, dtype=torch.float32).reshape(1, 2),
                               "target": torch.as_tensor(target, dtype=torch.float32).reshape(1, 2),
                               "start_time": torch.tensor([[float(start_time)]])}, [1]))
    pos, heading, times = [td["position"][0].clone()], [], [float(td["time"])]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(env.config.max_steps):
            td = policy(td)
            heading.append(float(td["action"]))
            td = env.step(td)["next"]
            pos.append(td["position"][0].clone())
            times.append(float(td["time"]))
            if bool(td["done"].all()):
                break
    return {"position": torch.stack(pos).numpy(), "heading": np.asarray(heading), "time": np.asarray(times),
            "success": bool(td["success"].all())}


# ---------------------------------------------------------------------------------------------------- figures
def fig_training_curves(records: dict[str, list[tuple[int, torch.Tensor]]]):
    """(a) cumulative reward per training episode (points) and the 201-episode moving average, per swimmer."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(records), figsize=(5.2 * len(records), 3.9), squeeze=False, sharey=True)
    colors = plt.get_cmap("tab10").colors
    avg = EpisodeRecord(window=201)
    for ax, (swimmer, runs) in zip(axes[0], records.items(), strict=True):
        for i, (seed, returns) in enumerate(runs):
            idx = np.arange(1, len(returns) + 1)
            ax.plot(idx, returns.numpy(), ".", ms=0.8, alpha=0.25, color=colors[i % 10], rasterized=True)
            ax.plot(idx, avg.moving_average(returns).numpy(), "-", lw=1.4, color=colors[i % 10],
                    label=f"seed {seed}")
        ax.set_title(f"{LABELS[swimmer]} swimmer")
        ax.set_xlabel("training episode")
        ax.axhline(0.0, color="0.6", lw=0.6)
    axes[0][0].set_ylabel("cumulative reward per episode")
    fig.suptitle("points: each training episode; lines: 201-episode moving average", fontsize=9, y=0.99)
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def fig_evaluation_curves(curves: dict[str, list[tuple[int, list[tuple[int, float]]]]], final: dict[str, dict]):
    """(f) the periodic deterministic evaluation's success rate against training episodes, every seed, with the
    published mean ± std as a band: is a swimmer still improving at the end of its budget?"""
    plt = _plt()
    fig, axes = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 3.6), squeeze=False, sharey=True)
    colors = plt.get_cmap("tab10").colors
    for ax, (swimmer, runs) in zip(axes[0], curves.items(), strict=True):
        mean, std = PUBLISHED[swimmer]
        ax.axhspan(mean - std, mean + std, color="#d95f02", alpha=0.15, label=f"published {mean:g} ± {std:g} %")
        for i, (seed, points) in enumerate(runs):
            if points:
                steps, values = zip(*points, strict=True)
                ax.plot(steps, [100 * v for v in values], "o-", ms=3, lw=1.1, color=colors[i % 10],
                        label=f"seed {seed}")
        ax.axhline(100 * final[swimmer]["success_mean"], color="k", ls="--", lw=0.9, label="ours, final mean")
        ax.set_title(f"{LABELS[swimmer]} swimmer")
        ax.set_xlabel("training episode")
        ax.set_ylim(0, 101)
    axes[0][0].set_ylabel("periodic evaluation success (%)")
    axes[0][-1].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return fig


def fig_success_rates(table: dict[str, dict]):
    """(b) success rate: ours (mean ± one std over seeds) as bars, the letter's values and the published ones
    (mean ± std over its 5 trainings) overlaid."""
    plt = _plt()
    names = list(table)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    xs = np.arange(len(names))
    means = [100 * table[n]["success_mean"] for n in names]
    stds = [100 * (table[n]["success_std"] or 0.0) for n in names]
    bars = ax.bar(xs, means, yerr=stds, capsize=5, color="#4a90c2", label="ours (mean ± std over seeds)")
    ax.plot(xs - 0.12, [LETTER[n][0] for n in names], "D", color="k", ms=6, label="letter")
    ax.errorbar(xs + 0.12, [PUBLISHED[n][0] for n in names], yerr=[PUBLISHED[n][1] for n in names], fmt="o",
                color="#d95f02", ms=6, capsize=4, label="published (mean ± std)")
    for x, n, b in zip(xs, names, bars, strict=True):
        ax.annotate(f"{100 * table[n]['success_mean']:.1f} %", (x, b.get_height()), textcoords="offset points",
                    xytext=(0, 4 + 0.0), ha="center", fontsize=8)
    ax.set_xticks(xs, [f"{LABELS[n]}\n(published {PUBLISHED[n][0]:g} ± {PUBLISHED[n][1]:g})" for n in names],
                  fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="upper left")
    ax.set_title("success over the evaluation episodes")
    fig.tight_layout()
    return fig


def fig_trajectories(results: dict[str, tuple[EvaluationResult, str]], flow, task: NavigationConfig):
    """(c) 30 example trajectories per swimmer over the vorticity field, green success, red failure."""
    plt = _plt()
    n = len(results)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 5.0 * rows), squeeze=False)
    for ax, (name, (res, note)) in zip(axes.flat, results.items(), strict=False):
        k = min(30, res.trajectories.shape[1])
        plot_trajectories(flow, res.trajectories[:, :k].numpy(), res.success[:k].numpy(), res.target[:k].numpy(),
                          0.0, task, ax=ax, title=f"{LABELS[name]}: {res.success_rate:.1%} success {note}")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def fig_heading_fields(policies: dict[str, tuple[object, str]], target=(5.0, 2.05), t: float = 0.0):
    """(d) each policy's mean heading over the domain, for one fixed target at one instant."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(policies), figsize=(6.0 * len(policies), 4.8), squeeze=False)
    for ax, (name, (policy, note)) in zip(axes[0], policies.items(), strict=True):
        plot_heading_field(policy, name, title=f"{LABELS[name]} {note}, target {target}, t = {t:g}",
                           target=target, t=t, ax=ax)
    fig.tight_layout()
    return fig


def fig_wake_frame(path: dict[str, np.ndarray], flow, task: NavigationConfig, speed: float, band: float = 1.5):
    """(e) one velocity-swimmer trajectory in the lab frame, and its segment inside the wake (|y| < band) in the
    frame moving downstream at the street's convection speed, over the flow at the segment's middle time."""
    plt = _plt()
    pos, heading, times = path["position"], path["heading"], path["time"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13.0, 5.2))
    draw_flow(ax0, flow, float(times[0]), task)
    color = SUCCESS_COLOR if path["success"] else FAILURE_COLOR
    ax0.plot(pos[:, 0], pos[:, 1], "-", color=color, lw=1.4)
    ax0.quiver(pos[:-1, 0], pos[:-1, 1], np.cos(heading), np.sin(heading), angles="xy", scale=30, width=0.003,
               color="k")
    ax0.set_title(f"(A) velocity swimmer, lab frame, over ω at its start (t = {times[0]:.1f})")
    inside = np.abs(pos[:-1, 1]) < band
    if inside.any():
        first, last = int(np.argmax(inside)), len(inside) - 1 - int(np.argmax(inside[::-1]))
    else:
        first, last = 0, len(inside) - 1
    seg = slice(first, last + 1)
    t_ref = float(times[(first + last) // 2])
    shifted = pos[seg].copy()
    shifted[:, 0] -= speed * (times[seg] - t_ref)
    draw_flow(ax1, flow, t_ref, task, alpha=0.75)
    xg, yg = flow.x_grid().numpy(), flow.y_grid().numpy()
    u = flow.snapshot("u", t_ref).cpu().numpy() - speed
    v = flow.snapshot("v", t_ref).cpu().numpy()
    ax1.streamplot(xg, yg, u, v, color="0.35", linewidth=0.5, density=1.4, arrowsize=0.6)
    ax1.plot(shifted[:, 0], shifted[:, 1], "-", color=color, lw=1.6)
    ax1.quiver(shifted[:, 0], shifted[:, 1], np.cos(heading[seg]), np.sin(heading[seg]), angles="xy", scale=30,
               width=0.003, color="k")
    ax1.set_title(f"(B) its wake segment in the frame moving at U_c = {speed:.2f} U∞\n(flow at t = {t_ref:.1f}; "
                  "streamlines of u − U_c, v)", fontsize=10)
    fig.tight_layout()
    return fig


def pick_wake_path(res: EvaluationResult, policy, sensors: str,
                   task: NavigationConfig | None = None) -> dict[str, np.ndarray]:
    """A successful evaluation episode that spends longest inside the wake, replayed step by step (headings)."""
    best, best_steps = 0, -1
    traj = res.trajectories.numpy()
    for i in range(traj.shape[1]):
        p = traj[:, i]
        p = p[np.isfinite(p).all(-1)]
        steps = int((np.abs(p[:, 1]) < 1.5).sum()) if bool(res.success[i]) else -1
        if steps > best_steps:
            best, best_steps = i, steps
    return rollout(policy, sensors, res.start[best], res.target[best], float(res.start_time[best]), task)


# ---------------------------------------------------------------------------------------------------- outputs
def write_tables(out: Path, runs: list[dict], table: dict[str, dict]) -> None:
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "seed", "success_rate", "exit", "collision", "timeout", "trip_time_mean",
                    "training_episodes", "transitions", "gradient_steps"])
        for r in runs:
            o = r["outcomes"]
            w.writerow([r["swimmer"], r["seed"], f"{r['success_rate']:.5f}", f"{o['exit']:.5f}",
                        f"{o['collision']:.5f}", f"{o['timeout']:.5f}",
                        "" if r["trip_time_mean"] is None else f"{r['trip_time_mean']:.3f}",
                        r["training_episodes"], r["transitions"], r["gradient_steps"]])
    with open(out / "swimmers.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "runs", "evaluation_episodes", "success_mean_percent", "success_std_percent",
                    "letter_percent", "letter_states", "published_mean_percent", "published_std_percent",
                    "difference_in_published_std"])
        gaps = versus_published(table)
        for name, row in table.items():
            std = row["success_std"]
            w.writerow([name, row["runs"], row["episodes"], f"{100 * row['success_mean']:.2f}",
                        "" if std is None else f"{100 * std:.2f}", LETTER[name][0], LETTER[name][1],
                        PUBLISHED[name][0], PUBLISHED[name][1], f"{gaps[name]['difference_in_published_std']:.2f}"])


def versus_published(table: dict[str, dict]) -> dict[str, dict]:
    """Ours minus the published mean, in percentage points and in units of the published std over trainings;
    `beyond_two_std` flags the differences the README must explain."""
    out = {}
    for name, row in table.items():
        mean, std = PUBLISHED[name]
        diff = 100 * row["success_mean"] - mean
        out[name] = {"difference_points": diff, "difference_in_published_std": diff / std,
                     "beyond_two_std": abs(diff) > 2 * std}
    return out


def finite(obj):
    """NaN/inf floats as None, recursively (strict JSON has no NaN; e.g. the trip time of a run with no success)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def save_figure(fig, path: Path, logger: ResumableTensorboardLogger, tag: str) -> Path:
    fig.savefig(path, dpi=110)
    logger.log_figure(f"study/{tag}", fig, step=0)  # closes the figure
    return path


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    out: Path = args.out
    runs_dir = out / "runs"
    configs = study_configs(args)
    existing = [c for cfgs in configs.values() for c in cfgs if (runs_dir / c.run_name).exists()]
    if existing and not args.resume:
        raise SystemExit(f"error: {runs_dir} already holds runs ({', '.join(c.run_name for c in existing)}); "
                         "pass --resume to continue them or choose another --out")
    (out / "figures").mkdir(parents=True, exist_ok=True)
    runs_dir.mkdir(parents=True, exist_ok=True)
    (runs_dir / ".gitignore").write_text("# training runs: checkpoints and logs, too large to commit\n*\n")

    # 1. training
    task = task_preset(args.task)
    print(f"task: {args.task} (success within {task.success_radius:.4g} D); {sum(map(len, configs.values()))} "
          f"runs of {args.episodes:,} episodes", flush=True)
    train_walls = train_study(configs, args.backend, args.ray_address, processes=args.processes)
    t_train = time.perf_counter()

    # 2. evaluation of every run and of the naive policy, on the common evaluation episodes
    run_rows, evals, records = [], {}, {}
    for swimmer, cfgs in configs.items():
        for cfg in cfgs:
            run_dir = runs_dir / cfg.run_name
            res = evaluate_policy_file(run_dir / "policy.pt", args.eval_episodes, task)
            summary = json.loads((run_dir / "summary.json").read_text())
            returns = load_checkpoint(run_dir / "checkpoint.pt", kind="training")["record"]["returns"]
            evals.setdefault(swimmer, []).append((cfg, res))
            records.setdefault(swimmer, []).append((cfg.seed, returns))
            tt = res.trip_time_stats()["mean"]
            run_rows.append({"swimmer": swimmer, "seed": cfg.seed, "run": cfg.run_name,
                             "success_rate": res.success_rate, "outcomes": res.failure_breakdown(),
                             "trip_time_mean": tt if math.isfinite(tt) else None,
                             "evaluation_episodes": res.episodes, "training_episodes": summary["episodes"],
                             "transitions": summary["frames"], "gradient_steps": summary["gradient_steps"],
                             "training_backend": summary.get("backend", "local")})
    naive = evaluate_naive(args.naive_episodes, task)
    table = {"naive": {"runs": 1, "episodes": naive.episodes, "success_mean": naive.success_rate,
                       "success_std": None}}
    for swimmer, pairs in evals.items():
        m, s = mean_std([res.success_rate for _, res in pairs])
        table[swimmer] = {"runs": len(pairs), "episodes": sum(res.episodes for _, res in pairs), "success_mean": m,
                          "success_std": s}
    t_eval = time.perf_counter()

    # 3. figures: each swimmer's representative run is its median-success seed
    flow = CylinderNavigationEnv(1, sensors="velocity").flow
    logger = ResumableTensorboardLogger("study", log_dir=str(runs_dir / "tensorboard"))
    representative, policies = {}, {}
    for swimmer, pairs in evals.items():
        cfg, res = sorted(pairs, key=lambda p: p[1].success_rate)[len(pairs) // 2]
        representative[swimmer] = (res, f"(seed {cfg.seed}, median of {len(pairs)})")
        policies[swimmer] = (load_policy(runs_dir / cfg.run_name / "policy.pt")[0], f"seed {cfg.seed}")
    wake = convection_speed(flow)
    fig_dir = out / "figures"
    paths = {"training_curves": save_figure(fig_training_curves(records), fig_dir / "training_curves.png",
                                                logger, "training_curves"),
             "success_rates": save_figure(fig_success_rates(table), fig_dir / "success_rates.png", logger,
                                              "success_rates"),
             "trajectories": save_figure(fig_trajectories({"naive": (naive, "(naive heading)"),
                                                               **representative}, flow, task),
                                             fig_dir / "trajectories.png", logger, "trajectories"),
             "heading_fields": save_figure(fig_heading_fields(policies), fig_dir / "heading_fields.png", logger,
                                               "heading_fields")}
    wake_swimmer = "velocity" if "velocity" in representative else next(iter(representative))
    path = pick_wake_path(representative[wake_swimmer][0], policies[wake_swimmer][0], wake_swimmer, task)
    paths["wake_frame"] = save_figure(fig_wake_frame(path, flow, task, wake["speed"]),
                                          fig_dir / "wake_frame.png", logger, "wake_frame")
    curves = {swimmer: [(cfg.seed, tensorboard_scalars(runs_dir / "tensorboard" / cfg.run_name, "eval/success_rate"))
                        for cfg in cfgs] for swimmer, cfgs in configs.items()}
    paths["evaluation_curves"] = save_figure(fig_evaluation_curves(curves, table), fig_dir / "evaluation_curves.png",
                                             logger, "evaluation_curves")
    for name, row in table.items():
        logger.log_scalar(f"study/success_{name}", row["success_mean"], step=0)
    logger.experiment.flush()

    # 4. what is committed of the runs (no checkpoints): policies, run summaries, training episodes, evaluations
    outputs = export_run_outputs(runs_dir, [c.run_name for cfgs in configs.values() for c in cfgs], out)

    # 5. the summary
    order = [n for n in ("naive", *SWIMMERS) if n in table]
    means = [table[n]["success_mean"] for n in order]
    summary = {
        "study": {"swimmers": list(configs), "seeds": [c.seed for c in next(iter(configs.values()))],
                  "training_episodes": args.episodes, "evaluation_episodes_per_run": args.eval_episodes,
                  "naive_episodes": args.naive_episodes, "evaluation_seed": EVAL_SEED, "quick": args.quick,
                  "backend": args.backend, "processes": args.processes, "task": task_record(task),
                  "overrides": {k: (list(v) if isinstance(v, tuple) else v) for k, v in args.overrides.items()},
                  "config": dataclasses.asdict(next(iter(configs.values()))[0]), "command": sys.argv if argv is None
                  else ["recipes/reproduce.py", *argv], "torch_threads": torch.get_num_threads(),
                  "cpu_count": os.cpu_count()},
        "wall_seconds": {"training": train_walls, "training_total": t_train - started, "evaluation": t_eval - t_train,
                         "figures": time.perf_counter() - t_eval, "total": time.perf_counter() - started},
        "letter_percent": {n: {"value": LETTER[n][0], "states": LETTER[n][1]} for n in order},
        "published_percent": {n: {"mean": PUBLISHED[n][0], "std": PUBLISHED[n][1]} for n in order},
        "versus_published": versus_published(table),
        "swimmers": table,
        "runs": run_rows,
        "naive": naive.summary(),
        "checks": {"ordering_" + "<".join(order): all(a < b for a, b in zip(means, means[1:], strict=False)),
                   "velocity_mean_at_least_95_percent": table.get("velocity", {}).get("success_mean", 0.0) >= 0.95},
        "wake_convection_speed": wake,
        "figures": {k: str(v.relative_to(out)) for k, v in paths.items()},
        "outputs": outputs,
    }
    (out / "summary.json").write_text(json.dumps(finite(summary), indent=2, allow_nan=False))
    write_tables(out, run_rows, table)
    print_table(table, summary)
    return summary


def print_table(table: dict[str, dict], summary: dict) -> None:
    print(f"\ntask: {summary['study']['task']['name']}")
    print(f"{'swimmer':12s} {'ours (mean ± std over seeds)':>30s} {'letter':>12s} {'published':>13s} {'gap/std':>8s}")
    gaps = summary["versus_published"]
    for name, row in table.items():
        std = "" if row["success_std"] is None else f" ± {100 * row['success_std']:.1f}"
        ours = f"{100 * row['success_mean']:.1f}{std} % ({row['runs']} run{'s' if row['runs'] > 1 else ''})"
        published = f"{PUBLISHED[name][0]:g} ± {PUBLISHED[name][1]:g} %"
        print(f"{LABELS[name]:12s} {ours:>30s} {LETTER[name][1]:>12s} {published:>13s} "
              f"{gaps[name]['difference_in_published_std']:+8.1f}")
    for check, ok in summary["checks"].items():
        print(f"{check}: {'yes' if ok else 'NO'}")
    w = summary["wall_seconds"]
    print(f"wake convection speed {summary['wake_convection_speed']['speed']:.3f} U∞; wall time {w['total'] / 60:.1f} "
          f"min (training {w['training_total'] / 60:.1f}, evaluation {w['evaluation'] / 60:.1f}, figures "
          f"{w['figures'] / 60:.1f})")


if __name__ == "__main__":
    main()
