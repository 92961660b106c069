"""`recipes/compare_learners.py` end to end on a rehearsal budget: every learner trains under the wall-clock budget,
stops by it, resumes as finished, and the table, curves and committed files come out; and `full`, SAC's stacks at
the full budget, with their table beside V-RACER's study rows."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "recipes/compare_learners.py"


def test_rehearsal_trains_every_learner_to_its_wall_clock_and_tabulates(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "learners"
    rehearsal = [sys.executable, str(SCRIPT), "run", "--minutes", "0.25", "--swimmers", "velocity", "--seeds", "0",
                 "--processes", "2", "--runs", str(runs), "--", "--final-eval-episodes", "32", "--eval-every", "20",
                 "--eval-episodes", "16", "--envs-per-worker", "16"]
    res = subprocess.run(rehearsal, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    for learner in ("vracer", "sac", "ppo"):
        s = json.loads((runs / f"{learner}_velocity_seed0" / "summary.json").read_text())
        assert s["algorithm"] == learner and s["stopped_by"] == "wall clock: 0.25 min", s["stopped_by"]
    again = subprocess.run(rehearsal, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "3 of 3 runs finished before; 0 to train" in again.stdout

    res = subprocess.run([sys.executable, str(SCRIPT), "table", "--runs", str(runs), "--out", str(out),
                          "--full-runs", str(tmp_path / "none")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = list(csv.DictReader(open(out / "runs.csv")))
    assert sorted(r["learner"] for r in rows) == ["ppo", "sac", "vracer"]
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 and float(r["wall_minutes"]) >= 0.25 for r in rows)
    curves = list(csv.DictReader(open(out / "learning_curves.csv")))
    assert {c["learner"] for c in curves} == {"ppo", "sac", "vracer"}
    assert all(float(c["wall_seconds"]) > 0 for c in curves), "each evaluation knows its wall clock"
    assert (out / "success_vs_wall_and_episodes.png").exists() and len(list((out / "policies").glob("*.pt"))) == 3
    assert "| vracer | velocity | 1 |" in res.stdout


@pytest.mark.slow  # ~70 s; the stack's training itself is in the default suite (tests/test_sac_stacked.py)
def test_full_trains_a_sac_stack_per_swimmer_and_tabulates_it_beside_the_study(tmp_path):
    runs, out = tmp_path / "full", tmp_path / "learners"
    tiny = ["--episodes", "24", "--envs-per-worker", "8", "--frames-per-batch", "128", "--init-random-frames", "256",
            "--batch-size", "32", "--hidden", "16", "16", "--utd-ratio", "0.25", "--eval-every", "100000",
            "--final-eval-episodes", "16", "--no-progress"]
    res = subprocess.run([sys.executable, str(SCRIPT), "full", "--seeds", "0", "1", "--processes", "2", "--runs",
                          str(runs), "--", *tiny], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    for swimmer in ("flow_blind", "vorticity"):
        for seed in (0, 1):
            s = json.loads((runs / f"sac_{swimmer}_seed{seed}" / "summary.json").read_text())
            assert s["algorithm"] == "sac" and s["stacked_runs"] == 2 and s["episodes"] >= 24
    # the equal-time runs are gone (as on a fresh clone): their committed summary gives the ten-minute column
    out.mkdir()
    shutil.copy(ROOT / "results/learners/summary.json", out / "summary.json")
    res = subprocess.run([sys.executable, str(SCRIPT), "table", "--runs", str(tmp_path / "none"), "--full-runs",
                          str(runs), "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    full = out / "full_budget"
    rows = list(csv.DictReader(open(full / "runs.csv")))
    assert sorted((r["swimmer"], r["seed"]) for r in rows) == [("flow_blind", "0"), ("flow_blind", "1"),
                                                               ("vorticity", "0"), ("vorticity", "1")]
    for r in rows:
        ends = float(r["success_rate"]) + float(r["exit"]) + float(r["collision"]) + float(r["timeout"])
        assert abs(ends - 1.0) < 1e-4 and float(r["mean_episode_length"]) > 0 and r["reached_budget"] == "False"
    groups = json.loads((full / "summary.json").read_text())["groups"]
    assert groups["flow_blind"]["vracer"]["n"] == 5 and groups["flow_blind"]["published"]["mean"] == 39.4
    assert groups["vorticity"]["sac"]["n"] == 2
    assert (full / "success_vs_episodes.png").exists() and len(list((full / "policies").glob("*.pt"))) == 4
    assert "| flow_blind | 14.0 %, 15.6 % |" in res.stdout  # the committed ten-minute means beside the new column
