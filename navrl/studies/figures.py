"""The studies' figures, built on the env's drawing (`envs.navigation.render`) and on one run's figures
(`navrl.experiment.figures`):

* runs compared from their TensorBoard files (`recipes/plot_runs.py`): learning curves;
* the reproduction study's seven, the ``fig_*`` functions (`recipes/reproduce.py`): (a) training curves, (b)
  success rates beside the letter's and the published ones, (c) example trajectories, (d) heading fields, (e) a
  path in the wake's moving frame, (f) periodic-evaluation curves, (g) where the failures end;
* RL against the time-optimal paths (`recipes/compare_optimal.py`) and the naive swimmer's task sensitivity
  (`recipes/naive_sensitivity.py`).

Each function returns its matplotlib figure (drawn on ``pyplot()``'s headless backend); the caller saves or logs it.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

from envs.flow import FlowField
from envs.navigation import COLLISION, TIMEOUT, NavigationConfig
from envs.navigation.render import FAILURE_COLOR, SUCCESS_COLOR, draw_flow, plot_trajectories, pyplot
from navrl.experiment.evaluation import EXIT_SIDES, EvaluationResult
from navrl.experiment.export import tensorboard_scalars, tensorboard_tags
from navrl.experiment.figures import plot_heading_field
from navrl.experiment.monitor import EpisodeRecord
from navrl.planning import cylinder_of, extract_path

from .published_results import LETTER, PUBLISHED, letter_for, published_for, swimmer_label
from .wake_analysis import WAKE_BAND

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["fig_ablation_curves", "fig_episode_ends", "fig_evaluation_curves", "fig_heading_fields",
           "fig_naive_sensitivity", "fig_noise_robustness", "fig_rl_vs_optimal", "fig_success_rates",
           "fig_training_curves", "fig_trajectories", "fig_wake_frame", "plot_learning_curves", "read_scalars"]


def read_scalars(logdir: str, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one scalar tag from a TensorBoard run directory
    (`navrl.experiment.export.tensorboard_scalars`: the event files themselves, a resumed run's purged steps
    dropped)."""
    series = tensorboard_scalars(Path(logdir), tag)
    if not series:
        present = tensorboard_tags(Path(logdir))
        raise KeyError(f"{logdir} has no scalar {tag!r}; " + (f"its scalars are: {', '.join(present)}" if present
                                                              else "it holds no TensorBoard event files"))
    steps, values = zip(*series, strict=True)
    return np.array(steps), np.array(values)


def plot_learning_curves(runs: dict[str, str], tags: tuple[str, ...] = ("train/success_rate_avg201",
                                                                          "eval/success_rate")):
    """Several runs' curves side by side, one panel per tag, read back from their TensorBoard event files."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(tags), figsize=(5.5 * len(tags), 3.8), squeeze=False)
    for ax, tag in zip(axes[0], tags, strict=True):
        for label, logdir in runs.items():
            steps, values = read_scalars(logdir, tag)
            ax.plot(steps, values, marker="o" if tag.startswith("eval/") else None, ms=3, label=label)
        ax.set_xlabel("training episode")
        ax.set_title(tag)
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------------- the study
def fig_training_curves(records: dict[str, list[tuple[int, torch.Tensor]]]) -> Figure:
    """(a) cumulative reward per training episode (points) and the 201-episode moving average, per swimmer."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(records), figsize=(5.2 * len(records), 3.9), squeeze=False, sharey=True)
    colors = plt.get_cmap("tab10").colors
    avg = EpisodeRecord(window=201)
    for ax, (swimmer, runs) in zip(axes[0], records.items(), strict=True):
        for i, (seed, returns) in enumerate(runs):
            idx = np.arange(1, len(returns) + 1)
            ax.plot(idx, returns.numpy(), ".", ms=0.8, alpha=0.25, color=colors[i % 10], rasterized=True)
            ax.plot(idx, avg.moving_average(returns).numpy(), "-", lw=1.4, color=colors[i % 10],
                    label=f"seed {seed}")
        ax.set_title(f"{swimmer_label(swimmer)} swimmer")
        ax.set_xlabel("training episode")
        ax.axhline(0.0, color="0.6", lw=0.6)
    axes[0][0].set_ylabel("cumulative reward per episode")
    fig.suptitle("points: each training episode; lines: 201-episode moving average", fontsize=9, y=0.99)
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def fig_evaluation_curves(curves: dict[str, list[tuple[int, list[tuple[int, float]]]]],
                          final: dict[str, dict], task: str = "published") -> Figure:
    """(f) the periodic deterministic evaluation's success rate against training episodes, every seed, with the
    published mean ± std as a band: is a swimmer still improving at the end of its budget?"""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 3.6), squeeze=False, sharey=True)
    colors = plt.get_cmap("tab10").colors
    for ax, (swimmer, runs) in zip(axes[0], curves.items(), strict=True):
        if swimmer in published_for(task):
            mean, std = published_for(task)[swimmer]
            ax.axhspan(mean - std, mean + std, color="#d95f02", alpha=0.15, label=f"published {mean:g} ± {std:g} %")
        for i, (seed, points) in enumerate(runs):
            if points:
                steps, values = zip(*points, strict=True)
                ax.plot(steps, [100 * v for v in values], "o-", ms=3, lw=1.1, color=colors[i % 10],
                        label=f"seed {seed}")
        ax.axhline(100 * final[swimmer]["success_mean"], color="k", ls="--", lw=0.9, label="ours, final mean")
        ax.set_title(f"{swimmer_label(swimmer)} swimmer")
        ax.set_xlabel("training episode")
        ax.set_ylim(0, 101)
    axes[0][0].set_ylabel("periodic evaluation success (%)")
    axes[0][-1].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return fig


def fig_success_rates(table: dict[str, dict], task: str = "published") -> Figure:
    """(b) success rate: ours (mean ± one std over seeds) as bars, the letter's values and the published ones
    (mean ± std over its 5 trainings) overlaid, where the texts give them for this task."""
    plt = pyplot()
    names = list(table)
    letter, published = letter_for(task), published_for(task)
    fig, ax = plt.subplots(figsize=(max(6.4, 1.75 * len(names)), 4.2))  # room for each bar's two-line label
    xs = np.arange(len(names))
    means = [100 * table[n]["success_mean"] for n in names]
    stds = [100 * (table[n]["success_std"] or 0.0) for n in names]
    bars = ax.bar(xs, means, yerr=stds, capsize=5, color="#4a90c2", label="ours (mean ± std over seeds)")
    lx = [x for x, n in zip(xs, names, strict=True) if n in letter]
    if lx:
        ax.plot(np.array(lx) - 0.12, [letter[n][0] for n in names if n in letter], "D", color="k", ms=6,
                label="letter")
    px = [x for x, n in zip(xs, names, strict=True) if n in published]
    if px:
        ax.errorbar(np.array(px) + 0.12, [published[n][0] for n in names if n in published],
                    yerr=[published[n][1] for n in names if n in published], fmt="o", color="#d95f02", ms=6,
                    capsize=4, label="published (mean ± std)")
    for x, n, b in zip(xs, names, bars, strict=True):
        ax.annotate(f"{100 * table[n]['success_mean']:.1f} %", (x, b.get_height()), textcoords="offset points",
                    xytext=(0, 4 + 0.0), ha="center", fontsize=8)
    ax.set_xticks(xs, [f"{swimmer_label(n)}\n(published {published[n][0]:g} ± {published[n][1]:g})" if n in published
                       else swimmer_label(n) for n in names], fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="upper left")
    ax.set_title("success over the evaluation episodes")
    fig.tight_layout()
    return fig


def fig_trajectories(results: dict[str, tuple[EvaluationResult, str]], flow: FlowField,
                     task: NavigationConfig, cols: int = 2, panel: tuple[float, float] = (6.4, 5.0)) -> Figure:
    """(c) 30 example trajectories per swimmer (or any named group: a key that is not a swimmer is its own
    label) over the flow's vorticity field, green success, red failure; `cols` panels a row of size `panel`."""
    plt = pyplot()
    n = len(results)
    cols = min(n, cols)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(panel[0] * cols, panel[1] * rows), squeeze=False)
    for ax, (name, (res, note)) in zip(axes.flat, results.items(), strict=False):
        k = min(30, res.trajectories.shape[1])
        plot_trajectories(flow, res.trajectories[:, :k].numpy(), res.success[:k].numpy(), res.target[:k].numpy(),
                          0.0, task, ax=ax, title=f"{swimmer_label(name)}: {res.success_rate:.1%} success {note}")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


#: marker colour of each exit edge in `fig_episode_ends`
EXIT_COLORS = {"upstream": "tab:purple", "downstream": "tab:red", "bottom": "tab:blue", "top": "tab:orange"}


def fig_episode_ends(results: dict[str, list[EvaluationResult]], flow: FlowField, task: NavigationConfig,
                     cols: int = 2, panel: tuple[float, float] = (6.4, 5.0), max_points: int = 4000) -> Figure:
    """Where each swimmer's failures end, over the vorticity field: every exit's end point (just past the edge it
    crossed, coloured by edge), every timeout's loop centre (black ×) and every collision (grey); one panel per
    swimmer (all its runs' evaluations pooled), titled with the share of each ending."""
    plt = pyplot()
    n = len(results)
    cols = min(n, cols)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(panel[0] * cols, panel[1] * rows), squeeze=False)
    gen = torch.Generator().manual_seed(0)
    for ax, (name, group) in zip(axes.flat, results.items(), strict=False):
        draw_flow(ax, flow, 0.0, task, alpha=0.45)
        end = torch.cat([r.end_position for r in group])
        loop = torch.cat([r.loop_centre for r in group])
        side = torch.cat([r.exit_sides() for r in group])
        failure = torch.cat([r.failure for r in group])
        keep = torch.randperm(len(end), generator=gen)[:max_points]  # a uniform subset keeps the shares
        end, loop, side, failure = end[keep], loop[keep], side[keep], failure[keep]
        shares = []
        for i, edge in enumerate(EXIT_SIDES):
            hit = side == i + 1
            if hit.any():
                ax.scatter(end[hit, 0], end[hit, 1], s=4, color=EXIT_COLORS[edge], label=f"exit {edge}")
            shares.append(f"{edge} {hit.float().mean():.0%}")
        timeout, collision = failure == TIMEOUT, failure == COLLISION
        if timeout.any():
            ax.scatter(loop[timeout, 0], loop[timeout, 1], s=10, marker="x", color="k", linewidths=0.6,
                       label="timeout (loop centre)")
        if collision.any():
            ax.scatter(end[collision, 0], end[collision, 1], s=6, color="0.5", label="collision")
        x0, x1, y0, y1 = task.area
        ax.set_xlim(x0 - 1.0, x1 + 1.0)
        ax.set_ylim(y0 - 1.0, y1 + 1.0)
        ax.legend(loc="lower right", fontsize=7, markerscale=2)
        ax.set_title(f"{swimmer_label(name)} ({len(group)} runs): exits {', '.join(shares)}; "
                     f"timeouts {timeout.float().mean():.0%}", fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def fig_heading_fields(policies: dict[str, tuple[TensorDictModuleBase, str]],
                       target: tuple[float, float] | None = None, t: float = 0.0,
                       task: NavigationConfig | None = None) -> Figure:
    """(d) each policy's mean heading over the domain, for one fixed target (default: the centre of the task's
    target disk) at one instant, on `task` (default: the letter's)."""
    plt = pyplot()
    task = task if task is not None else NavigationConfig()
    target = target if target is not None else tuple(task.target_center)
    fig, axes = plt.subplots(1, len(policies), figsize=(6.0 * len(policies), 4.8), squeeze=False)
    for ax, (name, (policy, note)) in zip(axes[0], policies.items(), strict=True):
        plot_heading_field(policy, name, title=f"{swimmer_label(name)} {note}, target {target}, t = {t:g}",
                           target=target, t=t, ax=ax, env_kwargs={"config": task})
    fig.tight_layout()
    return fig


def fig_wake_frame(path: dict[str, np.ndarray], flow: FlowField, task: NavigationConfig, speed: float,
                   band: float = WAKE_BAND) -> Figure:
    """(e) one velocity-swimmer trajectory in the lab frame, and its segment inside the wake (|y| < band) in the
    frame moving downstream at the street's convection speed, over the flow at the segment's middle time."""
    plt = pyplot()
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


def fig_rl_vs_optimal(flow: FlowField, config: NavigationConfig, picks, eps, plans, rl, oracle, topt,
                      path_dt: float = 0.02):
    """RL (black) and optimal (red: continuous path, dashed: oracle through the env) for the picked episodes
    (`recipes/compare_optimal.py`)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(picks), figsize=(5.2 * len(picks), 4.6))
    for ax, (label, i) in zip(axes, picks, strict=True):
        k = int(eps["plan"][i])
        t0 = float(eps["phase"][i])
        draw_flow(ax, flow, t0, config, alpha=0.55)
        path = extract_path(plans[k], flow, eps["start"][i : i + 1], eps["phase"][i : i + 1], dt=path_dt,
                            max_time=plans[k].max_trip, obstacles=(cylinder_of(config),))
        p = path["path"][:, 0].cpu()
        p = p[: int(torch.isfinite(p).all(-1).sum())]
        ax.plot(p[:, 0], p[:, 1], "-", color="#d7191c", lw=1.8,
                label=f"optimal, T_opt = {float(topt[i]):.1f} (path {float(path['arrival'][0]):.1f})")
        o = oracle.trajectories[:, i]
        o = o[torch.isfinite(o).all(-1)]
        ax.plot(o[:, 0], o[:, 1], "--", color="#d7191c", lw=1.0,
                label=f"oracle (Euler), {float(oracle.trip_time[i]):.1f}")
        r = rl.trajectories[:, i]
        r = r[torch.isfinite(r).all(-1)]
        ax.plot(r[:, 0], r[:, 1], "-", color="k", lw=1.5, label=f"RL, T_f = {float(rl.trip_time[i]):.1f}")
        ax.plot(*eps["start"][i].tolist(), "o", color="k", ms=5)
        ax.plot(*eps["target"][i].tolist(), "*", color="#1a9641", ms=11, mec="k")
        ax.set_title(f"{label} trip")
        ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return fig


def fig_naive_sensitivity(rows: list[dict]):
    """The naive swimmer's success under each task variant (`recipes/naive_sensitivity.py`): one horizontal bar per
    row, grouped by factor, with the letter's and the published value marked."""
    published, letter = PUBLISHED["naive"], LETTER["naive"][0]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.4, 0.34 * len(rows) + 1.4))
    factors = list(dict.fromkeys(r["factor"] for r in rows))
    colors = dict(zip(factors, ("#4a90c2", "#66a61e", "#e6ab02", "#7570b3"), strict=False))
    ys = range(len(rows))[::-1]
    for y, r in zip(ys, rows, strict=True):
        ax.barh(y, 100 * r["success_rate"], color=colors[r["factor"]])
        ax.annotate(f"{100 * r['success_rate']:.2f} %", (100 * r["success_rate"], y), xytext=(3, 0),
                    textcoords="offset points", va="center", fontsize=7)
    ax.axvspan(published[0] - published[1], published[0] + published[1], color="#d95f02", alpha=0.18,
               label=f"published {published[0]} ± {published[1]} %")
    ax.axvline(letter, color="k", ls="--", lw=0.8, label=f"letter {letter} %")
    ax.set_yticks(list(ys), [f"{r['factor']}: {r['label'].split(':')[0]}" for r in rows], fontsize=7)  # bounds: CSV
    ax.set_xlabel("naive success (%)")
    ax.set_title(f"naive heading, {rows[0]['episodes']:,} episodes per row (same episodes in every row)", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return fig


def fig_ablation_curves(panels: list[tuple[dict, dict, dict]]) -> Figure:
    """Each ablation's periodic-evaluation curves against its baseline's (`recipes/ablations.py`): one panel per
    ablation, ``(row, curves, baseline_curves)`` with ``row`` from `navrl.studies.ablations.compare`; baseline
    seeds grey, ablation seeds coloured, both final 5-seed means dashed."""
    plt = pyplot()
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.9 * rows), squeeze=False, sharey=True)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    colors = plt.get_cmap("tab10").colors
    for ax, (row, curves, baseline) in zip(axes.flat, panels, strict=False):
        for i, points in enumerate(baseline.values()):
            steps, values = zip(*points, strict=True)
            ax.plot(steps, [100 * v for v in values], "-", lw=0.9, color="0.65",
                    label="baseline seeds" if i == 0 else None)
        for i, (run, points) in enumerate(curves.items()):
            steps, values = zip(*points, strict=True)
            ax.plot(steps, [100 * v for v in values], "o-", ms=2.5, lw=1.1, color=colors[i % 10],
                    label=run.rsplit("_", 1)[-1])
        ax.axhline(row["baseline_mean_percent"], color="0.4", ls="--", lw=0.9,
                   label=f"baseline final {row['baseline_mean_percent']:.1f} %")
        ax.axhline(row["success_mean_percent"], color="k", ls="--", lw=0.9,
                   label=f"ablation final {row['success_mean_percent']:.1f} %")
        ax.set_title(f"{row['name']}\n" + textwrap.fill(row["what"], 60), fontsize=8)
        ax.set_xlabel("training episode")
        ax.set_ylim(0, 101)
        ax.legend(loc="upper left", fontsize=6)
    axes[0][0].set_ylabel("periodic evaluation success (%)")
    fig.tight_layout()
    return fig


def fig_wake_share(rows: list[dict]) -> Figure:
    """Success against the wake's Re for the four swimmers (`navrl.studies.ablations.wake_share`): one colour per
    swimmer; solid, trained on the wake swum through; dashed (dash-dotted), the Re = 400 (Re = 100) policies
    unchanged; dotted, velocity swimmers trained on the three wakes at once; seeds as dots, mean ± std as bars;
    the published Re = 400 values as stars."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    colors = dict(zip(("naive", "flow_blind", "vorticity", "velocity"), plt.get_cmap("tab10").colors, strict=False))
    styles = {"none": ("-", "no training"), "same": ("-", "trained on it"), "400": ("--", "trained at Re = 400"),
              "200": ((0, (5, 1, 1, 1)), "trained at Re = 200"), "100": ("-.", "trained at Re = 100"),
              "100+200+400": (":", "trained on all three")}
    for key in dict.fromkeys((r["swimmer"], r["trained_on"]) for r in rows):
        mine = sorted((r for r in rows if (r["swimmer"], r["trained_on"]) == key), key=lambda r: r["re"])
        swimmer, trained_on = key
        ls, how = styles.get(trained_on, ("-.", trained_on))
        c = colors.get(swimmer, "k")
        for r in mine:
            ax.plot([r["re"]] * len(r["per_seed_percent"]), r["per_seed_percent"], ".", color=c, alpha=0.35, ms=4)
        if trained_on in ("100", "200", "400"):  # one wake's policies: the curve runs through their own point
            own = float(trained_on)
            mine += [r for r in rows if (r["swimmer"], r["trained_on"], r["re"]) == (swimmer, "same", own)]
            mine.sort(key=lambda r: r["re"])
        ax.errorbar([r["re"] for r in mine], [r["success_mean_percent"] for r in mine],
                    yerr=[r["success_std_percent"] or 0 for r in mine], fmt="o", ls=ls, color=c, capsize=3, ms=4,
                    label=f"{swimmer_label(swimmer)}, {how}")
    for swimmer, (m, s) in PUBLISHED.items():
        ax.errorbar([400 * 1.06], [m], yerr=[s], fmt="*", color=colors.get(swimmer, "k"), ms=9, capsize=3,
                    label="published (Re = 400)" if swimmer == "naive" else None)
    res = sorted({r["re"] for r in rows})
    ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(res, [f"{re:g}" for re in res])
    ax.set_xlabel("Reynolds number of the wake swum through")
    ax.set_ylabel("deterministic success (%)")
    ax.set_ylim(0, 101)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7)
    fig.tight_layout()
    return fig


def fig_noise_robustness(summary: list[dict], title: str = "", on: str = "flow") -> Figure:
    """Success against sensor-noise level σ (`navrl.studies.noise`): per swimmer the 5-seed mean ± std as a line
    and band, each seed thin; σ on a symlog axis so σ = 0 shows; `on` says what the noise was on (its x label)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colors = {"flow_blind": "#7570b3", "vorticity": "#e6ab02", "velocity": "#1b9e77", "track": "#d95f02",
              "track_vorticity": "#e7298a"}
    for i, group in enumerate(dict.fromkeys(r["label"] for r in summary)):  # `summarize_sweep`'s groups
        rows = sorted((r for r in summary if r["label"] == group), key=lambda r: r["sigma"])
        swimmer, trained = rows[0]["swimmer"], rows[0]["trained_sigma"]
        sig = np.array([r["sigma"] for r in rows])
        mean = np.array([r["success_mean_percent"] for r in rows])
        std = np.array([r["success_std_percent"] or 0.0 for r in rows])
        c = colors.get(swimmer, plt.get_cmap("tab10").colors[i % 10])
        if trained:  # a noise-trained swimmer: its sensor set's colour, darker, dashed, its training σ marked
            from matplotlib.colors import to_rgb

            c = tuple(0.55 * np.asarray(to_rgb(c)))
            ax.axvline(trained, color=c, lw=0.8, ls=":", alpha=0.7)
        style = "s--" if trained else "o-"
        for seed_curve in np.array([r["per_seed_percent"] for r in rows]).T:
            ax.plot(sig, seed_curve, style[1:], lw=0.6, color=c, alpha=0.5)
        ax.fill_between(sig, mean - std, mean + std, color=c, alpha=0.18)
        name = swimmer_label(swimmer) + (f", trained at σ = {trained:g}" if trained else "")
        ax.plot(sig, mean, style, lw=1.8, ms=4, color=c, label=f"{name} ({rows[0]['runs']} seeds)")
    ax.set_xscale("symlog", linthresh=0.01 if on == "fixes" else 0.02)
    ax.set_xlabel("noise σ on the position fixes (D)" if on == "fixes" else "noise σ (× U∞ on u, v; × RMS ω on ω)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 101)
    ax.set_title(title or "success against sensor noise", fontsize=9)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig
