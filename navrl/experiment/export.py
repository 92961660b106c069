"""A trained swimmer as a small stand-alone file: network weights, normaliser, sensor set and task numbers.

`load_policy(path)` gives back a TensorDict policy for `NavigationEnv` without the training stack
(no buffer, optimiser or collector); it reads exported policy files and full training checkpoints alike, of any
learner: the payload names its ``algorithm`` and `navrl.policies.build_policy` rebuilds the module.
"""

from __future__ import annotations

import csv
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

from envs.flow.wakes import WakeSpec, ensure_wake_file
from envs.navigation import FAILURE_NAMES, NavigationConfig, NavigationEnv, task_name, task_numbers, task_preset
from envs.navigation.flows import check_flow_checksums, flow_checksums, flow_members
from navrl.policies import build_policy

from .checkpoint import load_checkpoint, save_checkpoint


def policy_payload(net: torch.nn.Module, net_kwargs: dict, sensors: str, config: NavigationConfig,
                   sensor_noise: float = 0.0, algorithm: str = "vracer") -> dict:
    """The part of a checkpoint that defines the policy (also embedded in training checkpoints): the algorithm
    whose builder rebuilds it (`navrl.policies.POLICY_BUILDERS`), the network's weights and the keyword arguments
    that rebuild it (`net` has ``obs_dim`` and ``action_dim``), the sensors and the task.  `sensor_noise`
    records the σ its flow sensors were trained with (`RunConfig.sensor_noise`), so that a noise sweep can tell
    a noise-trained swimmer from an exact-trained one; the policy itself does not use it.  The task's flow is
    recorded by its name (`envs.navigation.task_numbers`), and ``flow_sha256`` by the checksum of each stored
    member's file (`envs.navigation.flows.flow_checksums`): `env_for` says if a wake of that name differs later."""
    return {
        "algorithm": algorithm,
        "net": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "net_kwargs": {"obs_dim": net.obs_dim, "action_dim": net.action_dim, **net_kwargs},
        "sensors": sensors,
        "task": task_numbers(config),
        "task_name": task_name(config),  # "letter", "published" or "custom": which task the policy learned
        "sensor_noise": float(sensor_noise),
        "flow_sha256": flow_checksums(config.flow),
    }


def write_policy(path: str | Path, payload: dict, extra: dict | None = None) -> Path:
    """Write a policy payload as the small file (kilobytes) that `load_policy` and `recipes/evaluate.py` read."""
    return save_checkpoint(path, {"policy": payload, **(extra or {})}, kind="policy")


def export_policy(path: str | Path, net: torch.nn.Module, net_kwargs: dict, sensors: str,
                  config: NavigationConfig, extra: dict | None = None, sensor_noise: float = 0.0,
                  algorithm: str = "vracer") -> Path:
    """`write_policy` of `policy_payload` (a V-RACER network unless `algorithm` says otherwise)."""
    return write_policy(path, policy_payload(net, net_kwargs, sensors, config, sensor_noise, algorithm), extra)


def task_config(payload: dict) -> NavigationConfig:
    """The task numbers a policy file was trained on."""
    task = {k: (tuple(v) if isinstance(v, list) else v) for k, v in payload["task"].items()}
    return NavigationConfig(**task)


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> tuple[TensorDictModuleBase, dict]:
    """(policy module, policy payload) from an exported policy or a training checkpoint.

    The module reads "observation" and writes "action" (V-RACER's also "loc", "scale", "state_value"; SAC's and
    PPO's "loc", "scale"); evaluate it under `set_exploration_type(ExplorationType.DETERMINISTIC)` for the mean
    heading (as `navrl.experiment.evaluation` does).  ``payload["algorithm"]`` says which learner trained it.
    """
    ckpt = load_checkpoint(path, kind=("policy", "training"))
    payload = ckpt["policy"]
    policy = build_policy(payload)
    policy.to(device).eval()
    return policy, payload


def env_for(payload: dict, num_swimmers: int, device: torch.device | str = "cpu", task: str | None = None,
            config: NavigationConfig | None = None, **kwargs) -> NavigationEnv:
    """The env for a saved policy (any learner's): its sensor set on the task it was trained for, or on the named
    `task` preset, or on the task numbers `config`; `kwargs` go to the env (e.g. ``flow=``).  The one way a
    policy's env is built.

    A flow named by a generated wake's name is generated into the wake cache first if it is not there
    (`envs.flow.wakes`); a member the policy recorded a checksum for (``flow_sha256``) is compared with its file,
    with a warning if they differ (`envs.navigation.flows.check_flow_checksums`)."""
    if task and config is not None:
        raise ValueError("give task (a preset's name) or config (task numbers), not both")
    config = config if config is not None else task_preset(task) if task else task_config(payload)
    flow = kwargs.get("flow", config.flow)
    if isinstance(flow, str | Path) and payload.get("flow_sha256"):
        for member in flow_members(flow):  # generated first where missing, so that its checksum can be read
            if WakeSpec.parse(member) is not None:
                ensure_wake_file(member)
        check_flow_checksums(flow, payload["flow_sha256"])
    return NavigationEnv(num_swimmers, sensors=payload["sensors"], config=config, device=device, **kwargs)


def export_run_outputs(runs_dir: str | Path, run_names: list[str], dest: str | Path) -> dict[str, str]:
    """What a study commits of its training runs, without their checkpoints (kept in ``runs/``, git-ignored):

    * ``policies/<run>.pt``: each run's exported policy (kilobytes; says its task and sensors);
    * ``run_summaries/<run>.json``: each run's summary (episodes, transitions, steps, wall time, evaluation);
    * ``training_episodes.npz``: per run, every training episode's return, success and outcome code (the data of
      figure (a), float32 / bool / int8);
    * ``periodic_evaluations.csv``: per run, every periodic deterministic evaluation logged to TensorBoard at its
      training episode: ``eval_success_rate`` (``eval/success_rate``) and how the other episodes ended,
      ``eval_exit``, ``eval_collision``, ``eval_timeout`` (``eval/outcome_<end>``; blank where a run restored
      from outputs committed before these columns does not have them): learning curves of success and of the
      ways it fails.

    Returns the written paths, relative to `dest`.
    """
    runs_dir, dest = Path(runs_dir), Path(dest)
    (dest / "policies").mkdir(parents=True, exist_ok=True)
    (dest / "run_summaries").mkdir(parents=True, exist_ok=True)
    arrays, rows = {}, []
    for name in run_names:
        run = runs_dir / name
        shutil.copyfile(run / "policy.pt", dest / "policies" / f"{name}.pt")
        shutil.copyfile(run / "summary.json", dest / "run_summaries" / f"{name}.json")
        record = run_record(run)
        for key, dtype in (("returns", np.float32), ("success", np.bool_), ("failure", np.int8)):
            arrays[f"{name}/{key}"] = record[key].numpy().astype(dtype)  # EpisodeRecord.state_dict: one tensor
        rows += [(name, step, values) for step, values in run_evaluation_table(runs_dir, name)]
    np.savez_compressed(dest / "training_episodes.npz", **arrays)
    with open(dest / "periodic_evaluations.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "training_episode", *EVALUATION_COLUMNS])
        w.writerows((n, s, *("" if np.isnan(v) else f"{v:.5f}" for v in values)) for n, s, values in rows)
    return {"policies": "policies/", "run_summaries": "run_summaries/", "training_episodes": "training_episodes.npz",
            "periodic_evaluations": "periodic_evaluations.csv"}


#: how a periodic evaluation's episodes end besides success (`envs.navigation.FAILURE_NAMES`), logged to
#: TensorBoard as ``eval/outcome_<end>`` and committed as ``eval_<end>``
EVALUATION_ENDS: tuple[str, ...] = tuple(name for name in FAILURE_NAMES.values() if name != "none")
#: the columns of ``periodic_evaluations.csv`` after the run and its training episode
EVALUATION_COLUMNS: tuple[str, ...] = ("eval_success_rate", *(f"eval_{end}" for end in EVALUATION_ENDS))

#: what a run folder restored from a study's committed outputs holds besides ``policy.pt`` and ``summary.json``
#: (`restore_run_outputs`): its training episodes and periodic evaluations, in place of a checkpoint and
#: TensorBoard files
RESTORED = "restored_outputs.npz"


def restore_run_outputs(dest: str | Path, runs_dir: str | Path, name: str) -> bool:
    """Rebuild the finished run ``name`` in ``runs_dir`` from what `export_run_outputs` committed of it under
    ``dest`` (an earlier session's study whose ``runs/`` is gone), so that the study evaluates, draws and exports it
    beside runs trained now; returns False (and writes nothing) if ``dest`` does not hold all of it: its policy,
    its summary and its training episodes.  The restored folder has no checkpoint: it cannot be trained further."""
    dest, run = Path(dest), Path(runs_dir) / name
    policy, summary = dest / "policies" / f"{name}.pt", dest / "run_summaries" / f"{name}.json"
    episodes, evaluations = dest / "training_episodes.npz", dest / "periodic_evaluations.csv"
    if not (policy.exists() and summary.exists() and episodes.exists()):
        return False
    with np.load(episodes) as data:
        if f"{name}/returns" not in data.files:
            return False
        arrays = {key: data[f"{name}/{key}"] for key in ("returns", "success", "failure")}
    steps, values = [], []
    if evaluations.exists():
        with open(evaluations, newline="") as fh:
            for row in csv.DictReader(fh):
                if row["run"] == name:  # a column or value missing (committed before it existed): NaN
                    steps.append(int(row["training_episode"]))
                    values.append([float(row.get(c) or "nan") for c in EVALUATION_COLUMNS])
    table = np.asarray(values, np.float64).reshape(len(steps), len(EVALUATION_COLUMNS))
    run.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(policy, run / "policy.pt")
    shutil.copyfile(summary, run / "summary.json")
    np.savez(run / RESTORED, **arrays, eval_steps=np.asarray(steps, np.int64), eval_values=table[:, 0],
             **{f"eval_{end}": table[:, 1 + k] for k, end in enumerate(EVALUATION_ENDS)})
    return True


def is_restored(run_dir: str | Path) -> bool:
    """Whether the run folder was rebuilt from committed outputs (`restore_run_outputs`) rather than trained here."""
    return (Path(run_dir) / RESTORED).exists()


def run_record(run_dir: str | Path) -> dict[str, torch.Tensor]:
    """A finished run's training episodes (``returns``, ``success``, ``failure``: one entry per episode), from its
    checkpoint or, for a restored run, from its restored outputs."""
    run_dir = Path(run_dir)
    if is_restored(run_dir):
        with np.load(run_dir / RESTORED) as data:
            return {key: torch.from_numpy(data[key]) for key in ("returns", "success", "failure")}
    return load_checkpoint(run_dir / "checkpoint.pt", kind="training")["record"]


def run_evaluations(runs_dir: str | Path, name: str) -> list[tuple[int, float]]:
    """(training episode, success rate) of a run's periodic evaluations (`run_evaluation_table`'s first column)."""
    return [(step, float(values[0])) for step, values in run_evaluation_table(runs_dir, name)]


def run_evaluation_table(runs_dir: str | Path, name: str) -> list[tuple[int, np.ndarray]]:
    """(training episode, `EVALUATION_COLUMNS` values) of each of a run's periodic evaluations, from its
    TensorBoard files or, for a restored run, from its restored outputs; NaN where an end was not recorded (a
    restored run committed with success only)."""
    run = Path(runs_dir) / name
    if is_restored(run):
        with np.load(run / RESTORED) as data:
            steps = data["eval_steps"]
            columns = [data["eval_values"]] + [data[f"eval_{end}"] if f"eval_{end}" in data.files
                                               else np.full(len(steps), np.nan) for end in EVALUATION_ENDS]
        return [(int(s), np.asarray([c[k] for c in columns], np.float64)) for k, s in enumerate(steps)]
    tags = ["eval/success_rate", *(f"eval/outcome_{end}" for end in EVALUATION_ENDS)]
    series = {tag: dict(points) for tag, points in tensorboard_series(Path(runs_dir) / "tensorboard" / name,
                                                                      tags).items()}
    return [(step, np.asarray([series[tag].get(step, np.nan) for tag in tags], np.float64))
            for step in sorted(series["eval/success_rate"])]


def tensorboard_scalars(log_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of one scalar tag in a run's TensorBoard event files, by step (empty if none)."""
    return tensorboard_series(log_dir, (tag,))[tag]


def tensorboard_series(log_dir: Path, tags: Sequence[str]) -> dict[str, list[tuple[int, float]]]:
    """`tensorboard_scalars` of several tags, the event files read once."""
    out: dict[str, list[tuple[int, float]]] = {tag: [] for tag in tags}
    acc = load_event_accumulator(log_dir)
    if acc is None:
        return out
    present = set(acc.Tags().get("scalars", []))
    for tag in tags:
        if tag in present:  # a resumed run rewrites its purged steps: keep the last value of each step
            out[tag] = sorted({e.step: e.value for e in acc.Scalars(tag)}.items())
    return out


def tensorboard_tags(log_dir: Path) -> list[str]:
    """The scalar tags a run's TensorBoard event files hold, sorted (empty if none): what to offer a user who
    asked for a tag the run does not have."""
    acc = load_event_accumulator(log_dir)
    return sorted(acc.Tags().get("scalars", [])) if acc is not None else []


def load_event_accumulator(log_dir: Path):  # -> EventAccumulator | None (tensorboard imported lazily)
    """A loaded `EventAccumulator` of a run's event files (every scalar kept), or None when the folder is absent."""
    if not Path(log_dir).exists():
        return None
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "images": 1})
    quiet = logging.getLogger("tensorboard")  # it warns of every resume's purge ("out of order event.step")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        acc.Reload()
    finally:
        quiet.setLevel(level)
    return acc
