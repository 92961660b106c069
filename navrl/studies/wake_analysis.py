"""The wake the swimmers cross: how fast its vortex street travels, and the episode that rides it longest.

The reproduction study (`recipes/reproduce.py`) reports the street's convection speed ``U_c`` beside the success
table and draws one velocity-swimmer path in the frame moving at ``U_c`` (`navrl.studies.figures.fig_wake_frame`):
in that frame the shed vortices stand still, which is where a swimmer that surfs them shows it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs.flow import FlowField
from envs.navigation import NavigationConfig, NavigationEnv
from navrl.experiment.evaluation import EvaluationResult

__all__ = ["WAKE_BAND", "convection_speed", "pick_wake_path", "replay_episode"]

#: half-width of the wake band |y| < WAKE_BAND (in D) where a path counts as "inside the wake"
WAKE_BAND = 1.5


def convection_speed(flow: FlowField, x_range: tuple[float, float] = (3.0, 12.0),
                     rows: tuple[float, ...] = (-0.6, 0.0, 0.6), lags: tuple[int, ...] = (2, 4, 6, 8)) -> dict:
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
    band = flow.data[:, (y > -WAKE_BAND) & (y < WAKE_BAND)][:, :, sel, k].double().cpu().numpy()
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
def replay_episode(policy: TensorDictModuleBase, sensors: str, start, target, start_time: float,
                   task: NavigationConfig | None = None) -> dict[str, np.ndarray]:
    """One deterministic episode from a given start, target and flow time: positions, headings, times, success.

    Why a replay and not the evaluation's record: `evaluate` keeps positions only, and the wake figure draws the
    heading at every step.  The episode is TorchRL's own `env.rollout` from the given reset, so it is the very
    episode the evaluation ran (same env dynamics, the policy's mean action).
    """
    env = NavigationEnv(1, sensors=sensors, compile_flow=False, config=task)
    td = env.reset(TensorDict({"start": torch.as_tensor(start, dtype=torch.float32).reshape(1, 2),
                               "target": torch.as_tensor(target, dtype=torch.float32).reshape(1, 2),
                               "start_time": torch.tensor([[float(start_time)]])}, [1]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        steps = env.rollout(env.config.max_steps, policy, tensordict=td, auto_reset=False)[0]  # (T,) of swimmer 0
    last = steps[-1]["next"]
    return {"position": torch.cat([steps["position"], last["position"][None]]).numpy(),
            "heading": steps["action"].reshape(-1).numpy().astype(float),
            "time": torch.cat([steps["time"].reshape(-1), last["time"].reshape(-1)]).numpy().astype(float),
            "success": bool(last["success"].all())}


def pick_wake_path(res: EvaluationResult, policy: TensorDictModuleBase, sensors: str,
                   task: NavigationConfig | None = None) -> dict[str, np.ndarray]:
    """A successful evaluation episode that spends longest inside the wake, replayed step by step (headings)."""
    best, best_steps = 0, -1
    traj = res.trajectories.numpy()
    for i in range(traj.shape[1]):
        p = traj[:, i]
        p = p[np.isfinite(p).all(-1)]
        steps = int((np.abs(p[:, 1]) < WAKE_BAND).sum()) if bool(res.success[i]) else -1
        if steps > best_steps:
            best, best_steps = i, steps
    return replay_episode(policy, sensors, res.start[best], res.target[best], float(res.start_time[best]), task)
