"""A Ctrl-C through a parent that waits for its children (`navrl.experiment.child_processes`, and the thread pool of
`recipes/compare_learners.py`): the children, which hear it too, finish what they do on it (a training run: its
checkpoint) before the parent returns; neither `subprocess.run` nor a `multiprocessing` parent's clean-up lets them,
and the thread pool starts none of the jobs still queued."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: a child that, on SIGINT, takes a second to "save" (as a run finishing its batch and checkpoint), then exits 130
CHILD = """
import signal, sys, time
from pathlib import Path
out = Path(sys.argv[1])
def stop(signum, frame):
    time.sleep(1.0)
    (out / "saved").write_text("yes")
    sys.exit(130)
signal.signal(signal.SIGINT, stop)
(out / "ready").write_text("yes")
time.sleep(60)
"""

PARENTS = {
    "run_child": """
import sys
from navrl.experiment.child_processes import run_child
sys.exit(run_child([sys.executable, "-c", sys.argv[2], sys.argv[1]]))
""",
    "multiprocessing": """
import multiprocessing as mp, sys
from navrl.experiment.child_processes import ctrl_c_goes_to_children
def child(code, out):  # the spawned process is the child that saves
    sys.argv = ["child", out]
    exec(code, {"__name__": "child"})
if __name__ == "__main__":
    p = mp.get_context("spawn").Process(target=child, args=(sys.argv[2], sys.argv[1]))
    p.start()
    with ctrl_c_goes_to_children():
        try:
            p.join()
        finally:
            if p.is_alive():
                p.terminate()
            p.join()
    sys.exit(0)
""",
}


@pytest.mark.parametrize("parent", sorted(PARENTS))
def test_a_ctrl_c_to_the_group_lets_the_children_finish_saving(tmp_path, parent):
    script = tmp_path / "parent.py"
    script.write_text(PARENTS[parent])
    # a terminal's foreground group: its own session, SIGINT at its default (a suite run in the background has it
    # ignored, and its children would inherit that)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path), CHILD], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not (tmp_path / "ready").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the child did not start"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the parent and its children hear it
    rc = proc.wait(timeout=60)
    assert (tmp_path / "saved").exists(), "the parent stopped its child before the child finished on the Ctrl-C"
    assert rc == (130 if parent == "run_child" else 0), rc  # run_child returns the child's exit code


#: `recipes/compare_learners.py full` on two swimmers, one at a time, each "training" the child above
QUEUE_PARENT = """
import argparse, importlib.util, sys
from pathlib import Path
out, code = Path(sys.argv[1]), sys.argv[2]
spec = importlib.util.spec_from_file_location("compare_learners", "recipes/compare_learners.py")
cl = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cl)
cl.full_command = lambda swimmer, *rest: (out / swimmer).mkdir() or [sys.executable, "-c", code, str(out / swimmer)]
args = argparse.Namespace(swimmers=["flow_blind", "vorticity"], seeds=[0], runs=out / "runs", processes=1,
                          task="published", recipe_args=[])
sys.exit(cl.train_full(args))
"""


def test_a_ctrl_c_through_compare_learners_lets_the_running_stack_save_and_starts_no_more(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(QUEUE_PARENT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path), CHILD], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "flow_blind" / "ready").exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the first stack did not start"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert (tmp_path / "flow_blind" / "saved").exists(), "the running stack was stopped before it saved"
    assert not (tmp_path / "vorticity").exists(), "the queued stack started after the Ctrl-C"
    assert proc.returncode == 130 and "stopped by Ctrl-C" in out, (proc.returncode, out)
