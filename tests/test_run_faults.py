"""A run survives its own processes: a killed collector worker, a killed trainer, a non-finite step, two trainers on
one directory, a checkpoint that cannot be written.  Real processes and real signals where the fault is a process's.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from navrl.experiment import checkpoint as checkpoint_module
from navrl.experiment.checkpoint import load_checkpoint
from navrl.experiment.config import VRACERConfig
from navrl.experiment.export import tensorboard_scalars
from navrl.experiment.run import CheckpointWriteError, Run, RunDirectoryInUse, RunStopped
from navrl.experiment.single_run import train
from navrl.vracer.replay import ReFERReplayBuffer

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(sensors="flow_blind", envs_per_worker=16, frames_per_batch=128, warmup_frames=600, batch_size=64,
            memory_size=4096, eval_every=10**6, eval_episodes=16, final_eval_episodes=32, checkpoint_every=50,
            compile=False, progress=False)
# a worker killed between the trainer's liveness check and its weight update leaves the trainer waiting for the
# acknowledgement for TorchRL's WEIGHT_SYNC_TIMEOUT (60 s) before the death is seen (docs/training.md, "Faults"):
# 20 s here, so that the race costs the suite less (a live worker on a tiny run acknowledges in milliseconds)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "WEIGHT_SYNC_TIMEOUT": "20"}

pytestmark = pytest.mark.usefixtures("one_thread")


def _launch(tmp_path: Path, name: str, **overrides) -> subprocess.Popen:
    """`train` in a child process (its own process group is not needed: the test signals PIDs)."""
    cfg = {**TINY, "out_dir": str(tmp_path), "name": name, **overrides}
    code = ("import sys\nfrom navrl.experiment.config import VRACERConfig\n"
            "from navrl.experiment.single_run import main\n"
            f"sys.exit(main(VRACERConfig(**{cfg!r}), argv=[]))")
    return subprocess.Popen([sys.executable, "-c", code], env=ENV, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited (its new parent may be slow to reap it)


def _collector_workers(pid: int) -> list[int]:
    """The trainer's forked collector workers: children running the trainer's own command line."""
    own = Path(f"/proc/{pid}/cmdline").read_bytes()
    return [c for c in _children(pid) if Path(f"/proc/{c}/cmdline").read_bytes() == own]


def _wait_for(predicate, proc: subprocess.Popen, seconds: float = 240.0):
    deadline = time.time() + seconds
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        assert proc.poll() is None, f"the run ended early:\n{proc.stderr.read()[-3000:]}"
        time.sleep(0.2)
    raise AssertionError("timed out")


def _episodes_saved(ckpt: Path) -> int:
    try:
        return int(load_checkpoint(ckpt)["record"]["returns"].numel())
    except Exception:  # not written yet (or being replaced)
        return 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_local_worker_is_restarted_and_the_run_finishes(tmp_path):
    proc = _launch(tmp_path, "w", workers=1, episodes=300)
    ckpt = tmp_path / "w" / "checkpoint.pt"
    _wait_for(lambda: _episodes_saved(ckpt) >= 100, proc)
    workers = _wait_for(lambda: _collector_workers(proc.pid), proc)
    os.kill(workers[0], signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert "restart" in err and "exit code -9" in err  # logged: which worker, how it ended
    summary = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert summary["collector_restarts"] == 1 and summary["episodes"] >= 300
    assert "worker 0 (exit code -9)" in summary["collector_failures"][0]
    steps = [s for s, _ in tensorboard_scalars(tmp_path / "tensorboard" / "w", "episode/reward")]
    assert steps == list(range(1, summary["episodes"] + 1)), "one point per episode, none lost or doubled"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_no_process_of_a_killed_trainer_outlives_it(tmp_path):
    proc = _launch(tmp_path, "k", workers=2, episodes=10**6)
    _wait_for(lambda: (tmp_path / "k" / "config.json").exists() and len(_collector_workers(proc.pid)) == 2, proc)
    family = _children(proc.pid)  # the workers and any helper process (e.g. multiprocessing's resource tracker)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(p) for p in family):
        time.sleep(0.2)
    assert not [p for p in family if _alive(p)], "processes of the killed run still alive after 10 s"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_worker_out_of_restarts_stops_with_one_clear_line(tmp_path):
    proc = _launch(tmp_path, "s", workers=1, episodes=10**6, max_restarts=0)
    ckpt = tmp_path / "s" / "checkpoint.pt"
    _wait_for(lambda: _episodes_saved(ckpt) >= 50, proc)
    os.kill(_wait_for(lambda: _collector_workers(proc.pid), proc)[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert "Traceback" not in err, err[-3000:]
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: s stopped: collector worker 0 (exit code -9)") and "--resume" in line
    assert str(ckpt) in line and _episodes_saved(ckpt) >= 50


def _poison_after(monkeypatch, good_samples: int, times: int = 10**9) -> list[int]:
    """Make the memory hand out minibatches with a NaN observation after `good_samples` good ones (a test hook on
    the real sampling path); returns the count of poisoned ones."""
    real = ReFERReplayBuffer.sample
    calls, poisoned = [0], [0]

    def sample(self, *args, **kwargs):
        td = real(self, *args, **kwargs)
        calls[0] += 1
        if calls[0] > good_samples and poisoned[0] < times:
            poisoned[0] += 1
            obs = td.get("observation").clone()
            obs[0, 0] = float("nan")
            td.set("observation", obs)
        return td

    monkeypatch.setattr(ReFERReplayBuffer, "sample", sample)
    return poisoned


def test_a_non_finite_step_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    saved: list[dict] = []
    real_save = Run.save

    def save(self, payload, *args, **kwargs):
        real_save(self, payload, *args, **kwargs)
        saved.append({k: v.clone() for k, v in payload["net"].items()})

    monkeypatch.setattr(Run, "save", save)
    _poison_after(monkeypatch, good_samples=1500)
    cfg = VRACERConfig(**{**TINY, "out_dir": str(tmp_path), "name": "nan", "workers": 0, "episodes": 10**6})
    with pytest.raises(RunStopped, match=r"non-finite loss at gradient step 1,500") as info:
        train(cfg)
    assert "--resume" in str(info.value) and saved, "a checkpoint was written before the poisoned step"
    state = load_checkpoint(tmp_path / "nan" / "checkpoint.pt")
    net = state["policy"]["net"]
    assert all(torch.isfinite(v).all() for v in net.values())
    assert all(torch.equal(net[k], saved[-1][k]) for k in net), "the checkpoint is the last good save"
    assert state["learner"]["steps_done"] < 1500


def test_skip_mode_drops_the_poisoned_minibatches_and_counts_them(tmp_path, monkeypatch):
    poisoned = _poison_after(monkeypatch, good_samples=300, times=7)
    cfg = VRACERConfig(**{**TINY, "out_dir": str(tmp_path), "name": "skip", "workers": 0, "episodes": 150,
                           "on_nonfinite": "skip"})
    summary = train(cfg)
    assert poisoned[0] == 7 and summary["skipped_steps"] == 7
    net = load_checkpoint(tmp_path / "skip" / "checkpoint.pt")["policy"]["net"]
    assert all(torch.isfinite(v).all() for v in net.values())


def test_two_trainers_on_one_directory_and_a_resume_after_sigkill(tmp_path):
    proc = _launch(tmp_path, "d", workers=0, episodes=10**6)
    ckpt = tmp_path / "d" / "checkpoint.pt"
    _wait_for(lambda: _episodes_saved(ckpt) >= 50, proc)
    second = VRACERConfig(**{**TINY, "out_dir": str(tmp_path), "name": "d", "workers": 0, "episodes": 150})
    for cfg in (second, dataclasses.replace(second, resume=True)):
        with pytest.raises(RunDirectoryInUse, match=rf"in use by another training process \(pid {proc.pid}\)"):
            train(cfg)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    resumed = dataclasses.replace(second, resume=True, episodes=_episodes_saved(ckpt) + 40)
    summary = train(resumed)  # no manual clean-up: the killed run's lock went with it
    assert summary["resumes"] == 1
    again = train(resumed)  # resuming a finished run says so and changes nothing
    assert again == json.loads(json.dumps(summary))


def test_a_failing_checkpoint_write_leaves_the_previous_one(tmp_path, monkeypatch):
    real_save, writes = torch.save, [0]

    def failing_save(obj, f, *args, **kwargs):
        writes[0] += 1
        if writes[0] > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(checkpoint_module.torch, "save", failing_save)
    cfg = VRACERConfig(**{**TINY, "out_dir": str(tmp_path), "name": "disk", "workers": 0, "episodes": 10**6})
    with pytest.raises(CheckpointWriteError, match=r"No space left on device.*previous checkpoint \(\d[\d,]* "
                                                   r"episodes\) is intact") as info:
        train(cfg)
    assert "--resume" in str(info.value)
    monkeypatch.setattr(checkpoint_module.torch, "save", real_save)
    state = load_checkpoint(tmp_path / "disk" / "checkpoint.pt")  # the second write: intact and loadable
    assert state["record"]["returns"].numel() >= 100
    assert not list((tmp_path / "disk").glob(".*.tmp")), "no half-written temporary file is left"


# -- Ctrl-C -------------------------------------------------------------------------------------------------------
#: the recipe's flags of a tiny run (the recipe's defaults otherwise)
TINY_FLAGS = ["--sensors", "flow_blind", "--envs-per-worker", "16", "--frames-per-batch", "128", "--warmup-frames",
              "600", "--batch-size", "64", "--memory-size", "4096", "--eval-every", "1000000", "--eval-episodes", "16",
              "--final-eval-episodes", "32", "--checkpoint-every", "50", "--no-compile", "--no-progress"]


def _raise_on_call(monkeypatch, owner, name: str, after: int) -> list[int]:
    """Make ``owner.name`` raise KeyboardInterrupt (what Ctrl-C raises) on its call number `after` + 1."""
    real, calls = getattr(owner, name), [0]

    def interrupting(*args, **kwargs):
        calls[0] += 1
        if calls[0] == after + 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, interrupting)
    return calls


def test_ctrl_c_after_a_batch_saves_a_checkpoint_and_resume_goes_on(tmp_path, monkeypatch, capsys):
    """A KeyboardInterrupt where the run is consistent (after its gradient steps) saves a checkpoint there, says
    where and how to continue, and exits 130 without a traceback; that command continues the run, its curve whole."""
    from navrl.experiment.run import Run
    from navrl.experiment.single_run import main
    from navrl.experiment.training import EXIT_INTERRUPTED

    argv = [*TINY_FLAGS, "--workers", "0", "--episodes", "150", "--out-dir", str(tmp_path), "--name", "c"]
    _raise_on_call(monkeypatch, Run, "after_batch", after=20)  # past the warm-up: gradient steps were taken
    assert main(VRACERConfig(), argv=argv) == EXIT_INTERRUPTED == 130
    err = capsys.readouterr().err
    ckpt = tmp_path / "c" / "checkpoint.pt"
    state = load_checkpoint(ckpt)
    episodes = int(state["record"]["returns"].numel())
    assert 0 < episodes < 150 and state["learner"]["steps_done"] > 0
    assert f"c: checkpoint saved now, at {episodes:,} episodes: {ckpt}" in err
    assert err.rstrip().endswith(f"continue with: python {sys.argv[0]} " + " ".join(argv) + " --resume")
    assert "Traceback" not in err

    monkeypatch.undo()
    assert main(VRACERConfig(), argv=[*argv, "--resume"]) == 0
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert summary["resumes"] == 1 and summary["episodes"] >= 150
    steps = [s for s, _ in tensorboard_scalars(tmp_path / "tensorboard" / "c", "episode/reward")]
    assert steps == list(range(1, summary["episodes"] + 1)), "the interrupted batch's episodes are logged once"


def test_ctrl_c_inside_a_gradient_step_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    """Inside the learner's update a checkpoint could hold half a step: the last one is kept, and the message says
    so (and which), with the same command to continue."""
    from navrl.experiment.learner import VRACERLearner
    from navrl.experiment.single_run import main

    argv = [*TINY_FLAGS, "--workers", "0", "--episodes", "10000", "--out-dir", str(tmp_path), "--name", "g"]
    ckpt = tmp_path / "g" / "checkpoint.pt"
    real_update, seen = VRACERLearner.update, []

    def update(self, data):  # Ctrl-C in the first update after the first checkpoint with gradient steps in it
        if not seen and _episodes_saved(ckpt) and load_checkpoint(ckpt)["learner"]["steps_done"] > 0:
            seen.append(load_checkpoint(ckpt))
            raise KeyboardInterrupt
        return real_update(self, data)

    monkeypatch.setattr(VRACERLearner, "update", update)
    assert main(VRACERConfig(), argv=argv) == 130
    err = capsys.readouterr().err
    kept = load_checkpoint(ckpt)
    saved = int(seen[0]["record"]["returns"].numel())
    assert int(kept["record"]["returns"].numel()) == saved, "the checkpoint is the one written before"
    assert (f"g: interrupted inside its gradient steps, where a checkpoint could hold half a step: kept its last "
            f"checkpoint {ckpt} ({saved:,} episodes)") in err
    assert "continue with: python" in err and err.rstrip().endswith("--resume") and "Traceback" not in err


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups, /proc")
def test_a_real_ctrl_c_finishes_the_batch_saves_and_prints_the_command_that_continues(tmp_path):
    """SIGINT to the whole process group (what Ctrl-C in a terminal sends: the trainer and its collector worker),
    through the recipe itself: exit 130, no traceback, a checkpoint saved at the end of the batch; the printed
    command, run as printed, continues the run to its budget."""
    script = "recipes/train_velocity.py"
    args = [*TINY_FLAGS, "--workers", "1", "--episodes", "200", "--out-dir", str(tmp_path), "--name", "r"]
    # SIGINT as a terminal's foreground process has it: a suite started in the background by a shell without job
    # control (`.ci/run &`) runs with SIGINT ignored, which its children would inherit (the run then never sees
    # the Ctrl-C: exit 0, nothing on stderr)
    proc = subprocess.Popen([sys.executable, script, *args], env=ENV, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    ckpt = tmp_path / "r" / "checkpoint.pt"
    _wait_for(lambda: _episodes_saved(ckpt) >= 50, proc)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert "Ctrl-C: stopping after this batch" in err and "r: checkpoint saved now, at " in err
    command = err.strip().splitlines()[-1].removeprefix("continue with: ")
    assert command == "python " + " ".join([script, *args, "--resume"])
    saved = _episodes_saved(ckpt)
    assert f"at {saved:,} episodes: {ckpt}" in err

    import shlex

    done = subprocess.run([sys.executable, *shlex.split(command)[1:]], env=ENV, cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["resumes"] == 1 and summary["episodes"] >= 200 and summary["collector_restarts"] == 0
