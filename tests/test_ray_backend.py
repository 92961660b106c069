"""The Ray backend on a real local Ray instance: 2 collector workers feeding the driver's ReF-ER memory, weights
reaching the workers, a worker killed mid-run (restart, and stop-with-checkpoint), and a 2-run sweep.

Tests marked ``ray`` need the optional extra (``pip install -e .[ray]``; CI installs it) and skip without it; the
others check what must hold without Ray (the install hint, flags, sweep validation, trajectory tags).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from navrl.backends.ray_collectors import CollectorWorkerError, WorkerTag
from navrl.backends.ray_runtime import RAY_INSTALL_HINT, RayRuntime
from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.config import VRACERConfig, parse_args, task_of
from navrl.experiment.factories import make_collector, make_learner
from navrl.experiment.run import RunStopped
from navrl.experiment.single_run import train
from navrl.studies.ray_sweep import run_on_ray

ROOT = Path(__file__).resolve().parents[1]
# 2 workers x 16 swimmers, 8 steps per batch; random-policy episodes last ~30 steps, so ~1 episode per batch/worker
TINY = dict(workers=2, envs_per_worker=16, frames_per_batch=128, warmup_frames=600, batch_size=64, memory_size=8192,
            eval_every=10**6, eval_episodes=16, final_eval_episodes=32, checkpoint_every=40, compile=False,
            progress=False)


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance (2 CPUs: the CI machine's cores) shared by the tests of this module that use it."""
    pytest.importorskip("ray")
    with_ray = RayRuntime(num_cpus=2).start()
    yield
    with_ray.stop()


def _same(a: TensorDict, b: TensorDict) -> bool:
    return bool((a == b).all())


def _kill_after_checkpoint(ckpt: Path, actor_name: str, min_episodes: int, out: dict) -> threading.Thread:
    """Kill the named Ray collector actor once the run's checkpoint holds ``min_episodes`` episodes."""
    import ray

    def kill():
        # no short deadline: with both cores busy the run's first checkpoint was seen to take over 240 s; a run that
        # ends first (its summary written) is left alone, and the test then says the worker was not killed
        deadline = time.time() + 1200
        while time.time() < deadline and not (ckpt.parent / "summary.json").exists():
            try:
                if ckpt.exists() and load_checkpoint(ckpt)["record"]["returns"].numel() >= min_episodes:
                    break
            except Exception:  # noqa: BLE001 -- the file is being replaced; read it again
                pass
            time.sleep(0.05)
        if not ckpt.exists() or (ckpt.parent / "summary.json").exists():
            return
        out["episodes_at_kill"] = load_checkpoint(ckpt)["record"]["returns"].numel()
        ray.kill(ray.get_actor(actor_name), no_restart=True)
        out["killed"] = True

    thread = threading.Thread(target=kill, daemon=True)
    thread.start()
    return thread


# ---------------------------------------------------------------------------------------------------- without Ray
def test_missing_ray_says_how_to_install_it(tmp_path):
    """With Ray not importable, --backend ray fails before writing anything, naming the install command."""
    code = ("import sys; sys.modules['ray'] = None\n"  # makes `import ray` raise ImportError, as without the extra
            "from navrl.experiment.config import VRACERConfig\nfrom navrl.experiment.single_run import train\n"
            f"train(VRACERConfig(backend='ray', out_dir={str(tmp_path)!r}, episodes=1))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode != 0
    assert "ImportError" in res.stderr and RAY_INSTALL_HINT in res.stderr and "optional extra" in res.stderr
    assert not any(tmp_path.iterdir()), "nothing is written for a backend that cannot run"


def test_backend_flags():
    cfg = parse_args(VRACERConfig(), ["--backend", "ray", "--ray-address", "auto", "--max-restarts", "0"])
    assert (cfg.backend, cfg.ray_address, cfg.max_restarts) == ("ray", "auto", 0)
    assert (VRACERConfig().backend, VRACERConfig().ray_address) == ("local", "")
    with pytest.raises(SystemExit):
        parse_args(VRACERConfig(), ["--backend", "mpi"])


def test_worker_tags_make_trajectory_ids_unique():
    ids = torch.arange(6, dtype=torch.int32).view(2, 3)
    tagged = {}
    for generation in range(2):
        for worker in range(3):
            td = TensorDict({("collector", "traj_ids"): ids.clone()}, [2, 3])
            out = WorkerTag(worker, 3, generation)(td)
            assert (out["collector", "worker"] == worker).all()
            assert torch.equal(out["collector", "traj_ids"] & 0xFFFFFFFF, ids.long()), "the local id is kept"
            tagged[(worker, generation)] = set(out["collector", "traj_ids"].flatten().tolist())
    union = set().union(*tagged.values())
    assert len(union) == sum(len(v) for v in tagged.values()), "no id shared by two workers or generations"


def test_the_driver_says_what_it_waits_for_while_the_workers_start(monkeypatch, capsys):
    """Between Ray's "Started a local Ray instance" and the first progress bar the workers start and join the weight
    sync, minutes on a busy machine: the group says so, with the longest wait (--ray-connect-timeout), and when they
    joined.  Ray itself is faked: what is checked is the group's own lines."""
    from types import SimpleNamespace

    from navrl.backends import ray_collectors

    class FakeRuntime:
        def __init__(self, *args, **kwargs):
            pass

        def start(self):
            return self

        def stop(self):
            pass

    handle = SimpleNamespace(_actor_id=SimpleNamespace(hex=lambda: "a0"))
    monkeypatch.setattr(ray_collectors, "RayRuntime", FakeRuntime)
    monkeypatch.setattr(ray_collectors.RayCollectorGroup, "_check_resources", lambda self: None)
    monkeypatch.setattr(ray_collectors.RayCollectorGroup, "_connect",
                        lambda self, g, n: SimpleNamespace(remote_collectors=[handle] * n, shutdown=lambda: None))
    said: list[str] = []
    ray_collectors.RayCollectorGroup(lambda seed: None, torch.nn.Linear(1, 1), num_workers=2, frames_per_batch=64,
                                     connect_timeout=123.0, name="navrl/velocity_seed0", say=said.append)
    assert said[0] == ("Ray: starting 2 collector workers (navrl/velocity_seed0/g0/w*) and waiting for them to join "
                       "the weight sync (each starts its process, imports torch, builds its env): at most 123 s "
                       "(--ray-connect-timeout)")
    assert said[1].startswith("Ray: 2 collector workers (navrl/velocity_seed0/g0/w*) joined in ") and len(said) == 2
    ray_collectors.RayCollectorGroup(lambda seed: None, torch.nn.Linear(1, 1), num_workers=1, frames_per_batch=64)
    err = capsys.readouterr().err  # by default on stderr, beside where the bar will be
    assert "Ray: starting 1 collector worker (navrl/g0/w*)" in err and "at most 300 s" in err


def test_sweep_rejects_clashing_or_existing_runs(tmp_path):
    a = VRACERConfig(out_dir=str(tmp_path), seed=1)
    with pytest.raises(ValueError, match="distinct names"):
        run_on_ray([a, dataclasses.replace(a)])
    with pytest.raises(ValueError, match="local backend"):
        run_on_ray([dataclasses.replace(a, backend="ray")])
    (tmp_path / a.run_name).mkdir()
    (tmp_path / a.run_name / "config.json").write_text("{}")
    with pytest.raises(FileExistsError, match="resume"):
        run_on_ray([a])


# ---------------------------------------------------------------------------------------------------- with Ray
@pytest.mark.ray
def test_killed_worker_is_restarted_and_training_goes_on(tmp_path, caplog):
    """A recipe run on its own local Ray: kill collector worker 0 after the first checkpoint; the group is rebuilt,
    the run reaches its episode budget, and Ray is stopped afterwards (if this run started it)."""
    ray = pytest.importorskip("ray")
    had_ray = ray.is_initialized()
    cfg = VRACERConfig(sensors="velocity", out_dir=str(tmp_path), name="restart", episodes=200, backend="ray",
                        max_restarts=3, **TINY)
    kill = {}
    thread = _kill_after_checkpoint(tmp_path / "restart" / "checkpoint.pt", "navrl/restart/g0/w0", 40, kill)
    with caplog.at_level("WARNING", logger="navrl.backends.ray_collectors"):
        summary = train(cfg)
    thread.join(timeout=5)
    assert kill.get("killed"), "the worker was not killed during the run"
    assert summary["collector_restarts"] == 1 and summary["backend"] == "ray"
    assert summary["episodes"] >= 200 > kill["episodes_at_kill"], "training went on after the restart"
    assert any("worker 0" in r.message and "died" in r.message and "restart 1 of 3" in r.message
               for r in caplog.records)
    assert json.loads((tmp_path / "restart" / "summary.json").read_text())["collector_restarts"] == 1
    assert ray.is_initialized() == had_ray, "the run stops the Ray instance it started, and only that one"


@pytest.mark.ray
def test_two_workers_fill_the_buffer_and_receive_weights(local_ray):
    """Train with 2 Ray workers: every stored episode is one worker's trajectory, both workers' reach the memory,
    and each batch after a weight push was acted with the pushed weights (recomputed here from its observations)."""
    cfg = VRACERConfig(sensors="velocity", lr=1e-3, name="weights", backend="ray", **TINY)
    ac, trainer = make_learner(dataclasses.replace(cfg, memory_size=10**5, batch_size=64, frames_per_gradient_step=4,
                                                   compile=False), task_of(cfg))
    buffer = trainer.buffer
    initial = TensorDict.from_module(ac.net).data.clone()
    pushed = {}  # worker -> the driver's weights at the last push to it
    batches, checked = [], 0
    collector = make_collector(cfg, ac.policy, seed=0)
    try:
        for i, data in enumerate(collector):
            worker = int(data["collector", "worker"].flatten()[0])
            assert (data["collector", "worker"] == worker).all(), "an async batch comes from one worker"
            if worker in pushed:  # acted with the weights pushed after this worker's previous batch
                with pushed[worker].to_module(ac.net), torch.no_grad():
                    loc = ac.net(data["observation"])[0]
                torch.testing.assert_close(loc, data["loc"], rtol=1e-4, atol=1e-5)
                checked += not _same(pushed[worker], initial)
            batches.append(data.clone())
            for _ in range(trainer.observe(data)):
                trainer.step()
            collector.update_policy_weights_()
            pushed[worker] = TensorDict.from_module(ac.net).data.clone()
            if i >= 60 and checked >= 4:
                break
        remote = collector.worker_policies()
        for w, policy in enumerate(remote):
            assert _same(TensorDict.from_module(policy.module[0].module).data.cpu(), pushed[w]), w
    finally:
        collector.shutdown()
    assert checked >= 4, "batches acted with updated weights were checked"
    assert not _same(pushed[0], initial) and not _same(pushed[1], initial), "the weights were trained"

    # every stored episode is exactly one collected trajectory; both workers' episodes are there
    trajs: dict[int, list] = {}
    for batch in batches:
        flat = batch.reshape(-1, batch.shape[-1])
        for row in flat:  # [T] steps of one env, in time order
            for t in range(row.shape[0]):
                trajs.setdefault(int(row["collector", "traj_ids"][t]), []).append(row[t])
    complete = {tid: torch.stack(steps) for tid, steps in trajs.items() if bool(steps[-1]["next", "done"])}
    storage = buffer.storage
    by_first_obs = {tuple(tr["observation"][0].tolist()): tid for tid, tr in complete.items()}
    workers_stored = set()
    for e in range(storage.num_episodes):
        rows = storage.rows(storage.episode_slots(e))
        tid = by_first_obs[tuple(rows["observation"][0].tolist())]
        tr = complete[tid]
        assert torch.equal(tr["observation"].reshape(len(tr), -1), rows["observation"]), "one trajectory per episode"
        torch.testing.assert_close(tr["action"].reshape(len(tr), -1), rows["action"])
        workers_stored.add(int(tr["collector", "worker"][0]))
    assert storage.num_episodes == len(complete), "no complete episode lost or duplicated"
    assert workers_stored == {0, 1}, "episodes from both workers reach the memory"


@pytest.mark.ray
def test_killed_worker_without_restarts_stops_with_checkpoint_intact(tmp_path, local_ray):
    """max_restarts=0 (synchronous collection): a killed worker stops the run with an error naming it; the last
    checkpoint is intact and the run resumes from it (here on the local backend)."""
    cfg = VRACERConfig(sensors="flow_blind", out_dir=str(tmp_path), name="fatal", episodes=400, backend="ray",
                        max_restarts=0, sync_collector=True, **TINY)
    ckpt = tmp_path / "fatal" / "checkpoint.pt"
    kill = {}
    thread = _kill_after_checkpoint(ckpt, "navrl/fatal/g0/w1", 40, kill)
    # the collector's error, as the run's stop (which names the intact checkpoint and --resume)
    with pytest.raises(RunStopped, match=r"(?s)worker 1 \(navrl/fatal/g0/w1\) died after 0 restart.*--resume") as info:
        train(cfg)
    assert isinstance(info.value.__cause__, CollectorWorkerError)
    thread.join(timeout=5)
    assert kill.get("killed")
    state = load_checkpoint(ckpt, kind="training")
    assert state["record"]["returns"].numel() >= kill["episodes_at_kill"] >= 40
    assert not (tmp_path / "fatal" / "summary.json").exists(), "the run stopped"
    resumed = train(dataclasses.replace(cfg, backend="local", workers=0, episodes=80, resume=True))
    assert resumed["resumes"] == 1 and resumed["episodes"] >= 80


@pytest.mark.ray
def test_sweep_runs_one_task_per_run(tmp_path, local_ray):
    base = VRACERConfig(sensors="flow_blind", out_dir=str(tmp_path), episodes=40, workers=0, envs_per_worker=16,
                         frames_per_batch=128, warmup_frames=400, batch_size=32, memory_size=4096, eval_every=10**6,
                         final_eval_episodes=16, checkpoint_every=20, compile=False)
    configs = [dataclasses.replace(base, seed=1), dataclasses.replace(base, sensors="velocity", seed=2)]
    summaries = run_on_ray(configs, cpus_per_run=1)
    assert [s["run"] for s in summaries] == ["flow_blind_seed1", "velocity_seed2"]
    for cfg, s in zip(configs, summaries, strict=True):
        run = tmp_path / cfg.run_name
        assert s["episodes"] >= 40 and json.loads((run / "summary.json").read_text())["seed"] == cfg.seed
        assert (run / "checkpoint.pt").exists() and (run / "policy.pt").exists()
        assert s["ray"]["pid"] != os.getpid() and Path(s["ray"]["run_dir"]) == run.resolve()

