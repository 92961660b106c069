"""How the naive policy's success depends on how the task judges arrival: radius, rule, time limit, area.

The naive heading θ = atan2(Δy, Δx) knows nothing of the flow, so its success rate measures the task, not a
learner: it is the cheapest check of which task definition a published number was measured on.  Every variant
faces the same evaluation episodes (same seed and count: the starts, targets and phases do not depend on the
task's numbers), so the rows differ only by the rule that changed.  Run by `recipes/naive_sensitivity.py`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from tqdm import tqdm

from envs.navigation import NavigationConfig, NavigationEnv, task_preset
from navrl.experiment.evaluation import evaluate, evaluation_swimmers
from navrl.experiment.policies import naive_policy

__all__ = ["Variant", "sensitivity_variants", "naive_sensitivity"]


@dataclass(frozen=True)
class Variant:
    """One row of the table: which factor it varies, a label, and the task it evaluates."""

    factor: str
    label: str
    task: NavigationConfig


def sensitivity_variants(flow_bounds: tuple[float, float, float, float] | None = None) -> list[Variant]:
    """The rows: success radius D/12, D/6, D/4 × arrival at the step's end or along its segment (400 steps, our
    area); time limit 100, 200, 400 steps; our navigation area vs the whole stored flow window (each at D/12 and
    D/6, step ends).  `flow_bounds`: the stored window (default: the packaged dataset's)."""
    letter = task_preset("letter")
    bounds = flow_bounds if flow_bounds is not None else NavigationEnv(1, sensors="flow_blind").flow.bounds
    radii = {"D/12": 1 / 12, "D/6": 1 / 6, "D/4": 1 / 4}
    rows = []
    for rname, r in radii.items():
        for arrival, aname in (("step_end", "step end"), ("segment", "along the step")):
            rows.append(Variant("radius x arrival", f"{rname}, {aname}",
                                replace(letter, success_radius=r, arrival=arrival)))
    for rname in ("D/12", "D/6"):
        for steps in (100, 200, 400):
            rows.append(Variant("time limit", f"{rname}, {steps} steps ({steps * letter.dt:g} D/U∞)",
                                replace(letter, success_radius=radii[rname], max_steps=steps)))
    area = tuple(round(v, 6) for v in bounds)
    for rname in ("D/12", "D/6"):
        for aname, a in (("ours", letter.area), ("stored window", area)):
            x0, x1, y0, y1 = a
            rows.append(Variant("navigation area", f"{rname}, {aname}: x ∈ [{x0:g}, {x1:g}], y ∈ [{y0:g}, {y1:g}]",
                                replace(letter, success_radius=radii[rname], area=a)))
    return rows


def naive_sensitivity(episodes: int, seed: int, variants: list[Variant] | None = None,
                      progress: bool = True) -> list[dict]:
    """Naive success (and how the failures ended) for every variant over the same `episodes` episodes."""
    variants = variants if variants is not None else sensitivity_variants()
    flow = NavigationEnv(evaluation_swimmers(episodes), sensors="flow_blind").flow  # loaded once for every row
    policy = naive_policy()
    rows = []
    for v in tqdm(variants, desc="naive sensitivity", unit="variant", disable=not progress):
        env = NavigationEnv(evaluation_swimmers(episodes), sensors="flow_blind", flow=flow, config=v.task)
        res = evaluate(env, policy, episodes, seed=seed, keep_trajectories=0)
        rows.append({"factor": v.factor, "label": v.label, "success_rate": res.success_rate,
                     "successes": int(res.success.sum()), "episodes": res.episodes,
                     "outcomes": res.failure_breakdown(), "success_radius": v.task.success_radius,
                     "arrival": v.task.arrival, "max_steps": v.task.max_steps, "area": list(v.task.area)})
    return rows
