"""TorchRL's SAC and PPO through the run layer: they train, checkpoint, resume after SIGKILL and export on the
navigation env, and their policies go wherever V-RACER's go (`evaluate.py`, `compare_optimal.py`, `load_policy`)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.export import load_policy
from navrl.experiment.run import ResumeMismatch

ROOT = Path(__file__).resolve().parents[1]
RECIPES = {"sac": ROOT / "recipes/sac/train_sac.py", "ppo": ROOT / "recipes/ppo/train_ppo.py"}
COMMON = ["--workers", "0", "--envs-per-worker", "16", "--eval-every", "100000", "--final-eval-episodes", "32",
          "--checkpoint-every", "40", "--no-progress", "--task", "published", "--sensors", "velocity",
          "--episodes", "160"]
# SAC's eager TorchRL loss costs ~14 ms a step on one core whatever the width: a few steps per transition here
TINY = {"sac": ["--frames-per-batch", "128", "--init-random-frames", "512", "--batch-size", "64",
                "--buffer-size", "20000", "--hidden", "32", "32", "--utd-ratio", "0.125"],
        "ppo": ["--frames-per-batch", "256", "--ppo-epochs", "2", "--hidden", "32", "32"]}
LOSS_TAGS = {"sac": ("loss/loss_actor", "loss/loss_qvalue", "loss/loss_alpha", "sac/alpha"),
             "ppo": ("loss/loss_objective", "loss/loss_critic", "loss/loss_entropy", "train/lr")}
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


@pytest.mark.parametrize("algorithm", ["sac", "ppo"])
def test_trains_resumes_after_sigkill_exports_and_evaluates(tmp_path, algorithm):
    args = [sys.executable, str(RECIPES[algorithm]), "--out-dir", str(tmp_path), "--name", "r", *COMMON,
            *TINY[algorithm]]
    proc = subprocess.Popen(args, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = tmp_path / "r" / "checkpoint.pt"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists() and load_checkpoint(ckpt)["learner"]["steps_done"] > 0:
            break
        time.sleep(0.2)
    assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    proc.send_signal(signal.SIGKILL)  # at once: on an idle machine PPO reaches its budget within a second more
    proc.wait()
    killed = load_checkpoint(ckpt)
    assert killed["config"]["algorithm"] == killed["policy"]["algorithm"] == algorithm
    at_kill = killed["record"]["returns"].numel()
    assert 0 < at_kill < 160

    res = subprocess.run([*args, "--resume"], env=ENV, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["algorithm"] == algorithm and summary["resumes"] == 1 and summary["episodes"] >= 160
    assert summary["gradient_steps"] > killed["learner"]["steps_done"], "the learner went on from its checkpoint"
    tags = scalars(tmp_path / "tensorboard" / "r")
    steps = [s for s, _ in tags["episode/reward"]]
    assert steps == list(range(1, len(steps) + 1)) and len(steps) == summary["episodes"], "gap in the resumed curve"
    for tag in (*LOSS_TAGS[algorithm], "speed/gradient_steps_per_s", "final/success_rate"):
        assert tag in tags, tag

    # the exported policy: a small file naming its learner, rebuilt without the training stack
    policy, payload = load_policy(tmp_path / "r" / "policy.pt")
    assert payload["algorithm"] == algorithm and payload["sensors"] == "velocity"
    train_policy, _ = load_policy(ckpt)
    obs = TensorDict(observation=torch.randn(7, payload["net_kwargs"]["obs_dim"]), batch_size=[7])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = policy(obs.clone())["action"], train_policy(obs.clone())["action"]
    assert torch.equal(a, b), "policy.pt and the final checkpoint hold the same actor"
    assert a.isfinite().all()

    out = tmp_path / "eval.json"
    res = subprocess.run([sys.executable, str(ROOT / "recipes/evaluate.py"), str(tmp_path / "r" / "policy.pt"),
                          "--episodes", "40", "--json", str(out)],
                         env=ENV, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(out.read_text())["episodes"] == 40

    res = subprocess.run([sys.executable, str(ROOT / "recipes/compare_optimal.py"), str(tmp_path / "r" / "policy.pt"),
                          "--episodes", "16", "--targets", "1", "--spacing", "0.25", "--out", str(tmp_path / "opt"),
                          "--cache", str(tmp_path / "cache")], env=ENV, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert list((tmp_path / "opt").glob("*.json")), "compare_optimal wrote its JSON"

    # a checkpoint resumes only with its own learner
    from navrl.experiment.config import VRACERConfig
    from navrl.experiment.single_run import train

    with pytest.raises(ResumeMismatch, match=f"trained by {algorithm}"):
        train(VRACERConfig(out_dir=str(tmp_path), name="r", sensors="velocity", task="published", resume=True,
                            episodes=10_000, workers=0, progress=False, compile=False))


def test_each_learner_has_its_own_default_run_directory():
    """`train_velocity.py`, then `train_sac.py` and `train_ppo.py` with the same sensors and seed write three runs
    (V-RACER's name stays the one the studies and results use)."""
    from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)

    from navrl.experiment.config import VRACERConfig

    def config(algorithm: str):
        module = load_script(f"recipes/{algorithm}/{algorithm}_factories.py", f"{algorithm}_factories_for_names")
        return getattr(module, f"{algorithm.upper()}Config")

    sac, ppo = config("sac"), config("ppo")
    assert VRACERConfig(sensors="velocity", seed=0).run_name == "velocity_seed0"
    assert sac(sensors="velocity", seed=0).run_name == "sac_velocity_seed0"
    assert ppo(sensors="flow_blind", seed=2).run_name == "ppo_flow_blind_seed2"
    assert sac(sensors="velocity", name="mine").run_name == "mine"


@pytest.mark.parametrize("algorithm", ["sac", "ppo"])
def test_the_progress_bar_values_warn_nothing(algorithm, monkeypatch):
    """The bar's values are read every few seconds: SAC's alpha came from a parameter that requires grad, and
    ``float()`` of it warned ("Converting a tensor with requires_grad=True to a scalar") on every update."""
    import importlib
    import warnings

    from envs.navigation import task_preset

    monkeypatch.syspath_prepend(str(ROOT / "recipes" / algorithm))
    recipe = importlib.import_module(f"train_{algorithm}")
    config = getattr(importlib.import_module(f"{algorithm}_factories"), f"{algorithm.upper()}Config")
    learner = getattr(recipe, f"{algorithm.upper()}Learner")(config(hidden=(8,), envs_per_worker=4),
                                                             task_preset("published"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        values = learner.progress()
    assert values["steps"] == "0" and len(values) == 2
