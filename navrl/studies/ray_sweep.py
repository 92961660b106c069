"""Sweeps on Ray: one :func:`navrl.experiment.single_run.train` per Ray task (:func:`run_on_ray`), for sweeps and
the reproduction study (``recipes/reproduce.py --backend ray``), each run writing its own directory.

Ray is imported only when a sweep runs, so the core install imports this module without it.  `single_run` is
imported at module level: it reaches the Ray collectors only lazily (`navrl.experiment.factories`), so there is no
cycle, and Ray's workers unpickle `_train_task` by importing this module.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
from collections.abc import Sequence
from pathlib import Path

import torch

from navrl.backends.ray_runtime import ray_runtime, require_ray
from navrl.experiment.config import VRACERConfig
from navrl.experiment.single_run import train

__all__ = ["SweepError", "run_on_ray"]

log = logging.getLogger(__name__)


class SweepError(RuntimeError):
    """Some runs of a sweep failed; ``summaries`` holds the finished runs' (``None`` for failed ones)."""

    def __init__(self, message: str, summaries: list[dict | None], failures: dict[str, str]):
        super().__init__(message)
        self.summaries, self.failures = summaries, failures


def _train_task(cfg: VRACERConfig) -> dict:
    """One sweep run inside a Ray worker: train, and say where its files are."""
    import ray

    torch.set_num_threads(cfg.threads)
    cfg = dataclasses.replace(cfg, progress=False)  # many bars interleaved through Ray's log forwarding: noise
    run_dir = Path(cfg.out_dir) / cfg.run_name
    if run_dir.exists() and any(run_dir.iterdir()):
        # only a retry of this very task gets here (run_on_ray refuses existing runs up front): Ray re-runs a task
        # whose worker or node died, and the retry continues from the run's last checkpoint
        cfg = dataclasses.replace(cfg, resume=True)
    summary = train(cfg)
    summary["ray"] = {"host": socket.gethostname(), "node_id": ray.get_runtime_context().get_node_id(),
                      "pid": os.getpid(), "run_dir": str(run_dir.resolve())}
    return summary


def run_on_ray(
    configs: Sequence[VRACERConfig],
    address: str | None = None,
    *,
    cpus_per_run: float | None = None,
    num_cpus: int | None = None,
    max_retries: int = 2,
) -> list[dict]:
    """Train every config, one :func:`~navrl.experiment.single_run.train` per Ray task; return their summaries in
    config order.

    Runs are independent (own seed, own ``<out_dir>/<name>``), so the sweep's wall time divides by the number of
    runs the cluster holds at once: ``total CPUs // cpus_per_run``.  Each summary gains ``"ray"``: the host, node
    and process that ran it and its run directory -- on a cluster ``out_dir`` must be on a filesystem every node
    sees (or the files stay on the node that ran them).

    Args:
        configs: one :class:`~navrl.experiment.config.VRACERConfig` per run, ``backend="local"`` (a run's
            collectors are its own processes on its node; nested Ray collectors would compete with the sweep for
            CPUs).
        address: Ray cluster address; ``None`` uses this process's Ray or starts a local instance for the sweep.
        cpus_per_run: Ray CPUs reserved per run; default ``1 + cfg.workers`` (the learner and its collectors).
        num_cpus: CPUs of a local instance started here (default: all of this machine's).
        max_retries: Ray re-runs a task whose worker process or node died this many times; a retry resumes the run
            from its last checkpoint.  Exceptions raised by ``train`` are not retried.

    Raises:
        ValueError: two configs write the same run directory, or a config asks for the Ray backend.
        FileExistsError: a run directory already holds a run and its config does not set ``resume``.
        SweepError: after every run ended, if some failed (the others' summaries are on the exception).
    """
    seen: dict[Path, int] = {}
    for i, cfg in enumerate(configs):
        run_dir = (Path(cfg.out_dir) / cfg.run_name).resolve()
        if run_dir in seen:
            raise ValueError(f"configs {seen[run_dir]} and {i} both write {run_dir}: give them distinct names")
        seen[run_dir] = i
        if cfg.backend != "local":
            raise ValueError(f"config {i} ({cfg.run_name}) asks for backend={cfg.backend!r}; sweep runs use the "
                             f"local backend inside their Ray task")
        if run_dir.exists() and any(run_dir.iterdir()) and not cfg.resume:
            raise FileExistsError(f"{run_dir} holds a run; set resume=True to continue it or give another name")
    ray = require_ray()
    with ray_runtime(address, num_cpus=num_cpus):
        task = ray.remote(_train_task)
        refs = [task.options(num_cpus=cpus_per_run if cpus_per_run is not None else 1 + cfg.workers,
                             max_retries=max_retries, name=f"train:{cfg.run_name}").remote(cfg)
                for cfg in configs]
        summaries: list[dict | None] = [None] * len(refs)
        failures: dict[str, str] = {}
        index = {ref: i for i, ref in enumerate(refs)}
        pending = list(refs)
        while pending:  # wait for every run, so one failure does not hide the others' results
            done, pending = ray.wait(pending, num_returns=1)
            i = index[done[0]]
            try:
                summaries[i] = ray.get(done[0])
            except Exception as err:  # noqa: BLE001 -- reported below, with the run it belongs to
                failures[configs[i].run_name] = f"{type(err).__name__}: {err}"
                log.error("sweep run %s failed: %s", configs[i].run_name, err)
    if failures:
        raise SweepError(f"{len(failures)} of {len(configs)} runs failed: " + "; ".join(
            f"{name}: {msg.splitlines()[0]}" for name, msg in failures.items()), summaries, failures)
    return summaries  # type: ignore[return-value]
