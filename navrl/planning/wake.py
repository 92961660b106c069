"""The navigation task's planning setup: grid over the navigation area, cylinder obstacle, start and target disks,
episode sampling, and one call that solves T for a target in the Re = 400 wake.

Every number comes from the task's `NavigationConfig` (`envs.navigation.config`, the one definition of the task;
default `DEFAULT_TASK`, the letter's: area x ∈ [−2, 14], y ∈ [−6, 6]; cylinder radius 0.5 at the origin; start
disk of diameter 4 at (5, −2.05), target disk at (5, +2.05); success radius 1/12; U_swim = 0.8; Δt = 0.3 and a
400-step limit). The upper-case names below are that task's values, derived from it, for callers that name them.
"""

from __future__ import annotations

from typing import Literal

import torch

from envs.navigation.config import TASKS, NavigationConfig
from envs.navigation.dynamics import sample_disk

from .geometry import Area, Disk, Grid
from .time_to_reach import TimeToReach, solve_time_to_reach

#: the task the planner sets up when none is given: the letter's
DEFAULT_TASK: NavigationConfig = TASKS["letter"]
#: 1/16 D puts the planning grid's nodes on the packaged dataset's nodes
DEFAULT_SPACING = 1.0 / 16.0


def default_spacing(config: NavigationConfig = DEFAULT_TASK) -> float:
    """The planning grid's spacing for a task: 1/16 D on the cylinder tasks (the packaged dataset's nodes), else the
    navigation area's height / 192 (L/192 on the double gyre: its L/50 arrival disk is ~4 cells across)."""
    if config.cylinder_radius > 0:
        return DEFAULT_SPACING
    return (config.area[3] - config.area[2]) / 192.0


def start_disk_of(config: NavigationConfig = DEFAULT_TASK) -> Disk:
    """The disk the task draws starts from."""
    return Disk(float(config.start_center[0]), float(config.start_center[1]), float(config.start_radius))


def target_disk_of(config: NavigationConfig = DEFAULT_TASK) -> Disk:
    """The disk the task draws targets from (not the arrival radius: that is `config.success_radius`)."""
    return Disk(float(config.target_center[0]), float(config.target_center[1]), float(config.target_radius))


def cylinder_of(config: NavigationConfig = DEFAULT_TASK) -> Disk:
    """The cylinder at the origin as an obstacle (the env's collision: ‖X‖ < radius)."""
    return Disk(0.0, 0.0, float(config.cylinder_radius))


def obstacles_of(config: NavigationConfig = DEFAULT_TASK) -> tuple[Disk, ...]:
    """The task's obstacles: the cylinder, or none where the task has no cylinder (radius 0: the double gyre)."""
    return (cylinder_of(config),) if config.cylinder_radius > 0 else ()


NAVIGATION_AREA: Area = DEFAULT_TASK.area
CYLINDER_RADIUS: float = DEFAULT_TASK.cylinder_radius
TARGET_RADIUS: float = DEFAULT_TASK.success_radius
START_DISK, TARGET_DISK, CYLINDER = start_disk_of(), target_disk_of(), cylinder_of()


def wake_grid(
    spacing: float = DEFAULT_SPACING, area: Area | None = None, config: NavigationConfig = DEFAULT_TASK
) -> Grid:
    """The planning grid over the task's navigation area (or `area`); 1/16 D puts its nodes on the dataset's."""
    return Grid.from_spacing(area if area is not None else config.area, spacing)


def draw_disk(disk: Disk, n: int, generator: torch.Generator) -> torch.Tensor:
    """n points uniform over the disk's area, (n, 2) float64: the env's own draw (`envs.navigation.dynamics.
    sample_disk`, float32) widened, so an env episode given these starts begins exactly at them."""
    return sample_disk(n, disk.center, disk.radius, generator).double()


def sample_episodes(
    n_targets: int, episodes_per_target: int, period: float, seed: int,
    start_disk: Disk | None = None, target_disk: Disk | None = None, *, config: NavigationConfig = DEFAULT_TASK,
) -> dict[str, torch.Tensor]:
    """K targets from the target disk, and for each of them starts from the start disk and start phases in [0, P).

    The disks default to the task's (`config`). Returns {"targets": (K, 2), "start": (K·E, 2), "target": (K·E, 2),
    "phase": (K·E,), "plan": (K·E,)}; drawn with a dedicated generator so the same seed gives the same episodes
    everywhere.
    """
    if n_targets < 1 or episodes_per_target < 1:
        raise ValueError("need at least one target and one episode per target")
    start_disk = start_disk if start_disk is not None else start_disk_of(config)
    target_disk = target_disk if target_disk is not None else target_disk_of(config)
    g = torch.Generator().manual_seed(seed)
    targets = draw_disk(target_disk, n_targets, g)
    n = n_targets * episodes_per_target
    starts = draw_disk(start_disk, n, g)
    phase = period * torch.rand(n, generator=g, dtype=torch.float64)
    plan = torch.arange(n_targets).repeat_interleave(episodes_per_target)
    return {"targets": targets, "start": starts, "target": targets[plan], "phase": phase, "plan": plan}


def solve_wake_target(
    flow,
    target: tuple[float, float],
    *,
    config: NavigationConfig = DEFAULT_TASK,
    spacing: float = DEFAULT_SPACING,
    speed: float | None = None,
    target_radius: float | None = None,
    needed: Disk | torch.Tensor | Literal["start"] | None = "start",
    max_trip: float | None = None,
    order: int = 2,
    compile: bool = True,
    n_store: int | None = None,
    device: torch.device | str | None = None,
    progress: bool = True,
) -> TimeToReach:
    """T(x, t) for one target of the navigation task `config` in `flow` (an `envs.FlowField` holding u and v).

    The grid covers the task's area with the cylinder as the obstacle; `speed` defaults to the task's swim speed
    and `target_radius` to its success radius (the end constraint). `needed` (default ``"start"``: the task's start
    disk) lets the march stop once every start's T is final; pass None for the full fixed point over the whole
    area. `max_trip` defaults to the task's time limit (400 steps × 0.3 for the letter), so an infinite T means "not
    reachable within an episode". `n_store` defaults to the dataset's snapshots per period.
    """
    if hasattr(flow, "check_covers"):
        flow.check_covers(config.area)  # the grid's velocities must be the flow's, not its clamped edge
    return solve_time_to_reach(
        flow,
        Disk(float(target[0]), float(target[1]), target_radius if target_radius is not None else config.success_radius),
        wake_grid(spacing, config=config),
        obstacles_of(config),
        speed=speed if speed is not None else config.swim_speed,
        n_store=n_store if n_store is not None else int(flow.n_t),
        max_trip=max_trip if max_trip is not None else config.time_limit,
        order=order,
        compile=compile,
        needed=start_disk_of(config) if isinstance(needed, str) and needed == "start" else needed,
        device=device if device is not None else flow.device,
        progress=progress,
    )

