"""`recipes/reproduce.py` end to end on a minimal budget (every figure, JSON, CSV, TensorBoard), and its pieces:
the wake convection-speed measurement on a flow with a known answer, option parsing, refusing to overwrite."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from envs import FlowField
from navrl.experiment.config import EVAL_SEED
from navrl.experiment.export import load_policy
from navrl.studies import study
from navrl.studies.wake_analysis import convection_speed

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import reproduce  # noqa: E402

sys.path.pop(0)

TINY = ["--seeds", "2", "--episodes", "40", "--eval-episodes", "60", "--naive-episodes", "200", "--no-progress",
        "--set", "warmup_frames=600", "batch_size=64", "memory_size=4096", "envs_per_worker=16",
        "frames_per_batch=128", "eval_every=20", "eval_episodes=32", "final_eval_episodes=32", "compile=false"]


pytestmark = pytest.mark.usefixtures("one_thread")


def assert_real_figure(path: Path) -> None:
    """A PNG of a sensible size with content (not blank: many non-white pixels and varied colours)."""
    image = np.asarray(Image.open(path).convert("RGB")).astype(float)
    h, w, _ = image.shape
    assert w >= 500 and h >= 350, (path, image.shape)
    not_white = (image < 245).any(-1).mean()
    assert not_white > 0.05 and image.std() > 20, (path, not_white, image.std())


def test_minimal_study_writes_every_output(tmp_path):
    out = tmp_path / "results"
    summary = reproduce.main(["--out", str(out), *TINY])
    assert set(summary["swimmers"]) == {"naive", "flow_blind", "vorticity", "velocity"}
    assert len(summary["runs"]) == 6 and {r["seed"] for r in summary["runs"]} == {0, 1}
    # machine-readable summary: JSON (strict: no NaN) and both CSV tables
    data = json.loads((out / "summary.json").read_text())
    assert data["study"]["evaluation_seed"] == EVAL_SEED and data["naive"]["episodes"] == 200
    for row in data["runs"]:
        assert row["evaluation_episodes"] == 60 and row["training_episodes"] >= 40 and row["gradient_steps"] > 0
        assert 0.0 <= row["success_rate"] <= 1.0 and math.isclose(sum(row["outcomes"].values()), 1.0, rel_tol=1e-5)
    for name, row in data["swimmers"].items():
        mean = np.mean([r["success_rate"] for r in data["runs"] if r["swimmer"] == name]) if name != "naive" else \
            data["naive"]["success_rate"]
        assert math.isclose(row["success_mean"], mean, rel_tol=1e-9, abs_tol=1e-12)
        assert (row["success_std"] is None) == (name == "naive")
    assert 0.7 < data["wake_convection_speed"]["speed"] < 1.0
    with open(out / "swimmers.csv") as fh:
        rows = {r["swimmer"]: r for r in csv.DictReader(fh)}
    assert float(rows["vorticity"]["letter_percent"]) == 47.2 and float(rows["naive"]["letter_percent"]) == 1.2
    with open(out / "runs.csv") as fh:
        run_rows = list(csv.DictReader(fh))
    assert len(run_rows) == 6
    for r in run_rows:  # where the exits went: the four edges add up to the exit share
        sides = [float(r[f"exit_{e}"]) for e in ("upstream", "downstream", "bottom", "top")]
        assert math.isclose(sum(sides), float(r["exit"]), abs_tol=1e-4)
    # what is committed of the runs: policies (with their task), summaries, every training episode, evaluations
    names = {r["run"] for r in data["runs"]}
    assert {f.stem for f in (out / "policies").glob("*.pt")} == names
    assert {f.stem for f in (out / "run_summaries").glob("*.json")} == names
    for f in (out / "run_summaries").glob("*.json"):  # the end state of each run's memory, as last logged
        last = json.loads(f.read_text())["last_diagnostics"]
        assert last["refer/reward_scale"] > 0 and math.isfinite(last["refer/reward_shift"]), f.name
        assert last["train/gradient_steps"] == json.loads(f.read_text())["gradient_steps"]
    episodes = np.load(out / "training_episodes.npz")
    for r in data["runs"]:
        assert episodes[f"{r['run']}/returns"].shape == (r["training_episodes"],)
        assert load_policy(out / "policies" / f"{r['run']}.pt")[1]["task_name"] == "published"  # the default
    with open(out / "periodic_evaluations.csv") as fh:
        evals = list(csv.DictReader(fh))
    assert {e["run"] for e in evals} == names and all(0 <= float(e["eval_success_rate"]) <= 1 for e in evals)
    for e in evals:  # and how the others ended: every episode ends one way
        ends = [float(e[c]) for c in ("eval_success_rate", "eval_exit", "eval_collision", "eval_timeout")]
        assert min(ends) >= 0 and math.isclose(sum(ends), 1.0, abs_tol=1e-4)
    assert data["study"]["task"]["name"] == "published" and set(data["versus_published"]) == set(data["swimmers"])
    # every figure, as PNG and in TensorBoard
    for name in reproduce.FIGURES:
        assert_real_figure(out / "figures" / f"{name}.png")
        assert data["figures"][name] == f"figures/{name}.png"
    acc = EventAccumulator(str(out / "runs" / "tensorboard" / "study"), size_guidance={"images": 0})
    acc.Reload()
    assert set(acc.Tags()["images"]) == {f"study/{name}" for name in reproduce.FIGURES}
    assert "study/success_velocity" in acc.Tags()["scalars"]
    assert (out / "runs" / ".gitignore").read_text().strip().endswith("*")  # checkpoints stay out of git
    # a second study in the same folder must be asked for explicitly
    with pytest.raises(SystemExit, match="--resume"):
        reproduce.main(["--out", str(out), *TINY])


def test_a_study_resumes_from_its_committed_outputs_a_few_seeds_at_a_time(tmp_path):
    """A study whose runs/ is gone (another session) goes on from what it committed: --seeds 2 --resume restores
    seed 0 from policies/, run_summaries/ and training_episodes.npz as finished (not trained again) and trains
    seed 1; the outputs then hold both, seed 0's unchanged."""
    import shutil

    out = tmp_path / "results"
    one = [a if a != "2" else "1" for a in TINY]  # --seeds 1
    first = reproduce.main(["--out", str(out), "--swimmers", "velocity", *one])
    assert [r["seed"] for r in first["runs"]] == [0]
    policy = (out / "policies" / "velocity_seed0.pt").read_bytes()
    run_summary = json.loads((out / "run_summaries" / "velocity_seed0.json").read_text())
    returns = np.load(out / "training_episodes.npz")["velocity_seed0/returns"]
    with open(out / "periodic_evaluations.csv") as fh:
        evaluations = list(csv.DictReader(fh))
    assert evaluations and all(e["eval_timeout"] != "" for e in evaluations)
    shutil.rmtree(out / "runs")  # what a new session finds: the committed outputs only

    second = reproduce.main(["--out", str(out), "--swimmers", "velocity", *TINY, "--resume"])
    assert [r["seed"] for r in second["runs"]] == [0, 1]
    assert not (out / "runs" / "velocity_seed0" / "checkpoint.pt").exists()  # restored, not trained again
    assert (out / "runs" / "velocity_seed1" / "checkpoint.pt").exists()
    assert (out / "policies" / "velocity_seed0.pt").read_bytes() == policy
    assert json.loads((out / "run_summaries" / "velocity_seed0.json").read_text()) == run_summary
    episodes = np.load(out / "training_episodes.npz")
    np.testing.assert_array_equal(episodes["velocity_seed0/returns"], returns)
    assert episodes["velocity_seed1/returns"].shape == (second["runs"][1]["training_episodes"],)
    # the same policy on the same common episodes in the same process: the same success
    assert second["runs"][0]["success_rate"] == pytest.approx(first["runs"][0]["success_rate"], abs=1e-6)
    with open(out / "periodic_evaluations.csv") as fh:
        again = list(csv.DictReader(fh))
    assert {e["run"] for e in again} == {"velocity_seed0", "velocity_seed1"}
    assert [e for e in again if e["run"] == "velocity_seed0"] == evaluations  # ends included, through the restore
    assert second["swimmers"]["velocity"]["runs"] == 2


def test_outputs_committed_with_success_only_restore_and_export_with_blank_ends(tmp_path):
    """A run committed before periodic_evaluations.csv had its ends columns (success only) restores, and is
    exported again with its success unchanged and its ends blank (not zeros: nothing was recorded)."""
    from navrl.experiment.export import export_run_outputs, restore_run_outputs, run_evaluation_table

    old, runs, new = tmp_path / "old", tmp_path / "runs", tmp_path / "new"
    for folder in ("policies", "run_summaries"):
        (old / folder).mkdir(parents=True)
    (old / "policies" / "flow_blind_seed0.pt").write_bytes(b"weights")
    (old / "run_summaries" / "flow_blind_seed0.json").write_text(json.dumps({"episodes": 3}))
    np.savez(old / "training_episodes.npz", **{"flow_blind_seed0/returns": np.zeros(3, np.float32),
                                                "flow_blind_seed0/success": np.zeros(3, np.bool_),
                                                "flow_blind_seed0/failure": np.ones(3, np.int8)})
    (old / "periodic_evaluations.csv").write_text("run,training_episode,eval_success_rate\n"
                                                  "flow_blind_seed0,1,0.25000\nflow_blind_seed0,3,0.50000\n")
    assert restore_run_outputs(old, runs, "flow_blind_seed0")
    table = run_evaluation_table(runs, "flow_blind_seed0")
    assert [step for step, _ in table] == [1, 3] and [v[0] for _, v in table] == [0.25, 0.5]
    assert all(np.isnan(v[1:]).all() for _, v in table)
    export_run_outputs(runs, ["flow_blind_seed0"], new)
    with open(new / "periodic_evaluations.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["training_episode"], r["eval_success_rate"]) for r in rows] == [("1", "0.25000"), ("3", "0.50000")]
    assert all(r["eval_exit"] == r["eval_collision"] == r["eval_timeout"] == "" for r in rows)


def test_a_resumed_study_deals_only_its_unfinished_runs_to_processes(tmp_path):
    """Three seeds finished, two to train, two processes: one unfinished run per process (the finished ones
    are not training work; dealt with the others, they took a process and stacked the two left in the other)."""
    from navrl.experiment.config import VRACERConfig
    from navrl.experiment.export import RESTORED
    from navrl.experiment.schedule import plan_processes

    configs = {"vorticity": [VRACERConfig(sensors="vorticity", seed=k, episodes=1000) for k in range(6)]}
    runs = tmp_path / "runs"
    for k, summary in [(0, {"episodes": 1000}), (1, {"episodes": 1003}), (2, {"episodes": 1000}),
                       (3, {"episodes": 500})]:  # seed 3 finished a smaller budget: not finished for this one
        (runs / f"vorticity_seed{k}").mkdir(parents=True)
        (runs / f"vorticity_seed{k}" / "summary.json").write_text(json.dumps(summary))
    (runs / "vorticity_seed4").mkdir()  # a checkpoint only: still training
    (runs / "vorticity_seed5").mkdir()
    (runs / "vorticity_seed5" / RESTORED).write_text("")  # restored from committed outputs
    (runs / "vorticity_seed2" / "summary.json").write_text("{broken")  # unreadable: trained again
    left = study.runs_to_train(configs, runs)["vorticity"]
    assert [c.seed for c in left] == [2, 3, 4]
    assert study.is_finished(runs / "vorticity_seed0", 1000)
    assert not study.is_finished(runs / "vorticity_seed9", 1000)
    plans = plan_processes([c for c in left if c.seed != 2], 2)
    assert sorted(len(p.stacks[0]) for p in plans) == [1, 1]


def test_max_stack_reaches_the_plan(monkeypatch):
    """`--max-stack 1` (train_study's max_stack) deals each run alone, one after another in its process."""
    from navrl.experiment.config import VRACERConfig

    dealt = []
    monkeypatch.setattr(study, "train_in_processes", lambda plans: dealt.append(plans) or [])
    configs = {"vorticity": [VRACERConfig(sensors="vorticity", seed=k, episodes=1000) for k in range(5)]}
    study.train_study(configs, "local", None, processes=2)
    study.train_study(configs, "local", None, processes=2, max_stack=1)
    stacked, alone = dealt
    assert sorted(len(st) for p in stacked for st in p.stacks) == [2, 3]
    assert sorted(len(p.stacks) for p in alone) == [2, 3] and all(len(st) == 1 for p in alone for st in p.stacks)


def test_convection_speed_of_a_travelling_street():
    """A synthetic street travelling at 0.85 U∞ (wavelength 0.85 T) is measured at 0.85 by both methods."""
    period, speed = 4.47, 0.85
    k = 2 * math.pi / (speed * period)

    def street(x, y, t):
        envelope = torch.exp(-((y.abs() - 0.6) ** 2) / 0.3) * torch.clamp(x / 3.0, 0.0, 1.0)
        omega = envelope * torch.sin(2 * math.pi * t / period - k * x) * torch.sign(y + 1e-9)
        return {"u": 1.0 - 0.3 * envelope, "v": envelope * torch.cos(2 * math.pi * t / period - k * x), "omega": omega}

    flow = FlowField.from_function(street, (-2.5, 14.5), (-6.5, 6.5), (209, 273), period, 48)
    measured = convection_speed(flow)
    assert measured["phase_velocity"] == pytest.approx(speed, rel=0.01)
    assert measured["correlation"] == pytest.approx(speed, rel=0.03)


def test_options():
    args = reproduce.parse_args(["--quick"])
    assert args.seeds == 2 and args.overrides["warmup_frames"] == reproduce.QUICK["set"]["warmup_frames"]
    args = reproduce.parse_args(["--seeds", "3", "--set", "lr=3e-4", "compile=false", "hidden=64,64"])
    assert args.seeds == 3 and args.episodes == reproduce.VRACERConfig().episodes
    assert args.overrides == {"lr": 3e-4, "compile": False, "hidden": (64, 64)}
    configs = study.study_configs(args)
    assert [c.seed for c in configs["velocity"]] == [0, 1, 2] and all(c.workers == 0 for c in configs["vorticity"])
    with pytest.raises(SystemExit):
        reproduce.parse_args(["--set", "no_such_field=1"])
    assert reproduce.parse_args(["--letter-vracer"]).overrides == reproduce.LETTER_VRACER
    assert reproduce.parse_args(["--letter-vracer", "--set", "lr=2e-4"]).overrides["lr"] == 2e-4
    # repeated --set add up (an ablation's own change, then a user's after --), the last value of a name winning
    twice = reproduce.parse_args(["--set", "timeouts=terminal", "lr=2e-4", "--set", "checkpoint_every=100", "lr=1e-4"])
    assert twice.overrides == {"timeouts": "terminal", "lr": 1e-4, "checkpoint_every": 100}
    with pytest.raises(SystemExit):  # a misspelt boolean is an error, not False
        reproduce.parse_args(["--set", "compile=ture"])
    # the published task by default, written under the git-ignored runs/ (never into the committed results/)
    assert args.task == "published" and all(c.task == "published" for c in configs["velocity"])
    assert args.out == Path("runs") / "study_published"
    letter = reproduce.parse_args(["--task", "letter"])
    assert letter.out == Path("runs") / "study_letter"
    assert {c.task for cfgs in study.study_configs(letter).values() for c in cfgs} == {"letter"}
    assert reproduce.parse_args(["--out", "results/study_published"]).out == Path("results/study_published")
    with pytest.raises(SystemExit):
        reproduce.parse_args(["--task", "no_such_task"])
    with pytest.raises(SystemExit):
        reproduce.parse_args(["--processes", "0"])
    assert reproduce.parse_args(["--processes", "1"]).processes == 1
    with pytest.raises(SystemExit):
        reproduce.parse_args(["--max-stack", "0"])
    assert reproduce.parse_args(["--max-stack", "1"]).max_stack == 1 and reproduce.parse_args([]).max_stack is None
