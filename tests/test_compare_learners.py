"""`recipes/compare_learners.py` end to end on a rehearsal budget: every learner trains under the wall-clock budget,
stops by it, resumes as finished, and the table, curves and committed files come out."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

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

    res = subprocess.run([sys.executable, str(SCRIPT), "table", "--runs", str(runs), "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = list(csv.DictReader(open(out / "runs.csv")))
    assert sorted(r["learner"] for r in rows) == ["ppo", "sac", "vracer"]
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 and float(r["wall_minutes"]) >= 0.25 for r in rows)
    curves = list(csv.DictReader(open(out / "learning_curves.csv")))
    assert {c["learner"] for c in curves} == {"ppo", "sac", "vracer"}
    assert all(float(c["wall_seconds"]) > 0 for c in curves), "each evaluation knows its wall clock"
    assert (out / "success_vs_wall_and_episodes.png").exists() and len(list((out / "policies").glob("*.pt"))) == 3
    assert "| vracer | velocity | 1 |" in res.stdout
