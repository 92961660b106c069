"""Ray collector workers that join the weight sync late (issue: a busy machine or a slow cluster).

A module of its own, so that its runs start their own local Ray instance: in a process whose instance already
hosted other runs' collectors (the module fixture of `test_ray_backend.py`), the rehearsal delay was not reached
(the run took 13 s), so these tests would not test what they say.
"""

from __future__ import annotations

import time

import pytest
import torch
from test_ray_backend import TINY  # tests/ is on sys.path (pytest prepends it)

from navrl.backends.ray_collectors import CollectorWorkerError
from navrl.experiment.config import VRACERConfig
from navrl.experiment.run import RunStopped
from navrl.experiment.single_run import train


@pytest.mark.ray
@pytest.mark.slow  # 70 s asleep by design; the test below holds the deadline to ours in the default suite
def test_a_worker_that_joins_the_weight_sync_late_still_joins(tmp_path, monkeypatch):
    """A worker that reaches the weight-sync rendezvous 70 s late (past TorchRL's fixed 60 s, as a worker started
    late on a busy machine or a slow cluster does) joins within the default --ray-connect-timeout, and the run
    trains to its budget. Reproduced without loading the machine: every worker sleeps before it joins."""
    ray = pytest.importorskip("ray")
    import navrl.backends.ray_collectors as ray_collectors

    assert not ray.is_initialized(), "this test needs the run to start its own Ray instance"
    monkeypatch.setattr(ray_collectors, "JOIN_DELAY", 70.0)
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), name="late", episodes=60, backend="ray",
                        **{**TINY, "workers": 1})
    assert cfg.ray_connect_timeout == ray_collectors.DEFAULT_CONNECT_TIMEOUT > 70
    started = time.monotonic()
    summary = train(cfg)
    assert time.monotonic() - started > 70, "the delay happened"
    assert summary["episodes"] >= 60 and summary["backend"] == "ray" and summary["collector_restarts"] == 0


@pytest.mark.ray
def test_a_worker_later_than_the_limit_stops_the_run_with_one_line(tmp_path, monkeypatch):
    """Past --ray-connect-timeout the run stops with one line: which worker, what it waited for and how long, and
    how to continue (no checkpoint yet here: rerun the command) -- not TorchRL's DistStoreError traceback. A worker
    30 s late would join within TorchRL's own 60 s: stopping at 8 s shows the deadline in force is ours."""
    pytest.importorskip("ray")
    import navrl.backends.ray_collectors as ray_collectors

    monkeypatch.setattr(ray_collectors, "JOIN_DELAY", 30.0)
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), name="too_late", episodes=60, backend="ray",
                        ray_connect_timeout=8.0, **{**TINY, "workers": 1})
    with pytest.raises(RunStopped) as info:
        train(cfg)
    message = str(info.value)
    assert "\n" not in message
    assert "worker 0 (navrl/too_late/g0/w0) did not join the weight sync within 8 s" in message
    assert "--ray-connect-timeout" in message and "rerun the same command" in message
    assert isinstance(info.value.__cause__, CollectorWorkerError)
    with pytest.raises(ValueError, match="--ray-connect-timeout must be a positive"):
        ray_collectors.RayCollectorGroup(lambda seed: None, torch.nn.Linear(1, 1), num_workers=1,
                                         frames_per_batch=8, connect_timeout=0)
