"""The stacked V-RACER gradient step: K runs' minibatches, one network evaluation, one Adam call, one memory update.

Per step, what is per run and what is shared:

* per run (a short Python loop, because each run has its own generator and schedule): drawing the B distinct
  slots with the run's memory sampler (the very ``DistinctUniformSampler`` call of a single run), reading its
  ``beta``/``c_max``, and finishing its memory update (``ReFERReplayBuffer.finish_replay_update``: ``V(s_T)`` of
  sampled truncated ends, ``beta``/``c_max``/far fraction, periodic full passes);
* batched over runs: the minibatch gather and Retrace targets (arena kernels), the forward of every run's network
  and the V-RACER surrogate (``vmap``, :func:`~navrl.vracer.refer.vracer_terms` broadcasting over ``[A, B]``), backward,
  Adam (:class:`StackedAdam`), and the store of ``rho``/``V`` with the coefficient refresh.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from navrl.vracer.refer import annealed, vracer_terms
from navrl.vracer.replay import ReFERReplayBuffer, complete_distinct, sample_distinct

from .arena import ArenaEpisodeStorage, MemoryArena, arena_gather, arena_replay_update
from .stacked_adam import StackedAdam
from .stacked_net import StackedActorCritic

__all__ = ["StackedVRACER", "stacked_vracer_core"]

#: per-run outputs of the core, in order (the first three are the losses; the names match VRACERLoss's keys)
CORE_KEYS = ("loss_policy", "loss_value", "loss_kl", "rho", "state_value", "importance_weight", "far_fraction",
             "kl", "value_error", "policy_scale")


def stacked_vracer_core(
    batched_net, params: dict[str, Tensor], buffers: dict[str, Tensor], observation: Tensor, action: Tensor,
    behavior_loc: Tensor, behavior_scale: Tensor, retrace_target: Tensor, beta: Tensor, c_max: Tensor,
    kl_direction: str,
) -> tuple[Tensor, ...]:
    """``navrl.vracer.loss._vracer_core`` for ``A`` runs at once: inputs ``[A, B, ...]``, ``beta``/``c_max`` ``[A, 1]``;
    per-run batch means ``[A]`` (plus ``rho`` and ``V`` per sample ``[A, B]``).  One function for ``torch.compile``."""
    loc, scale, value = batched_net(params, buffers, observation)
    value = value.squeeze(-1)
    t = vracer_terms(value, loc, scale, action, behavior_loc, behavior_scale, retrace_target, beta, c_max,
                     kl_direction)
    return (
        t["policy"].mean(-1),
        t["value"].mean(-1),
        t["kl"].mean(-1),
        t["importance_weight"],
        value.detach(),
        t["importance_weight"].mean(-1),
        1.0 - t["near"].mean(-1),
        t["divergence"].mean(-1),
        t["error"].square().mean(-1),
        scale.detach().flatten(1).mean(-1),
    )


class StackedVRACER:
    """V-RACER + ReF-ER gradient steps of ``K`` runs sharing one stacked network, optimiser and memory arena.

    Args:
        stack: the runs' networks.
        buffers: run ``k``'s :class:`ReFERReplayBuffer`, built on an :class:`ArenaEpisodeStorage` of ``arena``
            with ``value_network``/``obs_normalizer`` views of ``stack`` (see ``navrl.experiment.stacked_runs``).
        arena: the shared memory arena.
        batch_size: B, distinct steps per run and step.
        lr, lr_anneal: base learning rate and ``A`` of ``lr / (1 + A k)`` (k: each run's gradient-step count).
        kl_direction: as :class:`~navrl.vracer.loss.VRACERLoss`.
        compile: ``torch.compile`` the network + surrogate core and the two memory kernels.
    """

    def __init__(self, stack: StackedActorCritic, buffers: Sequence[ReFERReplayBuffer], arena: MemoryArena, *,
                 batch_size: int, lr: float, lr_anneal: float, kl_direction: str = "behavior_current",
                 compile: bool = False):
        if len(buffers) != stack.runs:
            raise ValueError(f"{len(buffers)} memories for {stack.runs} stacked networks")
        for k, buf in enumerate(buffers):
            if not isinstance(buf.storage, ArenaEpisodeStorage) or buf.storage.arena is not arena \
                    or buf.storage.run != k:
                raise ValueError(f"memory {k} does not live in region {k} of the arena")
        if kl_direction not in ("behavior_current", "current_behavior"):
            raise ValueError(f"unknown kl_direction {kl_direction!r}")
        self.stack, self.buffers, self.arena = stack, list(buffers), arena
        self.optimizer = StackedAdam(stack.parameters(), lr=lr)
        self.base_lr, self.lr_anneal = float(lr), float(lr_anneal)
        self.kl_direction = kl_direction
        self.batch_size = int(batch_size)
        self._eager = (stacked_vracer_core, arena_gather, arena_replay_update)
        # compiled kernels: the first compiled call is an all-runs step (so its static kernel serves the common
        # case); a later step with fewer runs triggers one more compile, dynamic in the number of runs
        self._compiled = (
            torch.compile(stacked_vracer_core),
            torch.compile(arena_gather, options={"assert_indirect_indexing": False}),  # sampled slots: in range
            torch.compile(arena_replay_update),
        ) if compile else self._eager
        self._compiled_ready = not compile
        self._run_index: dict[tuple[int, ...], tuple[Tensor | None, Tensor, Tensor, Tensor]] = {}

    # -- helpers --------------------------------------------------------------------------------------------
    def _index(self, runs: tuple[int, ...]) -> tuple[Tensor | None, Tensor, Tensor, Tensor]:
        """(runs tensor or None for all, per-slot run id, run * size, run * table rows), cached per run set."""
        cached = self._run_index.get(runs)
        if cached is None:
            storage = self.buffers[0].storage
            per_slot = torch.tensor(runs).repeat_interleave(self.batch_size)
            table_rows = storage.recurrence.table.shape[0]
            selected = None if runs == tuple(range(self.stack.runs)) else torch.tensor(runs)
            cached = (selected, per_slot, per_slot * storage.size, per_slot * table_rows)
            self._run_index[runs] = cached
        return cached

    def _sample(self, buffers: list[ReFERReplayBuffer]) -> Tensor:
        """Every run's B distinct ring slots, run-major ``[A * B]``: exactly what each run's
        ``DistinctUniformSampler`` draws (``sample_distinct`` from the run's generator, then ``live_slots``), with
        the sort and the ring offset done once for all runs; only runs whose first draw repeats a slot finish
        theirs alone (``complete_distinct``, the same redraws from the same generator)."""
        B = self.batch_size
        lengths = []
        draws = []
        for buf in buffers:
            buf.start_training()
            n = len(buf.storage)
            if n < B:
                sample_distinct(n, B)  # raises the single run's error
            lengths.append(n)
            draws.append(torch.randint(n, (B,), generator=buf.sampler.generator))
        draws = torch.stack(draws)
        ordered = draws.sort(-1).values
        for i in (ordered[:, 1:] == ordered[:, :-1]).any(-1).nonzero().flatten().tolist():
            ordered[i] = complete_distinct(draws[i], lengths[i], buffers[i].sampler.generator)
        heads = torch.tensor([buf.storage.head for buf in buffers]).unsqueeze(-1)
        return torch.remainder(ordered + heads, buffers[0].storage.size).flatten()

    # -- the step -------------------------------------------------------------------------------------------
    def step(self, runs: Sequence[int]) -> dict[str, Tensor]:
        """One gradient step of each run in ``runs`` (sorted, distinct); returns per-run diagnostics ``[A]``."""
        runs = tuple(int(k) for k in runs)
        buffers = [self.buffers[k] for k in runs]
        B, n = self.batch_size, len(runs)
        lrs = [annealed(self.base_lr, buf.gradient_steps, self.lr_anneal) for buf in buffers]
        slots = self._sample(buffers)
        if len(runs) == self.stack.runs:
            self._compiled_ready = True
        core, gather, replay_update = self._compiled if self._compiled_ready else self._eager
        selected, per_slot, row_base, table_base = self._index(runs)
        storage = buffers[0].storage
        rec = storage.recurrence
        rows, targets = gather(self.arena.flat("_rows"), self.arena.flat("table"), slots, row_base, table_base,
                               rec.offsets, rec.follow, rec.identity)
        cols = storage.columns
        take = lambda name: rows[:, cols[name][0] : cols[name][1]].reshape(n, B, -1)  # noqa: E731
        observation = take("observation")
        if len(storage.obs_shape) != 1:
            observation = observation.reshape(n, B, *storage.obs_shape)
        schedule = torch.tensor([[buf.schedule.beta, buf.schedule.c_max] for buf in buffers], dtype=torch.float32)
        beta, c_max = schedule[:, :1], schedule[:, 1:]
        params, net_buffers = self.stack.select(selected)
        out = core(self.stack._batched, params, net_buffers, observation, take("action"), take("loc"),
                         take("scale"), targets.view(n, B), beta, c_max, self.kl_direction)
        total = (out[0] + out[1] + out[2]).sum()
        self.optimizer.zero_grad()
        total.backward()
        self.optimizer.step(runs, lrs)
        with torch.no_grad():
            far_delta, truncated = replay_update(
                self.arena.flat("_replay"), self.arena.flat("_rows"), self.arena.flat("_row_flags"),
                self.arena.flat("table"), slots, row_base, table_base, out[3].detach().reshape(-1),
                out[4].reshape(-1), targets, self.arena.tensors["c_max"].index_select(0, per_slot),
                self.arena.tensors["reward_scale"].index_select(0, per_slot), storage.gamma, rec.offsets,
                storage._reward_col, rec.sink, rec.layout, storage.size, n,
            )
        ends = truncated.view(n, B)
        has_ends = ends.any(-1).tolist()
        slots_by_run = slots.view(n, B)
        for i, (buf, delta) in enumerate(zip(buffers, far_delta.tolist(), strict=True)):
            buf.storage.add_far_count(delta)
            buf.finish_replay_update(slots_by_run[i][ends[i]] if has_ends[i] else slots[:0])
        return {key: value.detach() for key, value in zip(CORE_KEYS, out, strict=True)}
