"""One run's figures, logged while it trains (`navrl.experiment.run`) and drawn by `recipes/evaluate.py`: heading
field, training curve, evaluation paths; built on the env's drawing (`envs.navigation.render`).  The studies'
figures are `navrl.studies.figures`.

Each function returns its matplotlib figure (drawn on ``pyplot()``'s headless backend); the caller saves or logs it.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs.navigation import NavigationEnv
from envs.navigation.render import draw_flow, plot_trajectories, pyplot

from .evaluation import EvaluationResult

if TYPE_CHECKING:
    pass

__all__ = ["heading_field", "plot_evaluation", "plot_heading_field", "plot_training_curve"]


@torch.no_grad()
def heading_field(
    policy,
    sensors: str,
    target: tuple[float, float] = (5.0, 2.05),
    t: float = 0.0,
    shape: tuple[int, int] = (25, 33),
    env_kwargs: dict | None = None,
    warmup_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The policy's mean heading at a grid of positions for one target at flow time t: (x, y, θ) arrays.

    Each grid point is a swimmer starting there at time t, so it senses exactly what the env would show it.
    Points inside the cylinder come back as NaN.

    A swimmer that remembers its track (a sensor with ``uses_track``: ``track``, ``track_vorticity``) knows nothing
    of the flow before its first step, so its field at n = 0 is its blind first guess.  With ``warmup_steps`` k
    (default: 1 for such sensor sets, else 0) each swimmer starts at its grid point at t − kΔt, swims k steps with
    the policy's own heading, and the field is its heading at time t where those steps took it (x, y are then
    those positions, no longer a grid); a swimmer whose episode ended on the way is NaN.
    """
    ny, nx = shape
    env0 = NavigationEnv(1, sensors=sensors, **(env_kwargs or {}))
    x0, x1, y0, y1 = env0.config.area
    m = (y1 - y0) / 48  # 0.25 D inside the cylinder task's area
    xs = np.linspace(x0 + m, x1 - m, nx)
    ys = np.linspace(y0 + m, y1 - m, ny)
    xx, yy = np.meshgrid(xs, ys)
    pts = torch.tensor(np.column_stack([xx.ravel(), yy.ravel()]), dtype=torch.float32)
    n = pts.shape[0]
    env = NavigationEnv(n, sensors=sensors, flow=env0.flow, config=env0.config, compile_flow=False)
    # eager: a flow handed in may be a compiled one (a run's evaluation env), and this grid's size is not its batch
    if warmup_steps is None:
        warmup_steps = int(any(sensor.uses_track for sensor in env.sensors))
    inside = np.hypot(xx, yy) < env.config.cylinder_radius
    with (torch.compiler.set_stance("force_eager"), set_exploration_type(ExplorationType.DETERMINISTIC),
          torch.no_grad()):
        td = env.reset(TensorDict({"start": pts, "target": torch.tensor(target).expand(n, 2).clone(),
                                   "start_time": torch.full((n, 1), float(t) - warmup_steps * env.config.dt)}, [n]))
        ended = torch.zeros(n, dtype=torch.bool)
        for _ in range(warmup_steps):
            td = env.step(policy(td))["next"]
            ended |= td["done"].reshape(n).cpu()
        theta = policy(td)["action"].reshape(ny, nx).cpu().numpy().astype(float)
        if warmup_steps:
            xx, yy = (td["position"][:, i].reshape(ny, nx).cpu().numpy().astype(float) for i in (0, 1))
            theta[ended.reshape(ny, nx).numpy()] = np.nan
    theta[inside] = np.nan
    return xx, yy, theta


def plot_heading_field(policy, sensors: str, title: str | None = None, target=(5.0, 2.05), t: float = 0.0, ax=None,
                       env_kwargs: dict | None = None):
    """Arrows of the mean heading over the vorticity field at time t, for a fixed target (the letter's Fig. 5)."""
    plt = pyplot()
    env = NavigationEnv(1, sensors=sensors, **(env_kwargs or {}))  # its flow loaded once, for the field and the map
    xx, yy, theta = heading_field(policy, sensors, target, t,
                                  env_kwargs={**(env_kwargs or {}), "flow": env.flow, "config": env.config})
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.5, 5.8))
    draw_flow(ax, env.flow, t, env.config, alpha=0.6)
    ax.quiver(xx, yy, np.cos(theta), np.sin(theta), angles="xy", scale=40, width=0.0025, color="k")
    ax.plot(*target, "o", color="#1a9641", ms=10, mfc="none", mew=2)
    ax.set_title(title or f"heading field ({sensors}), target {target}, t = {t:g}")
    return fig if fig is not None else ax.figure


def plot_training_curve(returns: torch.Tensor, average: torch.Tensor, title: str = "", ax=None):
    """Cumulative reward per training episode (points) and its moving average (line), as in the letter's Fig. 2."""
    plt = pyplot()
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 3.8))
    idx = np.arange(1, len(returns) + 1)
    ax.plot(idx, returns.numpy(), ".", ms=1.2, alpha=0.35, color="tab:blue", rasterized=True)
    ax.plot(idx, average.numpy(), "-", lw=1.6, color="tab:red", label="201-episode average")
    ax.set_xlabel("training episode")
    ax.set_ylabel("cumulative reward")
    ax.set_title(title)
    ax.legend(loc="lower right")
    return fig if fig is not None else ax.figure


def plot_evaluation(result: EvaluationResult, flow, config, title: str | None = None, max_paths: int = 30):
    """Example paths of an evaluation over the vorticity field, coloured by outcome (the letter's Fig. 4)."""
    k = min(max_paths, result.trajectories.shape[1])
    rate = result.success_rate
    title = title or f"success {rate:.1%} over {result.episodes} episodes ({k} shown)"
    return plot_trajectories(flow, result.trajectories[:, :k].numpy(), result.success[:k].numpy(),
                             result.target[:k].numpy(), 0.0, config, title=title, max_paths=k)
