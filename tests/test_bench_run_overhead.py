"""The run-overhead gauge's round (`benchmarks/bench_run_overhead.py`) on a tiny window: what it measures, not how
fast (no timing is asserted)."""

from __future__ import annotations

from pathlib import Path

import pytest
from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)

ROOT = Path(__file__).resolve().parents[1]


def _gauge():
    return load_script("benchmarks/bench_run_overhead.py", "bench_run_overhead")


@pytest.mark.slow
def test_a_round_splits_its_window_and_leaves_the_training_loop_as_it_was(tmp_path, monkeypatch):
    from navrl.experiment import training

    gauge = _gauge()
    monkeypatch.chdir(ROOT)  # the round imports the tree's recipe from ./recipes
    loop_parts = (training.make_collector, training.Run.__init__, training.Run.save, training.Run.log_episodes)
    fig = gauge.one_round(steps=512, seed=0, out_dir=str(tmp_path), warm_steps=128,
                          overrides={"warmup_frames": 1024, "workers": 0, "progress": False})
    assert (training.make_collector, training.Run.__init__, training.Run.save, training.Run.log_episodes) == loop_parts
    assert fig["steps"] >= 512 and fig["alone_steps"] == fig["steps"]  # the twin took exactly the run's steps
    parts = fig["parts_s"]
    assert set(gauge.PARTS) | {"other"} == set(parts)
    assert parts["store"] <= parts["learn"] and parts["learn"] > 0
    assert parts["other"] >= 0, "the timed parts overlap or the twin's turns were counted in the run's window"
    assert 0 < fig["ratio"] == pytest.approx(fig["run_steps_per_s"] / fig["alone_steps_per_s"])
    assert fig["calls"]["learn"] > 0 and fig["episodes"] > 0
