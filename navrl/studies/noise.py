"""Robustness to sensor noise: trained swimmers evaluated with Gaussian noise on what they sense of the flow.

At each noise level σ a policy is evaluated on the same common evaluation episodes (starts, targets and phases
drawn once at σ = 0 with the common seed, then given to every level), its flow sensors reading the true value plus
N(0, (σ s_c)²) for each channel c, where s_c is the flow's scale of that channel
(`envs.navigation.flows.channel_scales` over the task's area: U∞ for u and v, the RMS vorticity for ω). Δx, Δy
stay exact, so a flow-blind swimmer is unaffected by construction: it is evaluated once and its row repeated,
marked ``noise_free_sensors``.  Each row also carries ``trained_sigma``, the σ the policy was trained with
(`trained_noise`), and the summary keeps an exact-trained and a noise-trained swimmer of one sensor set apart
(``label``: ``velocity`` and ``velocity, trained at σ 0.1``), so one sweep answers whether training with noise buys
robustness.  A curve is called monotone when success never rises by more than its binomial
standard error between consecutive levels (more noise should not help).

``on="fixes"`` sweeps the other error a swimmer can have: Gaussian noise of std σ D on every position fix it reads
(`envs.navigation.sensors.fix_noise`: Δx, Δy, and the remembered previous fix of a ``track`` swimmer), flow sensors
exact; every swimmer is affected then, the flow-blind one too.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from envs.navigation import NavigationConfig, NavigationEnv, fix_noise, task_numbers
from envs.navigation.flows import channel_scales
from navrl.experiment.config import EVAL_SEED
from navrl.experiment.evaluation import evaluate, evaluation_swimmers
from navrl.experiment.export import env_for, load_policy, task_config

from .study import mean_std

__all__ = ["FIX_NOISE_LEVELS", "NOISE_LEVELS", "NOISE_TARGETS", "monotone", "noise_sweep", "summarize_sweep",
           "sweep_label", "trained_noise"]

#: the noise levels σ of the sweep (× each channel's scale)
NOISE_LEVELS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.5)
#: the levels of a sweep over position-fix noise (σ in D)
FIX_NOISE_LEVELS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2)
#: what a sweep perturbs: the flow sensors (σ × each channel's scale) or the position fixes (σ in D)
NOISE_TARGETS = ("flow", "fixes")


def _swimmer_seed(path: Path, payload: dict) -> tuple[str, str]:
    stem = path.stem
    seed = stem.rsplit("_seed", 1)[1] if "_seed" in stem else ""
    return payload["sensors"], seed


def trained_noise(path: str | Path, payload: dict) -> float:
    """The σ a policy's flow sensors were trained with: the policy file's own record (``sensor_noise``, written since
    it was added), else the run's ``config.json`` beside a run's ``policy.pt``, else the config of the study whose
    ``policies/`` folder holds the file (``summary.json``), else 0 (files from before training with noise existed)."""
    if "sensor_noise" in payload:
        return float(payload["sensor_noise"])
    path = Path(path)
    for source, key in ((path.parent / "config.json", None), (path.parent.parent / "summary.json", "study")):
        if source.is_file():
            try:
                data = json.loads(source.read_text())
                return float((data[key]["config"] if key else data).get("sensor_noise", 0.0))
            except (ValueError, KeyError, TypeError, AttributeError):
                continue
    return 0.0


def sweep_label(swimmer: str, trained_sigma: float) -> str:
    """How a swimmer is named in the summary and the figure: its sensor set, and its training noise if any."""
    return swimmer if not trained_sigma else f"{swimmer}, trained at σ {trained_sigma:g}"


def noise_sweep(
    policies: Sequence[str | Path],
    sigmas: Sequence[float] = NOISE_LEVELS,
    episodes: int = 12_500,
    task: NavigationConfig | None = None,
    seed: int = EVAL_SEED,
    progress: bool = True,
    cache: Path | None = None,
    on: str = "flow",
) -> list[dict]:
    """One row per (policy file, σ): swimmer, seed, σ, success rate, the outcome fractions and the noise stds used.

    `task` defaults to each policy's own; the flow is loaded once per policy (its sensors' channels). With `cache`,
    every row is also written there as it is measured and read back instead of measured again (a stopped sweep
    continues where it stopped; the key holds the policy, σ, episodes, seed and task; such rows are marked
    ``from_cache``)."""
    if not policies:
        raise ValueError("no policy files given")
    if episodes < 1 or not sigmas or any(s < 0 for s in sigmas):
        raise ValueError("need episodes >= 1 and non-negative noise levels")
    if on not in NOISE_TARGETS:
        raise ValueError(f"on must be one of {NOISE_TARGETS}, got {on!r}")
    rows: list[dict] = []
    bar = tqdm(total=len(policies) * len(sigmas), desc="noise sweep", unit="point", disable=not progress)
    for path in map(Path, policies):
        module, payload = load_policy(path)
        config = task if task is not None else task_config(payload)
        trained = trained_noise(path, payload)  # a property of the file, so also set on rows read back
        keys = {sigma: _cache_file(cache, path, sigma, episodes, seed, config, on) for sigma in sigmas}
        if cache is not None and all(k.exists() for k in keys.values()):
            rows += [{**json.loads(keys[sigma].read_text()), "trained_sigma": trained, "from_cache": True}
                     for sigma in sigmas]
            bar.update(len(sigmas))
            continue
        swimmer, run_seed = _swimmer_seed(path, payload)
        env0 = env_for(payload, evaluation_swimmers(episodes), config=config)
        clean = evaluate(env0, module, episodes, seed=seed, keep_trajectories=0)
        fixed = {"start": clean.start, "target": clean.target, "start_time": clean.start_time}
        scales = channel_scales(env0.flow, config.area)
        affected = any(s.reads_fix if on == "fixes" else s.senses_flow for s in env0.sensors)
        for sigma in sigmas:
            if sigma == 0 or not affected:
                res = clean
            else:
                noisy = ({"sensors": fix_noise(env0.sensors, sigma)} if on == "fixes"
                         else {"sensors": payload["sensors"], "relative_noise": sigma})
                env = NavigationEnv(env0.batch_size[0], config=config, flow=env0.flow, **noisy)
                res = evaluate(env, module, episodes, seed=seed, keep_trajectories=0, fixed=fixed)
            used = ({"fix": sigma} if on == "fixes" else
                    {c: sigma * scales[c] for s in env0.sensors for c in s.channels})
            rows.append({"policy": str(path), "swimmer": swimmer, "seed": run_seed, "sigma": float(sigma),
                         "episodes": res.episodes, "success_rate": res.success_rate,
                         "outcomes": res.failure_breakdown(), "noise_std": used,
                         "noise_free_sensors": not affected, "noise_on": on, "trained_sigma": trained,
                         "from_cache": False})
            if cache is not None:
                keys[sigma].parent.mkdir(parents=True, exist_ok=True)
                keys[sigma].write_text(json.dumps(rows[-1]))
            bar.update()
    bar.close()
    return rows


def _cache_file(cache: Path | None, policy: Path, sigma: float, episodes: int, seed: int,
                config: NavigationConfig, on: str = "flow") -> Path:
    if cache is None:
        return Path()
    key = f"{policy.resolve()}|{episodes}|{seed}|{task_numbers(config)}" + ("" if on == "flow" else f"|{on}")
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    return Path(cache) / f"{policy.stem}_sigma{sigma:g}_{digest}.json"


def monotone(points: Sequence[tuple[float, float]], episodes: int) -> bool:
    """Success (fractions) against increasing σ never rises by more than one binomial standard error."""
    pts = sorted(points)
    for (_, a), (_, b) in zip(pts, pts[1:], strict=False):
        se = math.sqrt(max(a * (1 - a), 1e-12) / max(episodes, 1))
        if b > a + se:
            return False
    return True


def summarize_sweep(rows: Sequence[dict]) -> list[dict]:
    """Per (swimmer, training σ, σ): the mean ± std over seeds of the success (percent), the seeds' values, and
    whether each seed's curve and the mean curve are monotone.  Rows measured before ``trained_sigma`` existed
    count as exact-trained."""
    by: dict[tuple[str, float], dict[float, list[tuple[str, float, int]]]] = {}
    for r in rows:
        group = (r["swimmer"], float(r.get("trained_sigma", 0.0)))
        by.setdefault(group, {}).setdefault(r["sigma"], []).append((r["seed"], r["success_rate"], r["episodes"]))
    out = []
    for (swimmer, trained), levels in by.items():
        seeds = sorted({s for vals in levels.values() for s, _, _ in vals})
        per_seed = {s: [(sig, v) for sig, vals in levels.items() for ss, v, _ in vals if ss == s] for s in seeds}
        episodes = min(e for vals in levels.values() for _, _, e in vals)
        seeds_monotone = all(monotone(p, episodes) for p in per_seed.values())
        mean_curve = [(sig, sum(v for _, v, _ in vals) / len(vals)) for sig, vals in levels.items()]
        mean_monotone = monotone(mean_curve, episodes * len(seeds))
        for sigma in sorted(levels):
            values = [100 * v for _, v, _ in levels[sigma]]
            m, s = mean_std(values)
            out.append({"swimmer": swimmer, "trained_sigma": trained, "label": sweep_label(swimmer, trained),
                        "sigma": sigma, "runs": len(values), "success_mean_percent": m,
                        "success_std_percent": s, "per_seed_percent": values, "mean_curve_monotone": mean_monotone,
                        "every_seed_monotone": seeds_monotone})
    return out
