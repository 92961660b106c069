"""Ctrl-C through a parent that waits for training children (`recipes/ablations.py`, the study's processes).

A Ctrl-C in a terminal sends SIGINT to every process of the foreground group: the parent and the children it
started.  Each training child then stops after its batch and saves a checkpoint (`navrl.experiment.training`).
A parent that took the Ctrl-C as a KeyboardInterrupt would kill its children before they save: `subprocess.run`
kills its child 0.25 s after the interrupt, and a `multiprocessing` parent's clean-up terminates the ones alive.
So while the children run, the parent ignores SIGINT and lets them stop as they choose; it sees their exit codes.
A SIGINT sent to the parent alone is then ignored: send it to the process group (``kill -INT -PGID``), as the
terminal does.
"""

from __future__ import annotations

import signal
import subprocess
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

__all__ = ["ctrl_c_goes_to_children", "run_child"]


@contextmanager
def ctrl_c_goes_to_children() -> Iterator[None]:
    """Ignore SIGINT in this process for the block (enter it after the children have started: a child started
    inside it would inherit the ignoring and never see the Ctrl-C).  Outside the main thread, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run_child(cmd: Sequence[str], **popen_kwargs) -> int:
    """Run `cmd` and return its exit code, this process deaf to Ctrl-C while it runs (the child hears it)."""
    with subprocess.Popen(list(cmd), **popen_kwargs) as child, ctrl_c_goes_to_children():
        return child.wait()
