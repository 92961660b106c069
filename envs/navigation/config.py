"""Every number of the navigation task (see docs/environment.md), with the letter's values as defaults.

Two named presets (`TASKS`): ``"letter"`` is `NavigationConfig()` exactly as the arXiv letter states it (success
within D/12); ``"published"`` is the peer-reviewed version of the same study (Nature Communications 12, 7143, 2021),
which states the arrival radius as D/6 for the RL episodes and the optimal-control end constraint alike (see
`docs/study.md`).  Every result says which task it was measured on: `task_name(config)` gives the preset's name,
or ``"custom"`` for any other numbers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class NavigationConfig:
    """Task geometry, dynamics and reward. Lengths in D, velocities in U∞, time in D/U∞.

    Letter values: swim speed 0.8, Δt = 0.3, disks 4 D across centred 5 D downstream and 2.05 D off the axis,
    success within D/12, reward −Δt + 10·(progress)/U_swim + 200 on success. Project choices: start below and
    target above, navigation area x ∈ [−2, 14], y ∈ [−6, 6], a 400-step time limit (truncation, not failure).
    """

    swim_speed: float = 0.8
    dt: float = 0.3
    start_center: tuple[float, float] = (5.0, -2.05)
    target_center: tuple[float, float] = (5.0, 2.05)
    start_radius: float = 2.0
    target_radius: float = 2.0
    success_radius: float = 1.0 / 12.0
    area: tuple[float, float, float, float] = (-2.0, 14.0, -6.0, 6.0)
    cylinder_radius: float = 0.5
    max_steps: int = 400
    progress_weight: float = 10.0
    success_bonus: float = 200.0
    random_phase: bool = True
    #: on success count the last ≤ D/12 to the target as covered, so that an episode's return is exactly
    #: −T_f + w‖X_start − X_target‖/U_swim + bonus (the letter's eq. 4); False uses eq. 3 literally, whose sum
    #: differs from eq. 4 by w·‖X_N − X_target‖/U_swim ≤ 1.04
    exact_total_reward: bool = True
    #: how arrival is judged: ``"step_end"`` (the letter: the position after each Euler step lies within the success
    #: radius) or ``"segment"`` (the straight segment a step sweeps comes within it: closest approach)
    arrival: str = "step_end"
    #: the flow the swimmers cross (`envs.navigation.flows`): ``"cylinder_re400"`` (the packaged wake),
    #: ``"double_gyre"`` (analytic, built for this task's swim speed), a generated wake's name
    #: (``"cylinder_re100_n32_d-16_22_16"``, `envs.flow.wakes`), a dataset path, or members joined by commas
    flow: str = "cylinder_re400"

    def __post_init__(self) -> None:
        if self.arrival not in ARRIVAL_RULES:
            raise ValueError(f"arrival must be one of {ARRIVAL_RULES}, got {self.arrival!r}")
        if self.success_radius <= 0:
            raise ValueError(f"success_radius must be positive, got {self.success_radius}")
        if self.swim_speed <= 0 or self.dt <= 0:
            raise ValueError("swim_speed and dt must be positive")
        if self.cylinder_radius < 0:
            raise ValueError(f"cylinder_radius must be non-negative (0: no cylinder), got {self.cylinder_radius}")
        if self.max_steps < 1:
            raise ValueError("max_steps must be at least 1")
        x0, x1, y0, y1 = self.area
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"empty navigation area {self.area}")
        for name in ("start", "target"):
            (cx, cy), r = getattr(self, f"{name}_center"), getattr(self, f"{name}_radius")
            if r < 0 or cx - r < x0 or cx + r > x1 or cy - r < y0 or cy + r > y1:
                raise ValueError(f"the {name} disk must lie inside the navigation area")
            if self.cylinder_radius > 0 and (cx * cx + cy * cy) ** 0.5 < r + self.cylinder_radius:
                raise ValueError(f"the {name} disk overlaps the cylinder")

    @property
    def time_limit(self) -> float:
        return self.max_steps * self.dt

    @property
    def length_unit(self) -> str:
        """What lengths are measured in, for labels: D (the cylinder's diameter) or L (the gyre's size)."""
        return "D" if self.cylinder_radius > 0 else "L"


#: how arrival can be judged (`NavigationConfig.arrival`)
ARRIVAL_RULES = ("step_end", "segment")

#: the double gyre's task (docs/flow.md, "The double gyre"): lengths in L, velocities in U_swim, time in L / U_swim.
#: The published version gives the disks (diameter L/2 at (3L/2, L/2) and (L/2, L/2)), the random phase and the
#: L/50 arrival; U_swim, Δt and the time limit are not stated: U_swim = 1 only sets the time unit (the flow is built
#: for it: A = 2 U_swim / 3, ω = 20π U_swim / 3L); Δt = 0.01 L/U_swim is 30 steps per flow period 0.3 and a step
#: of half the arrival radius; 300 steps (3 L/U_swim: three straight crossings, 10 flow periods) is the time limit.
#: The naive heading's success hardly moves with either (docs/flow.md, "The double gyre": measured)
DOUBLE_GYRE = NavigationConfig(
    swim_speed=1.0,
    dt=0.01,
    start_center=(1.5, 0.5),
    target_center=(0.5, 0.5),
    start_radius=0.25,
    target_radius=0.25,
    success_radius=1.0 / 50.0,
    area=(0.0, 2.0, 0.0, 1.0),
    cylinder_radius=0.0,
    max_steps=300,
    flow="double_gyre",
)

#: the named tasks: the letter's cylinder task (D/12) and the published version's (D/6) — nothing else differs
#: between the texts for the cylinder task (swim speed, Δt, disks, reward and the network are the same in both) —
#: and the published version's second flow, the double gyre
TASKS: dict[str, NavigationConfig] = {
    "letter": NavigationConfig(),
    "published": NavigationConfig(success_radius=1.0 / 6.0),
    "double_gyre": DOUBLE_GYRE,
}


def task_preset(name: str, **overrides) -> NavigationConfig:
    """The named task (`TASKS`), optionally with some numbers changed (then `task_name` says ``"custom"``)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}: choose one of {', '.join(TASKS)}")
    return replace(TASKS[name], **overrides) if overrides else TASKS[name]


def task_name(config: NavigationConfig) -> str:
    """The preset `config` equals (``"letter"``, ``"published"``), else ``"custom"``."""
    for name, preset in TASKS.items():
        if preset == config:
            return name
    return "custom"


def task_numbers(config: NavigationConfig) -> dict:
    """Every number of the task as plain JSON values (tuples as lists): `NavigationConfig(**...)` inverts it once
    the lists are tuples again.  The flow is recorded by its name (`envs.flow.wakes.flow_name`: a path to
    our solver's wake becomes the wake's name), so that the record builds the same task on another machine."""
    from ..flow.wakes import flow_name  # HDF5 and the solver's numbers only when a task is recorded

    numbers = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}
    numbers["flow"] = flow_name(config.flow)
    return numbers


def task_record(config: NavigationConfig) -> dict:
    """What a summary stores about its task: the preset's name and every number."""
    return {"name": task_name(config), **task_numbers(config)}


def resolve_task(config: NavigationConfig | None, task: str | None, overrides: dict | None = None) -> NavigationConfig:
    """The task an env is built for: `config`, or the preset named `task` (default ``"letter"``), with keyword
    `overrides` of its numbers; giving both `config` and `task` is an error (which one would win?)."""
    if config is not None and task is not None:
        raise ValueError(f"give config or task, not both (task={task!r})")
    config = config if config is not None else task_preset(task or "letter")
    return replace(config, **overrides) if overrides else config
