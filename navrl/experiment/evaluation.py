"""Deterministic evaluation of a policy on a fixed set of random episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from envs.navigation import EXIT, FAILURE_NAMES, TIMEOUT, NavigationEnv

#: the edges of the navigation area (x_min, x_max, y_min, y_max) by name, in that order; code i + 1 in `exit_side`
EXIT_SIDES = ("upstream", "downstream", "bottom", "top")
#: a timed-out episode's loop is located by its mean position over its last LOOP_WINDOW steps
LOOP_WINDOW = 50


def exit_side(end: torch.Tensor, area: tuple[float, float, float, float]) -> torch.Tensor:
    """Which edge of `area` each end position `(E, 2)` lies beyond: 1 … 4 for `EXIT_SIDES`, 0 inside. A position
    beyond two edges (a corner) counts for the one it overshoots farthest."""
    x0, x1, y0, y1 = area
    over = torch.stack([x0 - end[:, 0], end[:, 0] - x1, y0 - end[:, 1], end[:, 1] - y1], dim=-1)
    best, side = over.max(dim=-1)
    return torch.where(best > 0, side + 1, torch.zeros_like(side))


@dataclass
class EvaluationResult:
    """Per-episode outcomes of an evaluation, plus a few full trajectories for plots."""

    success: torch.Tensor  # (E,) bool
    failure: torch.Tensor  # (E,) int64 code, see envs.navigation.FAILURE_NAMES
    trip_time: torch.Tensor  # (E,) time to the end of the episode, D/U∞
    episode_return: torch.Tensor  # (E,)
    start: torch.Tensor  # (E, 2)
    target: torch.Tensor  # (E, 2)
    start_time: torch.Tensor  # (E,) flow time at the start (the shedding phase)
    trajectories: torch.Tensor  # (T + 1, K, 2) positions of the first K episodes, NaN after their end
    seed: int
    extra: dict = field(default_factory=dict)
    end_position: torch.Tensor | None = None  # (E, 2) where each episode ended (an exit: just past the edge)
    loop_centre: torch.Tensor | None = None  # (E, 2) mean position over the last LOOP_WINDOW steps (timeouts)
    area: tuple[float, float, float, float] | None = None  # the navigation area the exits are judged against

    @property
    def episodes(self) -> int:
        return int(self.success.numel())

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean())

    def failure_breakdown(self) -> dict[str, float]:
        """Fraction of all episodes ending in each way (success included)."""
        out = {"success": self.success_rate}
        for code, name in FAILURE_NAMES.items():
            if name != "none":
                out[name] = float((self.failure == code).float().mean())
        return out

    def exit_sides(self) -> torch.Tensor:
        """(E,) int64: 1 … 4 for the edge an exit crossed (`EXIT_SIDES`), 0 for every other episode."""
        if self.end_position is None or self.area is None:
            raise ValueError("this evaluation recorded no end positions")
        side = exit_side(self.end_position, self.area)
        return torch.where(self.failure == EXIT, side, torch.zeros_like(side))

    def end_breakdown(self) -> dict[str, float]:
        """Fraction of all episodes that exit through each edge: ``exit_upstream``, … (they sum to ``exit``)."""
        side = self.exit_sides()
        return {f"exit_{name}": float((side == i + 1).float().mean()) for i, name in enumerate(EXIT_SIDES)}

    def ends(self) -> dict:
        """Where the failures end, JSON-ready: per exit edge the fraction of all episodes and the 10/50/90 %
        points of where along the edge it is crossed (y for the x edges, x for the y edges); for timeouts the
        fraction and the 10/50/90 % points of their loop centres (x and y)."""
        side, out = self.exit_sides(), {}
        q = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)

        def points(v: torch.Tensor) -> list[float] | None:
            return [float(a) for a in torch.quantile(v.double(), q)] if v.numel() else None

        for i, name in enumerate(EXIT_SIDES):
            hit = side == i + 1
            along = self.end_position[hit, 1 if i < 2 else 0]
            out[f"exit_{name}"] = {"fraction": float(hit.float().mean()),
                                   "along_edge_p10_p50_p90": points(along),
                                   "along": "y" if i < 2 else "x"}
        loops = self.loop_centre[self.failure == TIMEOUT] if self.loop_centre is not None else torch.zeros(0, 2)
        out["timeout"] = {"fraction": float((self.failure == TIMEOUT).float().mean()),
                          "loop_centre_x_p10_p50_p90": points(loops[:, 0]),
                          "loop_centre_y_p10_p50_p90": points(loops[:, 1]), "loop_window_steps": LOOP_WINDOW}
        return out

    def trip_time_stats(self) -> dict[str, float]:
        """Trip time T_f of the successful episodes."""
        t = self.trip_time[self.success].double()
        if t.numel() == 0:
            return {"mean": math.nan, "std": math.nan, "median": math.nan, "p10": math.nan, "p90": math.nan}
        q = torch.quantile(t, torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64))
        return {
            "mean": float(t.mean()),
            "std": float(t.std()) if t.numel() > 1 else 0.0,
            "median": float(q[1]),
            "p10": float(q[0]),
            "p90": float(q[2]),
        }

    def summary(self) -> dict:
        """JSON-ready numbers."""
        return {
            "episodes": self.episodes,
            "seed": self.seed,
            "success_rate": self.success_rate,
            "outcomes": self.failure_breakdown(),
            "trip_time_success": self.trip_time_stats(),
            "mean_return": float(self.episode_return.mean()),
            **({"ends": self.ends(), "area": list(self.area)} if self.end_position is not None else {}),
            **self.extra,
        }


def _fixed_chunk(fixed: dict[str, torch.Tensor], first: int, take: int, n: int, device) -> TensorDict:
    """Rows first … first+take of the fixed episodes, padded to the env's n swimmers by repeating the last."""
    rows = torch.arange(first, first + n).clamp(max=first + take - 1)
    return TensorDict(
        {"start": fixed["start"][rows].float(), "target": fixed["target"][rows].float(),
         "start_time": fixed["start_time"][rows].float().reshape(n, 1)}, batch_size=[n], device=device)


#: evaluations run their episodes in batches of at most this many swimmers
EVAL_BATCH = 2500


def evaluation_swimmers(episodes: int) -> int:
    """The batch an evaluation of `episodes` runs in, ``min(episodes, EVAL_BATCH)``: what an env built for it
    should hold (`evaluate` resizes any other)."""
    return min(int(episodes), EVAL_BATCH)


@torch.no_grad()
def evaluate(
    env: NavigationEnv,
    policy: TensorDictModuleBase,
    episodes: int,
    seed: int,
    keep_trajectories: int = 100,
    deterministic: bool = True,
    progress: bool = False,
    fixed: dict[str, torch.Tensor] | None = None,
) -> EvaluationResult:
    """Run `episodes` episodes (in batches of `evaluation_swimmers(episodes)`), each exactly once, with the
    policy's mean action.

    The episodes (starts, targets, phases) depend only on `seed` and `episodes`, not on the policy or on the
    batch `env` was built with (an env of another size is resized: `NavigationEnv.resized`), so two
    policies evaluated with the same seed and count face the same episodes: with `EVAL_SEED` and 2,500 episodes,
    the common evaluation episodes of every study. `fixed` gives the episodes instead: {"start": (E, 2),
    "target": (E, 2), "start_time": (E,)} (flow time at the start).
    """
    if episodes < 1:
        raise ValueError("episodes must be positive")
    if fixed is not None:
        missing = {"start", "target", "start_time"} - set(fixed)
        if missing or any(len(fixed[k]) != episodes for k in ("start", "target", "start_time")):
            raise ValueError(f"fixed episodes need start, target and start_time for all {episodes} episodes")
    n = evaluation_swimmers(episodes)
    if env.batch_size[0] != n:
        env = env.resized(n)
    env.set_seed(seed)
    chunks = math.ceil(episodes / n)
    cols: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("success", "failure", "trip", "ret", "start", "target", "t0", "end", "loop")
    }
    traj_chunks: list[torch.Tensor] = []
    kept = 0
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = tqdm(total=episodes, desc="evaluating", disable=not progress, unit="ep")
    with set_exploration_type(exploration):
        for c in range(chunks):
            take = min(n, episodes - c * n)
            td: TensorDictBase = env.reset(None if fixed is None else _fixed_chunk(fixed, c * n, take, n, env.device))
            start, target, t0 = td["position"].clone(), td["target"].clone(), td["time"].reshape(-1).clone()
            want = min(take, keep_trajectories - kept)
            path = [td["position"][:want].clone()] if want > 0 else []
            ret = torch.zeros(n, device=env.device)
            # the last LOOP_WINDOW positions of every swimmer (a ring): a timed-out episode runs to the last step
            recent = td["position"].unsqueeze(0).repeat(LOOP_WINDOW, 1, 1)
            for step in range(env.config.max_steps):
                td = policy(td)
                nxt = env.step(td).get("next")
                ret += nxt["reward"].reshape(-1)
                recent[step % LOOP_WINDOW] = nxt["position"]
                if want > 0:
                    p = nxt["position"][:want].clone()
                    path.append(p)
                td = nxt
                if bool(env.swimmers.done.all()):
                    break
            s = env.swimmers
            cols["success"].append(s.success[:take].to("cpu", copy=True))
            cols["failure"].append(s.failure[:take].to("cpu", copy=True))
            cols["trip"].append(s.trip_time[:take].to("cpu", copy=True))
            cols["ret"].append(ret[:take].to("cpu", copy=True))
            cols["start"].append(start[:take].to("cpu", copy=True))
            cols["target"].append(target[:take].to("cpu", copy=True))
            cols["t0"].append(t0[:take].to("cpu", copy=True))
            cols["end"].append(s.position[:take].to("cpu", copy=True))
            cols["loop"].append(recent.mean(0)[:take].to("cpu", copy=True))
            if want > 0:
                traj = torch.stack(path).cpu()  # (steps + 1, want, 2)
                steps = s.steps[:want].cpu()
                t_idx = torch.arange(traj.shape[0]).unsqueeze(-1)
                traj[t_idx.expand(-1, want) > steps.unsqueeze(0)] = math.nan
                traj_chunks.append(traj)
                kept += want
            bar.update(take)
    bar.close()
    if traj_chunks:
        length = max(t.shape[0] for t in traj_chunks)
        traj_chunks = [torch.cat([t, t.new_full((length - t.shape[0], *t.shape[1:]), math.nan)]) for t in traj_chunks]
        trajectories = torch.cat(traj_chunks, dim=1)
    else:
        trajectories = torch.zeros(0, 0, 2)
    cat = lambda k: torch.cat(cols[k])  # noqa: E731
    return EvaluationResult(
        cat("success"),
        cat("failure"),
        cat("trip"),
        cat("ret"),
        cat("start"),
        cat("target"),
        cat("t0"),
        trajectories,
        seed,
        end_position=cat("end"),
        loop_centre=cat("loop"),
        area=tuple(float(a) for a in env.config.area),
    )
