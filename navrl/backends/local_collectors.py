"""The default local backend's collector processes, made to survive their own faults: `LocalCollectorGroup`.

TorchRL's multi-process collectors (``MultiAsyncCollector`` / ``MultiSyncCollector``) stop the whole run with a
raw ``RuntimeError`` when one worker dies, and a worker whose trainer is killed lives on as an orphan.  Here:

* a dead worker is reported (which worker, its exit code), the collector is rebuilt with fresh env seeds and the
  trainer's current weights, and iteration goes on, at most ``max_restarts`` times (``--max-restarts``, the
  option the Ray backend uses too); then :class:`CollectorWorkerError` is raised for the run to stop cleanly;
* trajectory ids of a rebuilt collector are moved past the old ones (``generation << 32``), since its counter
  starts again at 0 and the ReF-ER writer would otherwise splice a new episode onto a dead worker's unfinished one;
* every worker dies with its trainer, however the trainer dies (SIGKILL included): :func:`die_with_parent` asks
  Linux to send the worker SIGKILL when its parent exits, and a watchdog thread covers other systems.

Episodes in flight in a dead worker are lost (their finished steps stay unfinished in the writer's staging area);
no episode is counted twice.
"""

from __future__ import annotations

import ctypes
import logging
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase

__all__ = ["CLOSE_IN_WORKERS", "RESTART_SEED_STRIDE", "CollectorWorkerError", "LocalCollectorGroup", "die_with_parent",
           "iterate_generations", "worker_env"]

log = logging.getLogger(__name__)

#: env seeds of rebuilt collectors: ``seed + RESTART_SEED_STRIDE * generation``, far from every other worker's seed
RESTART_SEED_STRIDE = 104_729
_PR_SET_PDEATHSIG = 1


class CollectorWorkerError(RuntimeError):
    """A collector worker died or raised, and the run cannot go on (no restart left, or restarting is futile)."""


def die_with_parent(parent_pid: int, poll_seconds: float = 1.0) -> None:
    """Make this process exit when ``parent_pid`` (its parent) is gone, however the parent died.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, checked against a parent that died before the call.  Everywhere: a
    daemon thread that exits the process once it has been re-parented (``os.getppid() != parent_pid``).
    """
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watchdog below still runs
            pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_seconds)
        os._exit(1)

    threading.Thread(target=watch, name="navrl-parent-watch", daemon=True).start()


#: file descriptors a forked worker closes at start (the trainer's run-directory locks: a worker must not keep a
#: run locked; closing the child's copy leaves the trainer's lock held)
CLOSE_IN_WORKERS: set[int] = set()


def worker_env(make_env: Callable, parent_pid: int, *args, **kwargs):
    """In a collector worker process: tie the worker's life to its trainer's (:func:`die_with_parent`), ignore
    SIGINT, close the descriptors of `CLOSE_IN_WORKERS`, then build its env with ``make_env(*args, **kwargs)``.

    SIGINT: Ctrl-C in a terminal reaches every process of the foreground group, the workers too.  The trainer
    answers it (it finishes its batch, saves a checkpoint and shuts the workers down:
    `navrl.experiment.training`); a worker that died of it first would be taken for a crash and restarted."""
    if os.getpid() != parent_pid:  # TorchRL may build an env in the trainer too (e.g. for specs): leave it alone
        die_with_parent(parent_pid)
        if threading.current_thread() is threading.main_thread():  # where a handler can be set
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        for fd in list(CLOSE_IN_WORKERS):
            try:
                os.close(fd)
            except OSError:
                pass
        CLOSE_IN_WORKERS.clear()
    return make_env(*args, **kwargs)


def _dead_workers(collector) -> list[str]:
    """``worker i (exit code c)`` for every process of ``collector`` that is no longer alive."""
    out = []
    for i, proc in enumerate(getattr(collector, "procs", [])):
        try:
            alive = proc.is_alive()
        except ValueError:  # a closed Process object: TorchRL closes the processes it terminates
            continue
        if not alive:
            out.append(f"worker {i} (exit code {proc.exitcode})")
    return out


def _is_worker_failure(err: BaseException) -> bool:
    """TorchRL's report of a dead worker process (``_check_for_faulty_process``)."""
    return isinstance(err, RuntimeError) and "process failed" in str(err)


def _which_worker(err: BaseException) -> str:
    """``worker i (exit code c)`` out of TorchRL's report (the whole report if it does not say)."""
    found = re.search(r"worker \d+ \(exit code -?\d+\)", str(err))
    return found.group(0) if found else str(err)


def iterate_generations(group, on_batch: Callable[[TensorDictBase, int], TensorDictBase],
                        recover: Callable[[BaseException, int], bool]) -> Iterator[TensorDictBase]:
    """The loop both collector groups (local and Ray) run: the batches of ``group._collector``, each passed
    through ``on_batch(data, generation)``, across rebuilds of the collector.

    A rebuild happens while a batch is out (``group.update_policy_weights_()`` finds a dead worker and bumps
    ``group.generation``) or when iterating raises; ``recover(err, generation)`` returns True when it rebuilt the
    collector (or found it rebuilt already) and iteration goes on with the new one, False to raise ``err``.
    """
    while True:
        collector, generation = group._collector, group.generation
        try:
            for data in collector:
                yield on_batch(data, generation)
                if group.generation != generation:  # rebuilt while the batch was out
                    break
            else:
                return
        except Exception as err:
            if not recover(err, generation):
                raise


class LocalCollectorGroup:
    """A TorchRL multi-process collector behind the loop's interface (``for data in group``,
    ``group.update_policy_weights_()``, ``group.shutdown()``), rebuilt when one of its workers dies.

    Args:
        build: ``build(generation)`` returns a new TorchRL multi-process collector whose workers' env factories go
            through :func:`worker_env` (generation 0 is the first; later ones are rebuilds, seeded apart).
        max_restarts: rebuilds allowed; ``0`` stops the run at the first death.
        name: the run's name, for the messages.
    """

    def __init__(self, build: Callable[[int], object], *, max_restarts: int = 3, name: str = "navrl"):
        self.build, self.max_restarts, self.name = build, int(max_restarts), name
        self.restarts = 0
        self.generation = 0
        self.failures: list[str] = []  # which worker died and how, for each death, in order
        self._collector = build(0)

    def __iter__(self) -> Iterator[TensorDictBase]:
        return iterate_generations(self, self._tag, self._recover)

    def _tag(self, data: TensorDictBase, generation: int) -> TensorDictBase:
        """A rebuilt collector's trajectory ids moved past every earlier generation's."""
        ids = data.get(("collector", "traj_ids"), None) if generation else None
        if ids is None:
            return data
        data = data.copy()
        data.set(("collector", "traj_ids"), ids.to(torch.int64) + (generation << 32))
        return data

    def _recover(self, err: BaseException, generation: int) -> bool:
        if not (_is_worker_failure(err) and self.generation == generation):
            return False
        self._on_worker_death(_which_worker(err))
        return True

    def update_policy_weights_(self) -> None:
        """The trainer's current weights to every worker (a dead worker is found first: it would never answer)."""
        dead = _dead_workers(self._collector)
        if dead:
            self._on_worker_death(", ".join(dead))
            return
        try:
            self._collector.update_policy_weights_()
        except (RuntimeError, TimeoutError, BrokenPipeError, EOFError) as err:
            dead = _dead_workers(self._collector)
            if not dead:
                raise
            self._on_worker_death(f"{', '.join(dead)}: {err}")

    def shutdown(self) -> None:
        if self._collector is not None:
            try:
                self._collector.shutdown(raise_on_error=False)
            except TypeError:  # a collector whose shutdown takes no options
                self._collector.shutdown()
            self._collector = None

    def _on_worker_death(self, what: str) -> None:
        self.failures.append(what)
        if self.restarts >= self.max_restarts:
            self.shutdown()
            raise CollectorWorkerError(f"collector {what} died; no restart left ({self.restarts} of --max-restarts "
                                       f"{self.max_restarts} used)")
        log.warning("%s: collector %s died; restarting the collector (restart %d of %d)", self.name, what,
                    self.restarts + 1, self.max_restarts)
        self.shutdown()
        self.restarts += 1
        self.generation += 1
        self._collector = self.build(self.generation)
