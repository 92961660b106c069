"""One memory per run, one set of tensors for all runs: ReF-ER storages as regions of shared ``[K, ...]`` tensors.

Why: a gradient step touches every run's memory twice (gather the minibatch and its Retrace targets; store the
new ``rho``/``V`` and refresh the coefficients before the sampled steps).  As a Python loop over ``K`` memories
those ~25 small ops per run cost about as much as the stacked network step itself.  Here each run keeps an
ordinary :class:`~navrl.vracer.episode_storage.EpisodeStorage` (its own ring, FIFO eviction, episode bookkeeping,
reward shift and scale, ``c_max``, far count, full recomputes: all unchanged code), but the tensors behind it are
slice ``k`` of arena tensors, so the storage's own two per-step kernels
(:func:`~navrl.vracer.episode_storage.gather_minibatch`, :func:`~navrl.vracer.episode_storage.update_replayed_slots`)
run once over all runs, with per-run row offsets.
"""

from __future__ import annotations

import torch
from torch import Tensor

from navrl.vracer.episode_storage import EpisodeStorage, gather_minibatch, update_replayed_slots

__all__ = ["ArenaEpisodeStorage", "MemoryArena"]

#: the EpisodeStorage tensors that live in the arena (all its per-slot and per-episode tensors)
_ARENA_TENSORS = EpisodeStorage._TENSORS


class MemoryArena:
    """Arena tensors ``[runs, ...]``, allocated on the first request for each name; run ``k`` owns slice ``k``.

    ``compile``: ``torch.compile`` the two kernels for calls with ``compiled=True`` (the caller makes its first
    compiled call an all-runs one, so that the static graph serves the common case).
    """

    def __init__(self, runs: int, compile: bool = False):
        self.runs = int(runs)
        self.tensors: dict[str, Tensor] = {}
        self._kernels = (gather_minibatch, update_replayed_slots)
        self._compiled = (
            torch.compile(gather_minibatch, options={"assert_indirect_indexing": False}),  # sampled slots: in range
            torch.compile(update_replayed_slots),
        ) if compile else self._kernels

    def region(self, run: int, name: str, like: Tensor) -> Tensor:
        """Slice ``run`` of arena tensor ``name`` (shaped and typed like ``like``), holding a copy of ``like``."""
        big = self.tensors.get(name)
        if big is None:
            big = self.tensors[name] = like.new_zeros((self.runs, *like.shape))
        elif big.shape[1:] != like.shape or big.dtype != like.dtype:
            raise ValueError(f"arena tensor {name} is {tuple(big.shape[1:])} {big.dtype}, run {run} needs "
                             f"{tuple(like.shape)} {like.dtype}: stacked runs need memories of one shape")
        view = big[run]
        view.copy_(like)
        return view

    def flat(self, name: str) -> Tensor:
        """Arena tensor ``name`` with the run dim merged into the next one (``[runs * n, ...]``, a view)."""
        return self.tensors[name].flatten(0, 1)

    # -- the two per-step kernels over every run's memory ---------------------------------------------------
    @staticmethod
    def bases(storage: EpisodeStorage, per_slot: Tensor) -> tuple[Tensor, Tensor]:
        """Where the memory of each slot's run (``per_slot``) starts in the flat arena rows and Retrace table."""
        return per_slot * storage.size, per_slot * storage.recurrence.table.shape[0]

    def gather(self, storage: EpisodeStorage, slots: Tensor, bases: tuple[Tensor, Tensor], compiled: bool = False
               ) -> tuple[Tensor, Tensor]:
        """Minibatch rows and current Retrace targets of ring ``slots`` (run-local) of the runs whose memories
        start at ``bases`` (:meth:`bases`).  ``storage``: any run's storage (they share the layout)."""
        gather = (self._compiled if compiled else self._kernels)[0]
        rec = storage.recurrence
        return gather(self.flat("_rows"), self.flat("table"), slots, rec.offsets, rec.follow, rec.identity, *bases)

    def update_replayed(self, storage: EpisodeStorage, slots: Tensor, per_slot: Tensor, bases: tuple[Tensor, Tensor],
                        runs: int, rho: Tensor, value: Tensor, target: Tensor, compiled: bool = False
                        ) -> tuple[Tensor, Tensor]:
        """Store ``rho``/``V``/target of the sampled ``slots`` of ``runs`` runs (run-major) and refresh the Retrace
        coefficients before them; returns each run's far-count change ``[runs]`` and the truncated-end mask."""
        update = (self._compiled if compiled else self._kernels)[1]
        rec = storage.recurrence
        return update(
            self.flat("_replay"), self.flat("_rows"), self.flat("_row_flags"), self.flat("table"), slots, rho, value,
            target, self.tensors["c_max"].index_select(0, per_slot),
            self.tensors["reward_affine"].index_select(0, per_slot), storage.gamma, rec.offsets, storage.reward_col,
            rec.sink, rec.layout, storage.size, runs, *bases,
        )


class ArenaEpisodeStorage(EpisodeStorage):
    """An :class:`EpisodeStorage` whose tensors are run ``run``'s region of ``arena`` (same behaviour otherwise)."""

    def __init__(self, capacity: int, *, arena: MemoryArena, run: int, **kwargs):
        super().__init__(capacity, **kwargs)
        self.arena, self.run = arena, int(run)
        self._reward_affine_t = arena.region(self.run, "reward_affine", self._reward_affine_t)
        self._c_max_t = arena.region(self.run, "c_max", self._c_max_t)
        self.recurrence.bind_(arena.region(self.run, "table", self.recurrence.table))

    def allocate(self, obs_shape, action_dim: int, dtype: torch.dtype = torch.float32) -> None:
        super().allocate(obs_shape, action_dim, dtype)
        for name in _ARENA_TENSORS:
            setattr(self, name, self.arena.region(self.run, name, getattr(self, name)))

    @property
    def head(self) -> int:
        """Ring slot of the oldest stored step (``live_slots`` adds it to sampled offsets)."""
        return self._head

    def add_far_count(self, delta: int) -> None:
        """Account for far-policy flags changed by :meth:`MemoryArena.update_replayed` (what ``write_replay``
        does)."""
        self._far_count += int(delta)
