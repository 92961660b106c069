"""Pictures of the task: the vorticity field with swimmer paths (the letter's Fig. 4 style) and rollout animations."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import NavigationConfig
from .flows import Flow

SUCCESS_COLOR, FAILURE_COLOR = "#1a9641", "#d7191c"


def pyplot():
    """`matplotlib.pyplot` on the non-interactive Agg backend: every figure of the project goes through here.

    Why: the figures are written to files and TensorBoard from recipes, tests and spawned training processes, often
    on machines without a display; choosing Agg before pyplot is first imported keeps any of them from trying to
    open a window.  Imported on first call: importing the env does not import matplotlib.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_flow(
    ax,
    flow: Flow,
    t: float,
    config: NavigationConfig = NavigationConfig(),
    channel: str = "omega",
    vmax: float | None = None,
    alpha: float = 0.85,
):
    """Vorticity (or another channel) at flow time t, the cylinder, the navigation area and the two disks.

    `vmax` (colour range ±vmax) defaults to 3 for a stored wake and to twice the channel's RMS for an analytic
    flow."""
    from matplotlib.patches import Circle, Rectangle

    field = flow.snapshot(channel, t).cpu().numpy()
    if vmax is None:
        vmax = 2.0 * flow.rms(channel) if hasattr(flow, "rms") else 3.0
    x0, x1, y0, y1 = flow.bounds
    im = ax.imshow(
        field,
        origin="lower",
        extent=(x0, x1, y0, y1),
        cmap="RdBu_r",
        vmin=-vmax,
        vmax=vmax,
        alpha=alpha,
        interpolation="bilinear",
    )
    if config.cylinder_radius > 0:
        ax.add_patch(Circle((0, 0), config.cylinder_radius, color="0.35", zorder=3))
    ax0, ax1, ay0, ay1 = config.area
    pad = 0.025 * (ay1 - ay0)  # 0.3 D for the cylinder task
    ax.add_patch(Rectangle((ax0, ay0), ax1 - ax0, ay1 - ay0, fill=False, ls="--", lw=0.7, color="0.3"))
    ax.add_patch(Circle(config.start_center, config.start_radius, fill=False, color=FAILURE_COLOR, lw=1.0, ls=":"))
    ax.add_patch(Circle(config.target_center, config.target_radius, fill=False, color=SUCCESS_COLOR, lw=1.0, ls=":"))
    ax.set_xlim(ax0 - pad, ax1 + pad)
    ax.set_ylim(ay0 - pad, ay1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x / {config.length_unit}")
    ax.set_ylabel(f"y / {config.length_unit}")
    return im


def plot_trajectories(
    flow: Flow,
    trajectories: np.ndarray,
    success: np.ndarray,
    targets: np.ndarray | None = None,
    t: float = 0.0,
    config: NavigationConfig = NavigationConfig(),
    title: str | None = None,
    max_paths: int = 30,
    ax=None,
):
    """Paths over the vorticity field, green for successes and red for failures; returns the figure.

    trajectories: (T + 1, K, 2) positions, NaN after each episode's end (as `navrl.experiment.evaluation` returns them).
    """
    plt = pyplot()
    trajectories = np.asarray(trajectories)
    success = np.asarray(success).astype(bool)
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.5, 5.8))
    draw_flow(ax, flow, t, config)
    k = min(max_paths, trajectories.shape[1])
    for i in range(k):
        p = trajectories[:, i]
        p = p[np.isfinite(p).all(-1)]
        color = SUCCESS_COLOR if success[i] else FAILURE_COLOR
        ax.plot(p[:, 0], p[:, 1], color=color, lw=1.0, alpha=0.9)
        ax.plot(p[0, 0], p[0, 1], "o", color=color, ms=2.5)
        if targets is not None:
            ax.plot(targets[i, 0], targets[i, 1], "*", color=color, ms=5, mec="k", mew=0.3)
    rate = success.mean() if success.size else float("nan")
    ax.set_title(title or f"{k} example paths, success {rate:.1%} over {success.size} episodes")
    return fig if fig is not None else ax.figure


def render_frame(
    flow: Flow,
    t: float,
    path: np.ndarray,
    start: np.ndarray,
    target: np.ndarray,
    config: NavigationConfig = NavigationConfig(),
) -> np.ndarray:
    """One RGB frame (H, W, 3) of a swimmer's path so far over the flow at time t (gymnasium's render)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=80)
    draw_flow(ax, flow, t, config)
    ax.plot(path[:, 0], path[:, 1], "k-", lw=1.2)
    ax.plot(path[-1, 0], path[-1, 1], "ko", ms=4)
    ax.plot(*start, "o", color=FAILURE_COLOR, ms=4)
    ax.plot(*target, "*", color=SUCCESS_COLOR, ms=8, mec="k")
    ax.set_title(f"t = {t:.2f} D/U∞")
    fig.tight_layout()
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame


def animate_rollout(
    flow: Flow,
    trajectories: np.ndarray,
    success: np.ndarray,
    targets: np.ndarray,
    start_time: float,
    out: str | Path,
    config: NavigationConfig = NavigationConfig(),
    fps: int = 12,
    dpi: int = 80,
) -> Path:
    """Animate swimmers that started together at flow time `start_time`, over the moving flow, to GIF or MP4.

    trajectories: (T + 1, K, 2), NaN after each episode's end. MP4 needs ffmpeg on the PATH; GIF needs nothing.
    """
    plt = pyplot()
    from matplotlib import animation

    out = Path(out)
    trajectories = np.asarray(trajectories)
    n_frames = int(np.isfinite(trajectories[..., 0]).any(axis=1).sum())
    fig, ax = plt.subplots(figsize=(6.4, 5.0), dpi=dpi)
    im = draw_flow(ax, flow, start_time, config)
    colors = [SUCCESS_COLOR if s else FAILURE_COLOR for s in np.asarray(success).astype(bool)]
    lines = [ax.plot([], [], color=c, lw=1.2)[0] for c in colors]
    heads = [ax.plot([], [], "o", color=c, ms=4)[0] for c in colors]
    for c, tg in zip(colors, np.asarray(targets), strict=True):
        ax.plot(tg[0], tg[1], "*", color=c, ms=7, mec="k", mew=0.3)
    title = ax.set_title("")

    def update(k: int):
        t = start_time + k * config.dt
        im.set_data(flow.snapshot("omega", t).cpu().numpy())
        for i, (line, head) in enumerate(zip(lines, heads, strict=True)):
            p = trajectories[: k + 1, i]
            p = p[np.isfinite(p).all(-1)]
            line.set_data(p[:, 0], p[:, 1])
            head.set_data(p[-1:, 0], p[-1:, 1])
        title.set_text(f"t = {t:.1f} D/U∞, step {k}")
        return [im, *lines, *heads, title]

    anim = animation.FuncAnimation(fig, update, frames=n_frames, blit=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        writer = animation.PillowWriter(fps=fps)
    elif out.suffix.lower() == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            plt.close(fig)
            raise RuntimeError("MP4 output needs ffmpeg on the PATH; write a .gif instead")
        writer = animation.FFMpegWriter(fps=fps)
    else:
        plt.close(fig)
        raise ValueError(f"unsupported animation format {out.suffix!r}; use .gif or .mp4")
    anim.save(out, writer=writer)
    plt.close(fig)
    return out
