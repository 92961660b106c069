"""One memory per run, one set of tensors for all runs: ReF-ER storages as regions of shared ``[K, ...]`` tensors.

Why: a gradient step touches every run's memory twice (gather the minibatch and its Retrace targets; store the
new ``rho``/``V`` and refresh the coefficients before the sampled steps).  As a Python loop over ``K`` memories
those ~25 small ops per run cost about as much as the stacked network step itself.  Here each run keeps an
ordinary :class:`~navrl.vracer.episode_storage.EpisodeStorage` (its own ring, FIFO eviction, episode bookkeeping, reward
scale, ``c_max``, far count, full recomputes: all unchanged code), but the tensors behind it are slice ``k`` of
arena tensors, so the two per-step kernels below run once over all runs, reusing the storage's Retrace kernels
(:func:`~navrl.vracer.retrace.query_blocked`, :func:`~navrl.vracer.retrace.refresh_blocks_`) with per-run row offsets.
Element by element they compute what ``EpisodeStorage``'s own kernels compute.
"""

from __future__ import annotations

import torch
from torch import Tensor

from navrl.vracer.episode_storage import _FIRST, _RHO, _TRUNCATED, EpisodeStorage
from navrl.vracer.retrace import query_blocked, refresh_blocks_

__all__ = ["ArenaEpisodeStorage", "MemoryArena", "arena_gather", "arena_replay_update"]

#: the EpisodeStorage tensors that live in the arena (all its per-slot and per-episode tensors)
_ARENA_TENSORS = EpisodeStorage._TENSORS


class MemoryArena:
    """Arena tensors ``[runs, ...]``, allocated on the first request for each name; run ``k`` owns slice ``k``."""

    def __init__(self, runs: int):
        self.runs = int(runs)
        self.tensors: dict[str, Tensor] = {}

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


class ArenaEpisodeStorage(EpisodeStorage):
    """An :class:`EpisodeStorage` whose tensors are run ``run``'s region of ``arena`` (same behaviour otherwise)."""

    def __init__(self, capacity: int, *, arena: MemoryArena, run: int, **kwargs):
        super().__init__(capacity, **kwargs)
        self.arena, self.run = arena, int(run)
        self._reward_scale_t = arena.region(self.run, "reward_scale", self._reward_scale_t)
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
        """Account for far-policy flags changed by :func:`arena_replay_update` (what ``write_replay`` does)."""
        self._far_count += int(delta)


def arena_gather(
    rows: Tensor, table: Tensor, slots: Tensor, row_base: Tensor, table_base: Tensor, offsets: Tensor,
    follow: Tensor, identity: int,
) -> tuple[Tensor, Tensor]:
    """Minibatch rows and current Retrace targets of every run at once.

    ``rows``/``table``: the flat arena ``_rows`` ``[K * size, W]`` and ``table`` ``[K * T, 2]``; ``slots``:
    run-local ring slots; ``row_base``/``table_base``: ``run * size`` and ``run * T`` of each slot's run.
    """
    return rows.index_select(0, slots + row_base), query_blocked(table, slots, offsets, follow, identity, table_base)


def arena_replay_update(
    replay: Tensor, rows: Tensor, row_flags: Tensor, table: Tensor, slots: Tensor, row_base: Tensor,
    table_base: Tensor, rho: Tensor, value: Tensor, target: Tensor, c_max: Tensor, reward_scale: Tensor,
    gamma: float, offsets: Tensor, reward_col: int, sink: int, layout: tuple[int, int, int], size: int,
    runs: int,
) -> tuple[Tensor, Tensor]:
    """``EpisodeStorage``'s post-step kernel for the distinct sampled slots of ``runs`` runs (``n = runs * B``
    slots, run-major): store ``rho``/``V``/target, rewrite the Retrace coefficients of the preceding steps and
    refresh their block summaries.

    ``c_max`` ``[n, 2]`` (``c_max``, ``1 / c_max``) and ``reward_scale`` ``[n]`` are each slot's run's values.
    Returns the change of each run's far-policy count ``[runs]`` and the mask of slots that end a truncated
    episode.
    """
    flat = slots + row_base
    old_rho = replay[flat, _RHO]
    far_new = (rho > c_max[:, 0]) | (rho < c_max[:, 1])
    far_old = (old_rho > c_max[:, 0]) | (old_rho < c_max[:, 1])
    far_delta = far_new.view(runs, -1).sum(-1) - far_old.view(runs, -1).sum(-1)
    replay.index_put_((flat,), torch.stack([rho, value, target], -1))
    flags = row_flags[flat]
    previous = torch.remainder(slots - 1, size)
    rho_bar = rho.clamp(max=1.0)
    a = torch.addcmul(rows[previous + row_base, reward_col] * reward_scale, 1.0 - rho_bar, value, value=gamma)
    b = gamma * rho_bar
    local = torch.where((flags & _FIRST) != 0, sink, previous)
    table.index_put_((local + table_base,), torch.stack([a, b], -1))
    refresh_blocks_(table, torch.div(local, offsets.shape[0], rounding_mode="floor"), offsets, layout, table_base)
    return far_delta, (flags & _TRUNCATED) != 0
