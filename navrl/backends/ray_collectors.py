"""One run's collectors as TorchRL Ray workers (``--backend ray``): :class:`RayCollectorGroup`, built by
:func:`navrl.experiment.factories.make_collector`.

The collectors are TorchRL's own Ray workers (``Collector(backend="ray")``, i.e.
:class:`~torchrl.collectors.distributed.RayCollector`) and policy weights travel through TorchRL's
:class:`~torchrl.weight_update.RayWeightSyncScheme`; the learner, the ReF-ER memory and the loss stay in the
driver.  The group adds what this recipe needs on top: trajectory ids that are unique across workers, weight pushes
that do not stall an asynchronous collection, and restarts of the workers when one dies.

Ray is imported only inside methods (and `navrl.experiment.factories` imports this module only for
``backend="ray"``), so the core install never needs it.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import timedelta
from functools import partial
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector

from .local_collectors import RESTART_SEED_STRIDE, CollectorWorkerError, iterate_generations
from .ray_runtime import RayRuntime

__all__ = ["CPUS_PER_WORKER", "DEFAULT_CONNECT_TIMEOUT", "CollectorWorkerError", "RayCollectorGroup",
           "RayWorkerCollector", "WorkerTag", "weight_sync_deadline"]

log = logging.getLogger(__name__)

CPUS_PER_WORKER = 1  # one env batch and one policy copy per collector actor: single-threaded work
#: default of `--ray-connect-timeout`: seconds for every worker to join the weight sync (see `weight_sync_deadline`)
DEFAULT_CONNECT_TIMEOUT = 300.0
#: seconds each worker sleeps before it joins the weight sync: 0, except to rehearse a slow worker (the tests)
JOIN_DELAY = 0.0


@contextmanager
def weight_sync_deadline(seconds: float) -> Iterator[None]:
    """Give TorchRL's Ray weight sync `seconds` instead of its fixed 60 s to connect, in this process.

    Why: `RayWeightSyncScheme` builds a gloo process group whose rendezvous (a TCP store) waits
    ``torchrl.weight_update._ray._DIST_TIMEOUT`` = 60 s for every rank. Each worker joins only after its actor
    has started and it has read the rendezvous from a second, freshly started Ray actor; on a busy 2-core machine
    that start alone was measured at 135 s, on a cluster a worker scheduled late is ordinary, and the run died
    with ``DistStoreError: wait timeout after 60000ms``. TorchRL exposes no setting for it, so this replaces the
    module's value for the block (the driver here; each worker in `RayWorkerCollector`). A TorchRL without that
    value leaves the deadline as it is, with a warning.
    """
    import torchrl.weight_update._ray as ray_scheme

    old = getattr(ray_scheme, "_DIST_TIMEOUT", None)
    if old is None:
        log.warning("torchrl.weight_update._ray has no _DIST_TIMEOUT: --ray-connect-timeout is not applied")
        yield
        return
    ray_scheme._DIST_TIMEOUT = timedelta(seconds=seconds)
    try:
        yield
    finally:
        ray_scheme._DIST_TIMEOUT = old
ENDLESS = 2**62  # RayCollector (TorchRL 0.15) treats total_frames=-1 as "zero frames", not as endless


@dataclasses.dataclass(frozen=True)
class WorkerTag:
    """Post-processing run inside each Ray worker: tag the batch with its worker and make trajectory ids global.

    Why: every Ray worker holds its own TorchRL ``Collector``, whose trajectory counter starts at 0, so two workers
    (or a worker and its restarted successor) hand out the same ``("collector", "traj_ids")``.  The ReF-ER
    :class:`~navrl.vracer.replay.EpisodeWriter` assembles episodes by that id and would splice steps of different
    episodes together.  Local multi-process collectors share one counter and do not need this.  The worker-local
    id (an int32 counter) stays in the low 32 bits; the slot ``generation * num_workers + worker`` goes above.
    ``("collector", "worker")`` tells the driver which worker a batch came from.
    """

    worker: int
    num_workers: int
    generation: int = 0

    def __call__(self, data: TensorDictBase) -> TensorDictBase:
        slot = self.generation * self.num_workers + self.worker
        ids = data.get(("collector", "traj_ids")).to(torch.int64)
        data.set(("collector", "traj_ids"), ids + (slot << 32))
        data.set(("collector", "worker"), torch.full(data.shape, self.worker, dtype=torch.int64))
        return data


class RayWorkerCollector(Collector):
    """TorchRL's single-process ``Collector``, as run inside each Ray actor; only its ``repr`` differs.

    Why: Ray prefixes every line an actor prints with the actor's ``repr``, and ``Collector``'s is the whole
    env-and-policy tree (about 30 lines per log line).
    """

    def __init__(self, *args, weight_sync_timeout: float | None = None, join_delay: float = 0.0, **kwargs) -> None:
        if weight_sync_timeout is not None:  # this actor's own waits in the rendezvous (see weight_sync_deadline)
            import torchrl.weight_update._ray as ray_scheme

            if hasattr(ray_scheme, "_DIST_TIMEOUT"):
                ray_scheme._DIST_TIMEOUT = timedelta(seconds=weight_sync_timeout)
        if join_delay > 0:  # rehearsing a worker that reaches the rendezvous late (JOIN_DELAY)
            _delay_joining(float(join_delay))
        super().__init__(*args, **kwargs)

    def __repr__(self) -> str:
        # the WorkerTag post-processing knows the worker (TorchRL's Ray collector leaves `worker_idx` unset)
        tag = getattr(self, "postproc", None)
        if isinstance(tag, WorkerTag):
            return f"RayWorkerCollector(worker={tag.worker}, generation={tag.generation})"
        return "RayWorkerCollector()"


class RayCollectorGroup:
    """``num_workers`` TorchRL Ray collector workers behind the interface the training loop uses.

    The loop is the local one: ``for data in group: ...; group.update_policy_weights_()``; ``group.shutdown()``.
    Collection, transport and weight sync are TorchRL's (``Collector(backend="ray")`` with a
    :class:`~torchrl.weight_update.RayWeightSyncScheme`); this class adds:

    * :class:`WorkerTag` in each worker, so trajectory ids are unique across workers and restarts;
    * weight pushes that match the collection mode: with ``sync=False`` only the worker whose batch was just
      consumed is updated (it is idle until the loop asks for the next batch; the others are mid-batch, and a push
      to them would block the learner until their batch ends -- they get theirs when their batch arrives); with
      ``sync=True`` all workers are idle after a batch and all are updated;
    * fault handling: a worker that dies (process killed, node lost, out of memory) is reported with Ray's error,
      the whole group is rebuilt with fresh env seeds and the driver's current weights, and iteration goes on, at
      most ``max_restarts`` times; then, or at once for errors a restart would repeat (an exception raised in
      worker code, a worker that failed while being built), :class:`CollectorWorkerError` is raised.  The group is
      rebuilt rather than the one worker because the weight-sync process group has a fixed membership.
      Episodes in flight in the killed workers are lost (their steps already yielded stay in the writer's staging
      area, unfinished).

    Args:
        env_factory: ``env_factory(seed=...)`` builds one worker's batched env (picklable: it runs in the actor).
        policy: the driver's policy module; a copy goes to each actor and its weights are pushed from here.
        num_workers: collector actors, ``CPUS_PER_WORKER`` Ray CPUs each.
        frames_per_batch: transitions per yielded batch (all workers together when ``sync``, as in
            ``MultiSyncCollector``; one worker's batch otherwise, as in ``MultiAsyncCollector``).
        seed: worker ``w`` of generation ``g`` seeds its env with ``seed + 1000 (w + 1) + RESTART_SEED_STRIDE g``
            (generation 0 matches the local multi-process collectors).
        address: Ray cluster address (``"auto"``, ``"host:6379"``); ``None`` starts a local instance that
            :meth:`shutdown` stops.  A process that already initialised Ray keeps its instance.
        max_restarts: group rebuilds allowed after worker deaths; ``0`` stops the run at the first death.
        connect_timeout: seconds the driver and the workers wait for every worker to join the weight sync, at the
            start and after each restart (``--ray-connect-timeout``; TorchRL's own is 60 s). A worker that does
            not join in time stops the run with :class:`CollectorWorkerError` naming it and the wait.
        name: prefix of the actors' names (``<name>/g<generation>/w<worker>``, see ``ray list actors``).
        say: where the group says what it waits for while its workers start and join the weight sync, and when
            they have (default: a line on stderr; the wait can take minutes with nothing else on the terminal).
    """

    def __init__(
        self,
        env_factory: Callable[..., Any],
        policy: torch.nn.Module,
        *,
        num_workers: int,
        frames_per_batch: int,
        seed: int = 0,
        sync: bool = False,
        address: str | None = None,
        max_restarts: int = 3,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
        name: str = "navrl",
        say: Callable[[str], None] | None = None,
    ) -> None:
        if not connect_timeout > 0:
            raise ValueError(f"--ray-connect-timeout must be a positive number of seconds, got {connect_timeout}")
        if num_workers < 1:
            raise ValueError("the Ray backend needs at least one collector worker (--workers >= 1)")
        if sync and frames_per_batch % num_workers:
            raise ValueError(f"a synchronous Ray collector splits --frames-per-batch {frames_per_batch} evenly over "
                             f"{num_workers} workers: make it a multiple of --workers")
        self.env_factory, self.policy = env_factory, policy
        self.num_workers, self.frames_per_batch, self.seed, self.sync = num_workers, frames_per_batch, seed, sync
        self.max_restarts, self.name, self.connect_timeout = max_restarts, name, float(connect_timeout)
        self.say = say or _say
        self.restarts = 0
        self.failures: list[str] = []  # Ray's error for each worker death, in order
        self.generation = 0
        self._last_workers: list[int] | None = None
        self._collector = None
        self._actor_ids: list[str] = []
        self._runtime = RayRuntime(address, num_cpus=num_workers * CPUS_PER_WORKER).start()
        try:
            self._check_resources()
            self._collector = self._build()
        except BaseException:
            self.shutdown()
            raise

    # -- construction ----------------------------------------------------------------------------------------
    def _check_resources(self) -> None:
        """Fail fast where Ray would otherwise wait forever for CPUs to place the actors on."""
        import ray

        need, have = self.num_workers * CPUS_PER_WORKER, ray.cluster_resources().get("CPU", 0)
        if have < need:
            raise ValueError(f"--workers {self.num_workers} needs {need} Ray CPUs for its collector actors but the "
                             f"cluster has {have:g}: lower --workers or join more nodes (ray start --address=...)")

    def worker_seed(self, worker: int, generation: int) -> int:
        return self.seed + 1000 * (worker + 1) + RESTART_SEED_STRIDE * generation

    def actor_name(self, worker: int, generation: int | None = None) -> str:
        return f"{self.name}/g{self.generation if generation is None else generation}/w{worker}"

    def _build(self):

        g, n = self.generation, self.num_workers
        started = time.monotonic()
        # minutes may pass here with nothing else on the terminal (Ray's own last line is "Started a local Ray
        # instance"): say what the run waits for, and for how long at most
        workers = f"{n} collector worker{'s' if n > 1 else ''} ({self.actor_name(0).rsplit('/', 1)[0]}/w*)"
        self.say(f"Ray: starting {workers}{f' (restart {self.restarts})' if g else ''} and waiting for them to join "
                 "the weight sync (each starts its process, imports torch, builds its env): at most "
                 f"{self.connect_timeout:g} s (--ray-connect-timeout)")
        try:
            with weight_sync_deadline(self.connect_timeout):
                collector = self._connect(g, n)
        except Exception as err:  # DistStoreError, gloo timeouts, or either raised in a worker (a RayTaskError)
            if not _is_rendezvous_timeout(err):
                raise
            raise CollectorWorkerError(
                f"Ray collector {self._rank_name(err)} did not join the weight sync within {self.connect_timeout:g} s "
                f"(--ray-connect-timeout; waited {time.monotonic() - started:.0f} s in all for the workers to start, "
                f"build their envs and reach the rendezvous): on a busy machine or a slow cluster raise "
                f"--ray-connect-timeout") from err
        self.say(f"Ray: {workers} joined in {time.monotonic() - started:.0f} s")
        self._last_workers = None
        # the actors' ids, kept here: TorchRL's collector may already have dropped its handles when an error is
        # reported, and the report must still name the worker
        self._actor_ids = [handle._actor_id.hex() for handle in collector.remote_collectors]
        return collector

    def _rank_name(self, err: BaseException) -> str:
        """The worker a rendezvous timeout names (its key ends in the missing rank, worker = rank − 1)."""
        match = re.search(r"keys: \S*/(\d+)\b", str(err))
        if match and 1 <= int(match.group(1)) <= self.num_workers:
            w = int(match.group(1)) - 1
            return f"worker {w} ({self.actor_name(w)})"
        return f"workers ({self.actor_name(0).rsplit('/', 1)[0]}/w*)"

    def _connect(self, g: int, n: int):
        """TorchRL's Ray collector for generation `g`: the actors, their weight sync joined, the weights pushed."""
        from torchrl.weight_update import RayWeightSyncScheme

        collector = Collector(
            [partial(self.env_factory, seed=self.worker_seed(w, g)) for w in range(n)],
            self.policy,
            backend="ray",
            sync=self.sync,
            frames_per_batch=self.frames_per_batch,
            total_frames=ENDLESS,
            device="cpu",  # the actors need no GPU; the weight sync (gloo) moves tensors to the CPU anyway
            backend_options={
                "collector_class": RayWorkerCollector,
                "collector_kwargs": [{"postproc": WorkerTag(w, n, g), "auto_register_policy_transforms": False,
                                      "weight_sync_timeout": self.connect_timeout, "join_delay": JOIN_DELAY}
                                     for w in range(n)],
                # max_restarts=0: a Ray-restarted actor would come back outside the weight-sync group
                "remote_configs": [{"num_cpus": CPUS_PER_WORKER, "name": self.actor_name(w, g), "max_restarts": 0}
                                   for w in range(n)],
                "weight_sync_schemes": {"policy": RayWeightSyncScheme()},
            },
        )
        try:
            # joins the weight-sync process group and pushes the current weights while every worker is idle
            collector.update_policy_weights_()
        except BaseException:
            collector.shutdown()
            raise
        return collector

    # -- the loop's interface --------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[TensorDictBase]:
        return iterate_generations(self, self._note_worker, self._recover)

    def _note_worker(self, data: TensorDictBase, generation: int) -> TensorDictBase:
        self._last_workers = None if self.sync else [int(data.get(("collector", "worker")).view(-1)[0])]
        return data

    def _recover(self, err: BaseException, generation: int) -> bool:
        from ray.exceptions import RayActorError, RayTaskError

        if isinstance(err, RayActorError):
            if self.generation == generation:
                self._on_worker_death(err)
            return True
        if isinstance(err, RayTaskError):
            self._fail(err, "raised an exception (a restart would raise it again)")
        return False

    def update_policy_weights_(self) -> None:
        """Push the driver's current policy weights (see the class docstring for which workers get them)."""
        from ray.exceptions import RayActorError, RayTaskError

        try:
            self._collector.update_policy_weights_(worker_ids=self._last_workers)
        except RayActorError as err:
            self._on_worker_death(err)
        except RayTaskError as err:
            self._fail(err, "raised an exception while receiving weights")
        except RuntimeError:  # a gloo send to a peer that just died ("Connection closed by peer")
            death = self._find_dead_worker()
            if death is None:
                raise
            self._on_worker_death(death)

    def shutdown(self) -> None:
        """Kill the collector actors; stop Ray if this group started it."""
        try:
            if self._collector is not None:
                self._collector.shutdown()
                self._collector = None
        finally:
            self._runtime.stop()

    @property
    def remote_collectors(self) -> list:
        """The current generation's actor handles (TorchRL's ``RayCollector.remote_collectors``)."""
        return self._collector.remote_collectors

    def worker_policies(self) -> list[torch.nn.Module]:
        """Each worker's behaviour policy as the worker holds it now (a copy fetched through Ray; for checks)."""
        return self._collector.get_distant_attr("policy")

    # -- faults ----------------------------------------------------------------------------------------------
    def _worker_of(self, err: BaseException) -> str:
        actor_id = getattr(err, "actor_id", None)
        for w, known in enumerate(self._actor_ids):
            if actor_id is not None and known == actor_id:
                return f"worker {w} ({self.actor_name(w)})"
        return "a worker"

    def _find_dead_worker(self, timeout: float = 10.0) -> BaseException | None:
        """Ray's error for a dead worker of the current group (None if all answer): its death cause, for the report.

        Asks each actor for TorchRL's progress stats, which run in their own concurrency group and so answer even
        while the actor is busy collecting."""
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError

        for handle in self._collector.remote_collectors:
            try:
                ray.get(handle.stats.options(concurrency_group="_torchrl_stats").remote(), timeout=timeout)
            except RayActorError as err:
                return err
            except GetTimeoutError:
                continue
        return None

    def _fail(self, err: BaseException, what: str) -> None:
        raise CollectorWorkerError(f"Ray collector {self._worker_of(err)} {what}: {err}") from err

    def _on_worker_death(self, err: BaseException) -> None:
        who = self._worker_of(err)
        self.failures.append(f"{who}: {err}")
        if getattr(err, "actor_init_failed", False):
            self._fail(err, "failed while being built (a restart would fail again)")
        if self.restarts >= self.max_restarts:
            self._fail(err, f"died after {self.restarts} restart(s) of {self.max_restarts} allowed")
        log.warning("Ray collector %s died: %s\nrestarting the %d collector workers (restart %d of %d)",
                    who, err, self.num_workers, self.restarts + 1, self.max_restarts)
        self._collector.shutdown()
        self._collector = None
        self.restarts += 1
        self.generation += 1
        self._collector = self._build()


def _say(message: str) -> None:
    """A line on stderr, at once (a progress bar may follow on the same stream)."""
    print(message, file=sys.stderr, flush=True)


def _is_rendezvous_timeout(err: BaseException) -> bool:
    """A weight-sync rendezvous that ran out of time (the store's or gloo's wait), not another runtime error."""
    text = str(err)
    return "DistStoreError" in type(err).__name__ or "wait timeout" in text or "timed out" in text.lower()


def _delay_joining(seconds: float) -> None:
    """In this worker's process, sleep `seconds` before joining the weight-sync rendezvous (`JOIN_DELAY`).

    TorchRL joins from more than one place (an explicit connect call from the driver, or the worker's first
    weight receive), so the delay wraps the one step all of them take: the transport's receiver set-up."""
    from torchrl.weight_update._ray import RayTransport

    join = RayTransport.setup_connection_and_weights_on_receiver
    if getattr(join, "_navrl_delayed", False):
        return

    def delayed(self, *args, **kwargs):
        if not self._dist_initialized:
            time.sleep(seconds)
        return join(self, *args, **kwargs)

    delayed._navrl_delayed = True
    RayTransport.setup_connection_and_weights_on_receiver = delayed
