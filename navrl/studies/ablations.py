"""Ablations of the study: one change at a time, 5 seeds on the swimmer it concerns, against the study's baseline.

An ablation is a `reproduce.py` study of one swimmer with one change (hyper-parameters through ``--set`` or
``--letter-vracer``, a longer budget, another flow), written to ``results/ablations/<name>/`` in the study's own format
(``runs.csv``, ``periodic_evaluations.csv``, ``summary.json``, figures, policies).  `compare` reads it beside the
baseline study of the same task and swimmer: the 5-seed mean ± std of each and the difference in units of the
baseline's std.  Every ablation evaluates on the common evaluation episodes (nothing is tuned on them).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

from .published_results import published_for
from .study import mean_std

__all__ = ["ABLATIONS", "Ablation", "WAKE_SHARE_RE", "ablation_status", "compare", "episode_ends", "evaluate_ablation",
           "evaluation_curves", "peak_drop", "read_runs", "wake_share"]


@dataclass(frozen=True)
class Ablation:
    """One change against a baseline study: which swimmer, on which task, what changed, and how it is run."""

    name: str
    swimmer: str
    what: str  # one line for the table: what changed against the baseline
    reproduce_args: tuple[str, ...] = ()  # extra `recipes/reproduce.py` arguments that make the change
    task: str = "published"
    seeds: int = 5
    #: an evaluation-only ablation: the baseline study's trained policies evaluated on the task with these numbers
    #: changed (no training); empty for a training ablation
    evaluate_task: tuple[tuple[str, object], ...] = ()
    #: a flow ablation: the wake (Re, cells per D, solver domain (x_min, x_max, half_height) in D) from our own
    #: solver that replaces the task's flow, in training and evaluation alike; generated on demand
    wake: tuple[float, int, tuple[float, float, float]] | None = None
    #: the stored window (x_min, x_max, y_min, y_max) in D of the flow ablation's wake; None: the solver's default
    #: (the navigation area with a 0.5 D margin)
    wake_window: tuple[float, float, float, float] | None = None
    #: evaluation only even with no task number changed (a flow ablation of the baseline's own policies)
    evaluation_only: bool = False

    @property
    def trains(self) -> bool:
        """False for an evaluation-only ablation (the baseline study's policies on the changed task or flow)."""
        return not (self.evaluate_task or self.evaluation_only)

    @property
    def wake_name(self) -> str:
        """The name of a flow ablation's wake (`envs.flow.wakes`: ``cylinder_re100_n32_d-16_22_16``): what its
        command and its records say, on any machine."""
        from envs.flow.wakes import DEFAULT_WINDOW, WakeSpec

        if self.wake is None:
            raise ValueError(f"{self.name} is not a flow ablation")
        re, cells, domain = self.wake
        return WakeSpec(re, cells, domain, self.wake_window or DEFAULT_WINDOW).name

    def command(self, out: Path) -> list[str]:
        """The `recipes/reproduce.py` arguments of this ablation; a flow ablation names its wake (`wake_name`), which
        the study reads from the wake cache (generate it first with `flow_path(generate=True)`)."""
        flow = ["--flow", self.wake_name] if self.wake is not None else []
        return ["--task", self.task, "--swimmers", self.swimmer, "--seeds", str(self.seeds), "--out", str(out),
                *self.reproduce_args, *flow]

    def flow_path(self, data_dir: Path | None = None, generate: bool = False, threads: int | None = 1) -> Path:
        """The file of this ablation's wake, ``<data_dir>/<wake_name>.h5`` (`data_dir` default the wake cache,
        `envs.flow.wakes.wake_cache`), generated first if `generate` and missing."""
        from envs.flow.wakes import ensure_wake_file, wake_file

        if generate:
            return ensure_wake_file(self.wake_name, data_dir, threads)
        return wake_file(self.wake_name, data_dir)


#: the Re = 400 wake at 32 cells per D in a domain twice as tall as the shipped one (±16 D: blockage 3.1 %)
TALL_WAKE = (400.0, 32, (-8.0, 22.0, 16.0))
#: the Re = 400 wake in a domain long and tall enough to store a much larger window (issue 29): inlet 16 D
#: upstream, outlet 36 D downstream (its sponge from 31 D), walls at ±16 D
LARGE_AREA_WAKE = (400.0, 32, (-16.0, 36.0, 16.0))
#: its stored window, and the navigation area trained and judged on it: x ∈ [−2, 28], y ∈ [−10, 10] (ours
#: [−2, 14] × [−6, 6]: 3.1 times the area), the same 0.5 D margin as the shipped wake's
LARGE_WINDOW = (-2.5, 28.5, -10.5, 10.5)
LARGE_AREA = (-2.0, 28.0, -10.0, 10.0)
#: the family's domain (`navrl.studies.reynolds.FAMILY_DOMAIN`; repeated here as a literal so that this table of
#: ablations imports nothing heavy)
_FAMILY_DOMAIN = (-16.0, 22.0, 16.0)

#: the ablations the two studies call for (see docs/study.md, "Ablations"); each is run by
#: ``python recipes/ablations.py run <name>`` and lands in results/ablations/<name>/
ABLATIONS = {a.name: a for a in (
    Ablation("flow_blind_paper", "flow_blind", "the letter's V-RACER values (--letter-vracer: lr 1e-4, N 2^18, "
             "N_min 2^15, F 1)", ("--letter-vracer",)),
    Ablation("flow_blind_lr1e-4", "flow_blind", "learning rate 1e-4 (ours 5e-4), all else ours",
             ("--set", "lr=0.0001")),
    Ablation("flow_blind_memory2e18", "flow_blind", "memory N = 2^18 (ours 2^16), all else ours",
             ("--set", "memory_size=262144")),
    Ablation("flow_blind_cmax2", "flow_blind", "ReF-ER C = 2 (ours 4): a tighter trust region, all else ours",
             ("--set", "clip=2.0")),
    Ablation("flow_blind_tall_domain", "flow_blind", "the flow: our Re = 400 wake recomputed in a domain twice as "
             "tall (±16 D, blockage 3.1 %; ours ±8 D, 6.2 %), trained and evaluated on it",
             wake=TALL_WAKE),
    *(Ablation(f"{s}_tall_domain_unchanged", s, f"evaluation only: the baseline's {s.replace('_', '-')} policies "
               "swum unchanged through the twice-as-tall-domain wake", wake=TALL_WAKE,
               evaluation_only=True) for s in ("flow_blind", "vorticity", "velocity")),
    Ablation("vorticity_40k", "vorticity", "40,000 training episodes (ours 20,000)", ("--episodes", "40000")),
    *(Ablation(f"{s}_arrival_segment", s, "evaluation only: arrival judged along each step's segment (ours: at "
               "its end), the same trained policies and episodes", evaluate_task=(("arrival", "segment"),))
      for s in ("flow_blind", "vorticity", "velocity")),
    # the discount (issue 29): with gamma < 1 the progress term is no longer a difference of potentials, so it
    # rewards greedy progress; at gamma = 1 the letter's eq. 4 holds (the return is -T_f plus a constant)
    *(Ablation(f"{s}_gamma{g}", s, f"discount gamma = {g} (ours 0.995), all else ours", ("--set", f"gamma={g}"))
      for g in ("1", "0.999") for s in ("flow_blind", "vorticity")),
    Ablation("velocity_gamma1", "velocity", "discount gamma = 1 (ours 0.995), all else ours", ("--set", "gamma=1")),
    # the area, trained (issue 29): a larger stored wake and a navigation area 3.1 times ours
    Ablation("flow_blind_large_area", "flow_blind", "the area: x ∈ [−2, 28], y ∈ [−10, 10] (ours [−2, 14] × "
             "[−6, 6]) on our Re = 400 wake stored over it, trained and evaluated on it",
             ("--set", "area=" + ",".join(f"{v:g}" for v in LARGE_AREA)), wake=LARGE_AREA_WAKE,
             wake_window=LARGE_WINDOW),
    # the learner as the authors ran it (issue 44): smarties' V-RACER defaults of 2020 (`--smarties-2020`,
    # navrl.experiment.config.smarties_2020) on the three swimmers, and on flow-blind one difference at a time
    *(Ablation(f"{s}_smarties2020", s, "smarties' 2020 V-RACER defaults (--smarties-2020: centred rewards, N = N_min "
               "= 2^14 sqrt(dim S + dim A), C 0.71 constant, lr 1e-4, F 1, beta 1e-4 and (1-beta)/beta, "
               "D_KL(pi||mu))", ("--smarties-2020",)) for s in ("flow_blind", "vorticity", "velocity")),
    Ablation("flow_blind_smarties2020_terminal", "flow_blind", "smarties' 2020 defaults with a timed-out episode "
             "ended as terminal, V(s_T) = 0 (sendTermState; the preset bootstraps, sendLastState)",
             ("--smarties-2020", "--set", "timeouts=terminal")),
    Ablation("flow_blind_smarties2020_uncentred", "flow_blind", "smarties' 2020 defaults without reward centring "
             "(rewards x 1/RMS, states at rate 1e-3: ours, and smarties' before 2020-03-06)",
             ("--smarties-2020", "--set", "standardisation=rms")),
    Ablation("flow_blind_centred_rewards", "flow_blind", "reward centring alone: smarties' standardisation "
             "((r - mu)/sigma, moved at min(1, 10 lr_k)), all else ours", ("--set", "standardisation=smarties")),
    # the wake's share (issue 29): the middle rows trained on the family's Re = 100 and Re = 200 wakes
    *(Ablation(f"{s}_re{re}", s, f"the wake: our Re = {re} wake (the family's domain), trained and evaluated on it",
               wake=(float(re), 32, _FAMILY_DOMAIN)) for re in (100, 200) for s in ("flow_blind", "vorticity")),
)}


def ablation_status(ablation: Ablation, results: Path, data_dir: Path | None = None) -> dict:
    """Where a training ablation stands, from its files alone: for one that is trained over several sittings.

    ``wake`` (flow ablations; else None): ``"ready"`` when its file is there, ``"<phase> at t = … D/U∞"`` from the
    solver's checkpoint (``<wake>.ckpt``: the phase it resumes in and the last simulated time), or ``"not
    started"``.  ``runs``: per seed ``"finished"`` (its ``summary.json`` has the budget's episodes), ``"<n>
    episodes"`` (its last training checkpoint; with its last periodic evaluation, ``"…, last evaluated at <n>: <s> %
    success, <t> % timeouts"``, read from its TensorBoard events) or ``"not started"``, under
    ``<results>/ablations/<name>/runs/``; ``"finished (restored from its committed outputs)"`` for a run a resumed
    study rebuilt from the row's committed files (`navrl.experiment.export.restore_run_outputs`), and ``"landed"``
    for a seed of the landed row with no run folder here (trained in an earlier sitting or on another machine).
    ``landed``: the seeds of its ``runs.csv`` (the evaluated row, maybe of fewer seeds than the ablation's), None
    without one."""
    import torch

    from navrl.experiment.export import EVALUATION_COLUMNS, is_restored, run_evaluation_table, run_record

    from .study import is_finished

    folder = Path(results) / "ablations" / ablation.name
    wake = None
    if ablation.wake is not None:
        path = ablation.flow_path(data_dir)
        ckpt = path.with_suffix(".ckpt")
        if path.exists():
            wake = "ready"
        elif ckpt.exists():
            state = torch.load(ckpt, map_location="cpu", weights_only=True, mmap=True)
            t = float(state["forces"][-1, 0]) if len(state["forces"]) else 0.0
            wake = f"{state['phase']} at t = {t:.1f} D/U∞"
        else:
            wake = "not started"
    landed = None
    if (folder / "runs.csv").exists():
        with open(folder / "runs.csv", newline="") as fh:
            landed = sorted(int(r["seed"]) for r in csv.DictReader(fh))
    runs = {}
    for seed in range(ablation.seeds):
        run_dir = folder / "runs" / f"{ablation.swimmer}_seed{seed}"
        budget = int(json.loads((run_dir / "config.json").read_text()).get("episodes", 0)) if (
            run_dir / "config.json").exists() else None
        if is_restored(run_dir):
            runs[seed] = "finished (restored from its committed outputs)"
        elif budget is not None and is_finished(run_dir, budget):
            runs[seed] = "finished"
        elif (run_dir / "checkpoint.pt").exists():
            n = len(run_record(run_dir)["returns"])
            runs[seed] = f"{n:,} episodes" + (f" of {budget:,}" if budget else "")
            # none logged after the checkpoint counts (a resume purges it)
            done = [(step, v) for step, v in run_evaluation_table(folder / "runs", run_dir.name) if step <= n]
            if done:
                step, values = done[-1]
                success, timeouts = (values[EVALUATION_COLUMNS.index(c)] for c in ("eval_success_rate", "eval_timeout"))
                runs[seed] += (f", last evaluated at {step:,}: {100 * success:.1f} % success"
                               + (f", {100 * timeouts:.1f} % timeouts" if not math.isnan(timeouts) else ""))
        else:
            runs[seed] = "landed" if seed in (landed or []) else "not started"
    return {"name": ablation.name, "wake": wake, "runs": runs, "landed": landed}


def evaluate_ablation(ablation: Ablation, baseline: Path, out: Path, episodes: int = 2500,
                      data_dir: Path | None = None, origin: dict | None = None) -> list[dict]:
    """An evaluation-only ablation: each of the baseline study's policies of the swimmer on the changed task (and
    flow: its wake under `data_dir`, generated if missing), on the study's own evaluation episodes (the common
    seed, `episodes` per run); writes ``<out>/runs.csv`` (the study's columns) and ``summary.json`` (with
    `origin`, the command's `navrl.experiment.provenance.provenance`; default: this process's).  Paths in both
    are relative to the repository root where they lie inside it."""
    from envs.navigation import task_preset, task_record
    from navrl.experiment.provenance import provenance, repo_relative

    origin = provenance() if origin is None else origin

    from .study import evaluate_policy_file

    if ablation.trains:
        raise ValueError(f"{ablation.name} is a training ablation: run it with recipes/ablations.py run")
    changes = dict(ablation.evaluate_task)
    if ablation.wake is not None:  # generated into `data_dir` if missing; its records name it (`flow_name`)
        changes["flow"] = str(ablation.flow_path(data_dir, generate=True))
    task = task_preset(ablation.task, **changes)
    policies = sorted((Path(baseline) / "policies").glob(f"{ablation.swimmer}_seed*.pt"))
    if not policies:
        raise FileNotFoundError(f"no {ablation.swimmer} policies in {baseline}/policies/")
    rows = []
    for path in policies:
        res = evaluate_policy_file(path, episodes, task, keep=0)
        o = res.failure_breakdown()
        rows.append({"swimmer": ablation.swimmer, "seed": int(path.stem.rsplit("_seed", 1)[1]),
                     "success_rate": res.success_rate, "exit": o["exit"], "collision": o["collision"],
                     "timeout": o["timeout"], **res.end_breakdown(), "episodes": res.episodes,
                     "policy": repo_relative(path)})
    Path(out).mkdir(parents=True, exist_ok=True)
    with open(Path(out) / "runs.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (Path(out) / "summary.json").write_text(json.dumps(
        {"ablation": ablation.name, "what": ablation.what, "baseline": repo_relative(baseline),
         "task": task_record(task), "episodes_per_run": episodes, "runs": rows, "provenance": origin}, indent=2))
    return rows


def read_runs(folder: Path, swimmer: str) -> list[dict]:
    """The rows of a study's ``runs.csv`` for one swimmer (success as a fraction)."""
    with open(Path(folder) / "runs.csv") as fh:
        return [row for row in csv.DictReader(fh) if row["swimmer"] == swimmer]


def evaluation_curves(folder: Path, swimmer: str) -> dict[str, list[tuple[int, float]]]:
    """Each run's periodic evaluations (training episode, success) from a study's ``periodic_evaluations.csv``."""
    curves: dict[str, list[tuple[int, float]]] = {}
    if not (Path(folder) / "periodic_evaluations.csv").exists():  # an evaluation-only ablation trained nothing
        return curves
    with open(Path(folder) / "periodic_evaluations.csv") as fh:
        for row in csv.DictReader(fh):
            if row["run"].startswith(f"{swimmer}_seed"):
                curves.setdefault(row["run"], []).append((int(row["training_episode"]),
                                                          float(row["eval_success_rate"])))
    return curves


def compare(ablation: Ablation, folder: Path, baseline: Path) -> dict:
    """The ablation's table row: 5-seed mean ± std of the final success (percent) beside the baseline's, and the
    difference in units of the baseline's std (None when the baseline has one run).

    Against the published version's mean ± std for the swimmer (p ± σ_p; none for a swimmer it does not report):
    ``difference_in_published_std`` = (m − p) / σ_p, and ``gap_share`` = (m − b) / (p − b), the share of the
    baseline's gap to the published mean that the change closes (1: all of it; negative: it widens the gap; None
    where the gap is within two published std or within the baseline's own seed spread, so there is none to
    share: the velocity swimmer's 99.7 ± 0.3 against 99.9 ± 0.1 %).  These are what issue 29's decision is
    stated in."""
    ours = [100 * float(r["success_rate"]) for r in read_runs(folder, ablation.swimmer)]
    base = [100 * float(r["success_rate"]) for r in read_runs(baseline, ablation.swimmer)]
    if not ours or not base:
        raise ValueError(f"no {ablation.swimmer} runs in {folder if not ours else baseline}/runs.csv")
    (m, s), (bm, bs) = mean_std(ours), mean_std(base)
    diff = (m - bm) / bs if bs else None
    pm, ps = published_for(ablation.task).get(ablation.swimmer, (None, None))
    vs_published = (m - pm) / ps if pm is not None and ps else None
    gap_share = (m - bm) / (pm - bm) if pm is not None and math.fabs(pm - bm) > max(2 * ps, bs or 0.0) else None
    drop, base_drop = peak_drop(evaluation_curves(folder, ablation.swimmer)), peak_drop(
        evaluation_curves(baseline, ablation.swimmer))
    ends = episode_ends(read_runs(folder, ablation.swimmer))
    base_ends = episode_ends(read_runs(baseline, ablation.swimmer))
    return {"name": ablation.name, "swimmer": ablation.swimmer, "task": ablation.task, "what": ablation.what,
            "runs": len(ours), "success_mean_percent": m, "success_std_percent": s, "baseline_mean_percent": bm,
            "baseline_std_percent": bs, "difference_in_baseline_std": diff,
            "published_mean_percent": pm, "difference_in_published_std": vs_published, "gap_share": gap_share,
            "per_seed_percent": ours, "baseline_per_seed_percent": base,
            "beyond_two_std": diff is not None and math.fabs(diff) > 2,
            "peak_to_final_drop_points": drop, "baseline_peak_to_final_drop_points": base_drop,
            **ends, **{f"baseline_{k}": v for k, v in base_ends.items()}}


def episode_ends(rows: list[dict]) -> dict:
    """How a row's episodes end, over its seeds: the final evaluation's exits and timeouts (mean percent) and the
    mean length of the training episodes (transitions / episodes, mean over seeds; None for an evaluation-only
    ablation, whose rows record no training)."""
    def mean(values: list[float]) -> float | None:
        return sum(values) / len(values) if values else None

    def given(row: dict, key: str) -> bool:
        return row.get(key) not in (None, "")

    lengths = [float(r["transitions"]) / float(r["training_episodes"]) for r in rows
               if given(r, "transitions") and given(r, "training_episodes") and float(r["training_episodes"]) > 0]
    return {"exit_percent": mean([100 * float(r["exit"]) for r in rows if given(r, "exit")]),
            "timeout_percent": mean([100 * float(r["timeout"]) for r in rows if given(r, "timeout")]),
            "training_episode_length": mean(lengths)}


def peak_drop(curves: dict[str, list[tuple[int, float]]]) -> float | None:
    """How far runs fall back from their best periodic evaluation: the mean over runs of (peak − last) success in
    points (None without curves). A collapse like the letter-task flow-blind seed 0 (16.8 % → 7.8 %) shows here."""
    drops = [100 * (max(v for _, v in pts) - sorted(pts)[-1][1]) for pts in curves.values() if pts]
    return sum(drops) / len(drops) if drops else None


#: the wakes of the wake's-share table (issue 29): the family's Re = 100 and 200, and the study's own Re = 400
WAKE_SHARE_RE = (100.0, 200.0, 400.0)
#: the swimmers trained on each wake (the Re = 100 and 200 ablations); the velocity swimmer's Re results are the
#: Reynolds family's (trained at Re = 400, and on the mixture of the three wakes)
_WAKE_SHARE_TRAINED = ("flow_blind", "vorticity")


def _success_csv(path: Path) -> list[dict]:
    """The rows of a `reynolds_family.py evaluate` table (``success_vs_re.csv``; success in percent)."""
    if not Path(path).exists():
        return []
    with open(path) as fh:
        return [{"swimmer": r["swimmer"], "seed": r["seed"], "trained_on": r["trained_on_re"], "re": float(r["re"]),
                 "percent": float(r["success_percent"])} for r in csv.DictReader(fh)]


def wake_share(results: Path) -> list[dict]:
    """Success against the wake's Re for the four swimmers (issue 29's wake's share), from committed results only.

    One row per (swimmer, how it was trained, Re swum through) with the per-seed success in percent and its mean ±
    std: ``trained_on`` is ``"same"`` for a policy trained and evaluated on the same wake (the study at Re = 400,
    the ``<swimmer>_re<Re>`` ablations at 100 and 200), ``"400"`` (``"100"``, ``"200"``) for policies trained on
    that wake alone and swum through another unchanged, ``"100+200+400"`` for the velocity swimmers trained on the
    mixture, ``"none"`` for the naive swimmer (its one deterministic evaluation per wake, 12,500 episodes, from each
    study's summary). Sources: ``results/study_published/``, ``results/ablations/<swimmer>_re<Re>/``,
    ``results/reynolds/family/`` (velocity) and ``results/reynolds/middle_rows/`` (the flow-blind and vorticity
    policies of the study and of the ablations on the other wakes, when evaluated). Rows whose source is not there
    yet are left out."""
    results = Path(results)
    study = results / "study_published"
    groups: dict[tuple[str, str, float], list[float]] = {}
    naive: dict[float, float] = {}

    def add(swimmer: str, trained_on: str, re: float, values: list[float]) -> None:
        if values:
            groups.setdefault((swimmer, trained_on, float(re)), []).extend(values)

    for swimmer in (*_WAKE_SHARE_TRAINED, "velocity"):
        if (study / "runs.csv").exists():
            add(swimmer, "same", 400.0, [100 * float(r["success_rate"]) for r in read_runs(study, swimmer)])
    if (study / "summary.json").exists():
        naive[400.0] = 100 * json.loads((study / "summary.json").read_text())["naive"]["success_rate"]
    for re in WAKE_SHARE_RE:
        if re == 400.0:
            continue
        for swimmer in _WAKE_SHARE_TRAINED:
            folder = results / "ablations" / f"{swimmer}_re{re:g}"
            if not (folder / "runs.csv").exists():
                continue
            add(swimmer, "same", re, [100 * float(r["success_rate"]) for r in read_runs(folder, swimmer)])
            if re not in naive and (folder / "summary.json").exists():
                naive[re] = 100 * json.loads((folder / "summary.json").read_text())["naive"]["success_rate"]
    for source in (results / "reynolds" / "family", results / "reynolds" / "middle_rows"):
        for r in _success_csv(source / "success_vs_re.csv"):
            if r["re"] not in WAKE_SHARE_RE or r["trained_on"] == f"{r['re']:g}":
                continue  # another wake, or a policy on its own wake (read from its study or ablation above)
            add(r["swimmer"], r["trained_on"], r["re"], [r["percent"]])
    rows = [{"swimmer": "naive", "trained_on": "none", "re": re, "runs": 1, "per_seed_percent": [v],
             "success_mean_percent": v, "success_std_percent": None} for re, v in sorted(naive.items())]
    for (swimmer, trained_on, re), values in groups.items():
        m, s = mean_std(values)
        rows.append({"swimmer": swimmer, "trained_on": trained_on, "re": re, "runs": len(values),
                     "per_seed_percent": values, "success_mean_percent": m, "success_std_percent": s})
    order = {"naive": 0, "flow_blind": 1, "vorticity": 2, "velocity": 3}
    trained = {"none": 0, "same": 1, "400": 2, "200": 3, "100": 4, "100+200+400": 5}
    return sorted(rows, key=lambda r: (order.get(r["swimmer"], 9), trained.get(r["trained_on"], 9), r["re"]))
