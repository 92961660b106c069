"""The navigation training recipe end to end on a tiny budget: logs, checkpoints, export, evaluation, resume."""

from __future__ import annotations

import dataclasses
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

from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.config import VRACERConfig, parse_args
from navrl.experiment.provenance import provenance
from navrl.experiment.run import summary_text
from navrl.experiment.single_run import train

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(episodes=120, workers=0, envs_per_worker=16, frames_per_batch=128, warmup_frames=600, batch_size=64,
            memory_size=4096, eval_every=60, eval_episodes=32, final_eval_episodes=64, checkpoint_every=40,
            compile=False, progress=False)


def scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}, acc.Tags()["images"]


def test_tiny_run_writes_logs_checkpoint_policy_and_summary(tmp_path):
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), **TINY)
    summary = train(cfg)
    run = tmp_path / cfg.run_name
    assert summary["episodes"] >= 120 and summary["gradient_steps"] > 0
    written = json.loads((run / "summary.json").read_text())
    assert written["evaluation"]["episodes"] == 64
    # where it came from: this command (no absolute path to the script), the checkout's commit, a clean tree or not
    origin = written["provenance"]
    assert set(origin) == {"argv", "git_commit", "git_clean"} and not Path(origin["argv"][0]).is_absolute()
    assert origin == provenance()
    tags, images = scalars(tmp_path / "tensorboard" / cfg.run_name)
    for tag in ("episode/reward", "episode/reward_avg201", "train/success_rate_avg201", "eval/success_rate",
                "eval/trip_time_mean", "eval/outcome_exit", "loss/loss_policy", "loss/loss_value", "loss/loss_kl",
                "refer/beta", "refer/far_fraction_memory", "refer/c_max", "refer/importance_weight",
                "refer/policy_scale", "train/lr", "speed/env_frames_per_s", "speed/gradient_steps_per_s",
                "train/outcome_exit_avg201", "final/success_rate"):
        assert tag in tags, tag
    steps = [s for s, _ in tags["episode/reward"]]
    assert steps == list(range(1, len(steps) + 1))
    assert {"eval/trajectories", "eval/heading_field"} <= set(images)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["kind"] == "training" and ckpt["record"]["returns"].numel() == summary["episodes"]
    assert (run / "training_curve.png").exists() and (run / "trajectories.png").exists()
    text = summary_text(summary, run)  # what a run prints at its end
    assert f"{summary['episodes']} episodes" in text and "deterministic evaluation, 64 episodes: success" in text
    # the exported policy evaluates without the training stack, through the CLI
    out = tmp_path / "eval.json"
    res = subprocess.run([sys.executable, str(ROOT / "recipes/evaluate.py"), str(run / "policy.pt"), "--episodes",
                          "40", "--json", str(out), "--png", str(tmp_path / "p.png")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text())["episodes"] == 40 and (tmp_path / "p.png").exists()
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg)


def test_evaluate_cli_rejects_foreign_and_corrupted_files(tmp_path):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    (tmp_path / "broken.pt").write_bytes(b"\x00" * 100)
    for name in ("foreign.pt", "broken.pt", "missing.pt"):
        res = subprocess.run([sys.executable, str(ROOT / "recipes/evaluate.py"), str(tmp_path / name)],
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 2 and "error:" in res.stderr, (name, res.stderr)


def test_command_line_overrides_every_field():
    cfg = parse_args(VRACERConfig(sensors="vorticity"), ["--seed", "3", "--episodes", "50", "--no-compile",
                                                            "--hidden", "64", "64", "--workers", "0"])
    assert (cfg.sensors, cfg.seed, cfg.episodes, cfg.compile, cfg.hidden, cfg.workers) == \
        ("vorticity", 3, 50, False, (64, 64), 0)


def test_paper_flag_restores_the_letters_values_and_explicit_flags_win():
    from navrl.experiment.config import LETTER_VRACER

    cfg = parse_args(VRACERConfig(lr=5e-4, memory_size=2**16, frames_per_gradient_step=2.0), ["--letter-vracer"])
    assert all(getattr(cfg, k) == v for k, v in LETTER_VRACER.items())
    cfg = parse_args(VRACERConfig(lr=5e-4), ["--letter-vracer", "--lr", "3e-4"])
    assert cfg.lr == 3e-4 and cfg.memory_size == LETTER_VRACER["memory_size"]


def test_sigkill_then_resume_continues_without_gaps(tmp_path):
    """Kill a run with SIGKILL after its first checkpoint, resume it, and read the TensorBoard curves back."""
    args = [sys.executable, str(ROOT / "recipes/train_flow_blind.py"), "--out-dir", str(tmp_path), "--name", "r",
            "--episodes", "400", "--workers", "0", "--envs-per-worker", "16", "--frames-per-batch", "128",
            "--warmup-frames", "600", "--batch-size", "64", "--memory-size", "4096", "--eval-every", "100000",
            "--final-eval-episodes", "32", "--checkpoint-every", "100", "--no-compile", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = tmp_path / "r" / "checkpoint.pt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists() and load_checkpoint(ckpt)["record"]["returns"].numel() >= 200:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be killed"
    time.sleep(1.0)  # let it log past the checkpoint
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    at_kill = load_checkpoint(ckpt)["record"]["returns"].numel()
    assert at_kill < 400
    res = subprocess.run([*args, "--resume"], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["resumes"] == 1 and summary["episodes"] >= 400
    tags, _ = scalars(tmp_path / "tensorboard" / "r")
    steps = [s for s, _ in tags["episode/reward"]]
    assert steps == list(range(1, len(steps) + 1)), "gap or duplicate in the resumed curve"
    assert len(steps) == summary["episodes"]


def test_a_wall_clock_budget_stops_the_run_and_its_summary_says_so(tmp_path):
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), **{**TINY, "episodes": 10**6, "max_minutes": 0.1})
    summary = train(cfg)
    assert summary["stopped_by"] == "wall clock: 0.1 min" and 0 < summary["episodes"] < 10**6
    assert 6.0 <= summary["wall_seconds"] < 60.0
    assert "stopped before its episode budget by wall clock" in summary_text(summary, tmp_path)
    # resumed with the same budget it is finished; with a larger one it trains on
    again = train(dataclasses.replace(cfg, resume=True))
    assert again["episodes"] == summary["episodes"]
    more = train(dataclasses.replace(cfg, resume=True, max_minutes=0.2))
    assert more["episodes"] > summary["episodes"] and more["wall_seconds"] >= 12.0


def test_stop_at_success_ends_the_run_after_the_evaluation_that_reaches_it(tmp_path, monkeypatch):
    import navrl.experiment.run as run_module

    real = run_module.evaluate
    calls = []

    def evaluate(env, policy, episodes, seed):  # the second periodic evaluation reaches the success asked for
        res = real(env, policy, episodes, seed=seed)
        calls.append(res)
        res.success.fill_(len(calls) >= 2)
        return res

    monkeypatch.setattr(run_module, "evaluate", evaluate)
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), **{**TINY, "episodes": 10**6, "eval_every": 30,
                                                                      "stop_at_success": 0.95})
    summary = train(cfg)
    assert summary["stopped_by"].startswith("success: 100.0% at the evaluation of episode")
    assert 60 <= summary["episodes"] < 90, "stopped at the batch after the second evaluation"


def test_the_heading_field_a_run_logs_is_drawn_in_the_runs_own_flow_and_task(tmp_path, monkeypatch):
    """A double-gyre run never reads the packaged cylinder wake: its TensorBoard heading field is the gyre's."""
    import navrl.experiment.run as run_module
    from envs.flow.analytic import DoubleGyre
    from envs.flow.field import FlowField
    from envs.navigation import task_preset

    def no_cylinder(*args, **kwargs):
        raise AssertionError("the run's heading field loaded a stored wake")

    real, drawn = run_module.plot_heading_field, []

    def plot_heading_field(policy, sensors, **kwargs):
        fig = real(policy, sensors, **kwargs)
        drawn.append((kwargs, fig.axes[0].images[0].get_extent()))
        return fig

    monkeypatch.setattr(FlowField, "load", no_cylinder)
    monkeypatch.setattr(run_module, "plot_heading_field", plot_heading_field)
    # the gyre's episodes mostly run their 300 steps: fewer episodes and gradient steps than TINY keep this quick
    cfg = VRACERConfig(sensors="velocity", task="double_gyre", out_dir=str(tmp_path), frames_per_gradient_step=16,
                       **{**TINY, "episodes": 32, "eval_every": 16, "eval_episodes": 16, "final_eval_episodes": 16})
    train(cfg)
    gyre = task_preset("double_gyre")
    assert drawn  # at least the evaluation at 16 episodes
    for kwargs, extent in drawn:
        assert isinstance(kwargs["env_kwargs"]["flow"], DoubleGyre) and kwargs["env_kwargs"]["config"] == gyre
        assert kwargs["target"] == tuple(gyre.target_center)
        assert tuple(extent) == pytest.approx(kwargs["env_kwargs"]["flow"].bounds)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores")
def test_the_learner_keeps_the_threads_asked_for_beside_a_collector_process(tmp_path, monkeypatch):
    """TorchRL's multi-process collector sets its process to (threads - workers) unless told: the learner of a
    run with --threads 2 and one worker would train on one thread.  Pinned: each update sees the threads asked for,
    and the summary records where the loop's time went."""
    import navrl.experiment.learner as learner_module

    seen = []
    real = learner_module.VRACERLearner.update

    def update(self, data):
        seen.append(torch.get_num_threads())
        return real(self, data)

    monkeypatch.setattr(learner_module.VRACERLearner, "update", update)
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), **{**TINY, "episodes": 40, "workers": 1,
                                                                      "threads": 2})
    summary = train(cfg)
    assert seen and set(seen) == {2}
    assert set(summary["phase_seconds"]) == {"collect", "learn", "after_batch"}
