"""Globally time-optimal planning with full flow knowledge: the yardstick RL swimmers are judged against.

- `solve_time_to_reach` / `TimeToReach`: backward HJ time-to-reach T(x, t) on a grid, one solve per target
  (`solve_wake_target` for the navigation task); `scheme` holds the monotone upwind-in-control discretisation.
- `OracleHeading` / `oracle_policy`: the optimal feedback heading, as a function and as a TensorDict policy.
- `euler_rollout`: the environment's Euler dynamics (its own step functions) for batches of swimmers;
  `extract_path`: continuous paths.
- `wake`: the navigation task's grid, disks and solves, built from its `NavigationConfig` (`envs.navigation`).
- `solve_discrete`: exact DP on the Euler dynamics (Δt = 0.3), a same-dynamics cross-check.
- `analytic`: validation problems with known answers; `evaluate`: the wake acceptance check and its CLI.
"""

from .discrete import DiscreteValue, solve_discrete
from .geometry import Disk, Grid, obstacle_mask
from .oracle import OracleHeading, oracle_policy
from .rollout import HIT_OBSTACLE, LEFT_AREA, RUNNING, SUCCESS, RolloutResult, euler_rollout, extract_path
from .time_to_reach import TimeToReach, solve_time_to_reach, uniform_current_arrival
from .velocity import FlowVelocity, PointVelocity
from .wake import (
    CYLINDER,
    CYLINDER_RADIUS,
    DEFAULT_TASK,
    NAVIGATION_AREA,
    START_DISK,
    TARGET_DISK,
    TARGET_RADIUS,
    cylinder_of,
    obstacles_of,
    sample_episodes,
    solve_wake_target,
    start_disk_of,
    target_disk_of,
    wake_grid,
)

__all__ = [
    "CYLINDER",
    "CYLINDER_RADIUS",
    "DEFAULT_TASK",
    "HIT_OBSTACLE",
    "LEFT_AREA",
    "NAVIGATION_AREA",
    "RUNNING",
    "START_DISK",
    "SUCCESS",
    "TARGET_DISK",
    "TARGET_RADIUS",
    "DiscreteValue",
    "Disk",
    "FlowVelocity",
    "Grid",
    "OracleHeading",
    "PointVelocity",
    "RolloutResult",
    "TimeToReach",
    "euler_rollout",
    "cylinder_of",
    "obstacles_of",
    "extract_path",
    "obstacle_mask",
    "oracle_policy",
    "sample_episodes",
    "solve_discrete",
    "solve_time_to_reach",
    "solve_wake_target",
    "start_disk_of",
    "target_disk_of",
    "uniform_current_arrival",
    "wake_grid",
]
