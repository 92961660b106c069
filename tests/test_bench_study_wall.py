"""`benchmarks/bench_study_wall.py` on a rehearsal budget: the gauge, a tiny study, the gauge again, one record
(what it records, not how fast: no timing is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_rehearsal_records_the_study_between_two_gauges(tmp_path):
    record = tmp_path / "study.json"
    cmd = [sys.executable, str(ROOT / "benchmarks/bench_study_wall.py"), "--gauge-steps", "300", "--record",
           str(record), "--", "--quick", "--seeds", "1", "--swimmers", "flow_blind", "--episodes", "300",
           "--eval-episodes", "16", "--naive-episodes", "16"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    r = json.loads(record.read_text())
    assert r["study"]["runs"] == 1 and r["study"]["wall_seconds"] > 0
    assert r["study"]["gradient_steps"] > 0 and "flow_blind_seed0" in r["study"]["success"]
    for g in ("gauge_before", "gauge_after"):
        assert 0 < r[g]["ratio"] <= 1.5 and r[g]["alone_steps_per_s"] > 0
    assert r["tree"]["git_commit"] and r["command"][1] == "benchmarks/bench_study_wall.py"
