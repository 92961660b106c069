"""Flat, preallocated storage of whole episodes for the ReF-ER memory (a TorchRL ``Storage``).

Layout (``size = N + max_episode_steps`` rounded up to the Retrace block size, all on one ring of step slots):

* ``_rows [size, W]``: what the behaviour policy saw and did, written once per step: observation, action,
  behaviour ``loc``/``scale`` (mu) and the reward ``r_{t+1}``.  One ``index_select`` gathers a minibatch.
* ``_replay [size, 3]``: the per-step fields refreshed on replay: importance weight ``rho``, value ``V``,
  Retrace target ``Q_ret`` (the target as last replayed or fully recomputed; :meth:`targets` is always current).
* ``_row_episode``/``_row_flags``: episode slot and first/last/truncated flags of each step.
* episode ring (``_ep_*``): start slot, length, truncation flag, final observation ``s_T`` and ``V(s_T)``.
* ``recurrence``: the Retrace coefficients with cached block summaries (:class:`BlockedLinearRecurrence`).

Every in-place write into these tensors happens in this module: that is the only "private access" on the
hot path.  Episodes are appended whole and evicted oldest-first (FIFO by episode).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.data.replay_buffers.storages import Storage

from navrl.vracer.retrace import BlockedLinearRecurrence, query_blocked, refresh_blocks_

__all__ = ["Episode", "EpisodeStorage", "gather_minibatch", "leaf_coefficients", "learner_reward",
           "update_replayed_slots"]

_FIRST, _LAST, _TRUNCATED = 1, 2, 4
_RHO, _VALUE, _TARGET = 0, 1, 2


def learner_reward(reward: Tensor, affine: Tensor) -> Tensor:
    """The reward as the learner sees it, ``(r - shift) * scale`` with ``affine = [..., (shift, scale)]``: the one
    definition every place a reward enters a Retrace coefficient uses (the replay update, the leaves, the full
    pass; so the eager, fused and stacked steps alike).

    ``shift`` is 0 unless the memory centres rewards (smarties' standardisation, `ReFERReplayBuffer`'s
    ``standardisation="smarties"``); ``r - 0`` is exactly ``r``, so the default is ``r * scale`` bit for bit.
    ``affine`` is ``[2]`` for one memory or ``[n, 2]`` per slot (stacked memories)."""
    return (reward - affine[..., 0]) * affine[..., 1]


def gather_minibatch(
    rows: Tensor, table: Tensor, index: Tensor, offsets: Tensor, follow: Tensor, identity: int,
    row_base: Tensor | None = None, table_base: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Minibatch rows and their current Retrace targets (one compilable graph).

    ``row_base``/``table_base`` (per slot): where each slot's memory starts in ``rows``/``table`` when several
    memories lie end to end in one tensor (stacked runs: :class:`~navrl.vracer.arena.MemoryArena`); None for one memory.
    """
    flat = index if row_base is None else index + row_base
    return rows.index_select(0, flat), query_blocked(table, index, offsets, follow, identity, table_base)


def update_replayed_slots(
    replay: Tensor,
    rows: Tensor,
    row_flags: Tensor,
    table: Tensor,
    index: Tensor,
    rho: Tensor,
    value: Tensor,
    target: Tensor,
    c_max: Tensor,
    reward_affine: Tensor,
    gamma: float,
    offsets: Tensor,
    reward_col: int,
    sink: int,
    layout: tuple[int, int, int],
    size: int,
    runs: int = 1,
    row_base: Tensor | None = None,
    table_base: Tensor | None = None,
    apply: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Post-step update of distinct sampled slots (one compilable graph, all writes in place).

    ``c_max`` is ``[c_max, 1 / c_max]`` (``[n, 2]`` per slot for stacked memories), ``reward_affine`` the
    ``(shift, scale)`` of :func:`learner_reward` (``[2]``, or ``[n, 2]``).  Stores ``rho``/``V``/target, returns
    the change of the far-policy count (``[runs]``: the ``n`` slots are ``runs`` memories' minibatches, run-major)
    and the mask of sampled steps that end a truncated episode; rewrites the Retrace coefficients of the preceding
    steps, ``Q_{t-1} = r_t + gamma (1 - rho_bar_t) V_t + gamma rho_bar_t Q_t``, and refreshes their block summaries
    (first steps of episodes write into the scratch sink instead).  ``size`` is one memory's ring size;
    ``row_base``/``table_base`` as in :func:`gather_minibatch`.  Stacked runs call it once for all their memories
    (:class:`~navrl.vracer.arena.MemoryArena`), element by element what each memory's own call computes.
    ``apply`` (a bool scalar tensor): where False, every write stores what was there, the far count changes by 0 and
    no truncated end is reported, so that a graph that may discard its step needs no branch
    (`navrl.vracer.fused_step`); None: always written.
    """
    flat = index if row_base is None else index + row_base
    old = replay[flat]  # read once, before the write: every use of the old fields comes from this one gather
    old_rho = old[:, _RHO]
    far_new = (rho > c_max[..., 0]) | (rho < c_max[..., 1])
    far_old = (old_rho > c_max[..., 0]) | (old_rho < c_max[..., 1])
    far_delta = far_new.view(runs, -1).sum(-1) - far_old.view(runs, -1).sum(-1)
    fields = torch.stack([rho, value, target], -1)
    if apply is not None:
        fields = torch.where(apply, fields, old)
        far_delta = far_delta * apply
    # index_put_ rather than index_copy_: inductor keeps it in place (index_copy_ made it copy the whole tensor)
    replay.index_put_((flat,), fields)
    flags = row_flags[flat]
    previous = torch.remainder(index - 1, size)
    rho_bar = rho.clamp(max=1.0)
    prev_rows = previous if row_base is None else previous + row_base
    a = torch.addcmul(learner_reward(rows[prev_rows, reward_col], reward_affine), 1.0 - rho_bar, value, value=gamma)
    b = gamma * rho_bar
    slots = torch.where((flags & _FIRST) != 0, sink, previous)
    table_slots = slots if table_base is None else slots + table_base
    coefficients = torch.stack([a, b], -1)
    if apply is not None:
        coefficients = torch.where(apply, coefficients, table[table_slots])
    table.index_put_((table_slots,), coefficients)
    refresh_blocks_(table, torch.div(slots, offsets.shape[0], rounding_mode="floor"), offsets, layout, table_base)
    truncated = (flags & _TRUNCATED) != 0
    return far_delta, truncated if apply is None else truncated & apply


def leaf_coefficients(slots: Tensor, rows: Tensor, replay: Tensor, row_flags: Tensor, row_episode: Tensor,
                      final_value: Tensor, reward_col: int, reward_affine: Tensor, gamma: float, size: int
                      ) -> tuple[Tensor, Tensor]:
    """The Retrace coefficients ``(a, b)`` of ``Q_t = a_t + b_t Q_{t+1}`` at ring ``slots`` from the stored fields:
    ``a = r + gamma (1 - rho_bar') V'``, ``b = gamma rho_bar'`` from the next step's ``rho``/``V``, and at an
    episode's last step ``a = r + gamma V(s_T)`` (0 on termination), ``b = 0``."""
    flags = row_flags[slots]
    last = (flags & _LAST) != 0
    truncated = (flags & _TRUNCATED) != 0
    reward = learner_reward(rows[slots, reward_col], reward_affine)
    nxt = torch.remainder(slots + 1, size)
    rho_bar = replay[nxt, _RHO].clamp(max=1.0)
    value = replay[nxt, _VALUE]
    final = torch.where(truncated, final_value[row_episode[slots]], torch.zeros_like(reward))
    a = torch.where(last, reward + gamma * final, reward + gamma * (1.0 - rho_bar) * value)
    b = torch.where(last, torch.zeros_like(rho_bar), gamma * rho_bar)
    return a, b


def _gather_one(rows: Tensor, table: Tensor, index: Tensor, offsets: Tensor, follow: Tensor, identity: int
                ) -> tuple[Tensor, Tensor]:
    """:func:`gather_minibatch` of one memory: what a single run compiles (no offset arguments for the compiled
    graph to guard on: ~8 us per step, measured)."""
    return gather_minibatch(rows, table, index, offsets, follow, identity)


@dataclass
class Episode:
    """A complete episode as the writer hands it to the storage."""

    rows: Tensor  # [T, W] packed observation | action | loc | scale | reward
    final_observation: Tensor  # s_T, flattened [D]
    truncated: bool  # time limit (bootstrap V(s_T)) rather than termination
    values: Tensor | None = None  # optional V(s_t) recorded when acting, [T]
    final_value: float | None = None  # optional V(s_T) recorded when acting


class EpisodeStorage(Storage):
    """Preallocated ring of steps holding whole episodes, with per-step ``rho``/``V``/``Q_ret`` and Retrace state.

    Args:
        capacity: ``N``, the number of steps kept (FIFO by whole episodes: while stored - len(oldest) > N the
            oldest episode goes).
        max_episode_steps: the longest episode that can arrive (sets the slack of the ring and the Retrace
            horizon).
        gamma: discount of the Retrace targets.
        block_size: slots per Retrace block summary (about sqrt(max_episode_steps) is best).
    """

    def __init__(
        self,
        capacity: int,
        *,
        max_episode_steps: int = 1000,
        gamma: float = 0.995,
        block_size: int = 16,
        compile: bool = False,
    ):
        self.capacity = int(capacity)
        self.max_episode_steps = int(max_episode_steps)
        self.block_size = int(block_size)
        size = math.ceil((self.capacity + self.max_episode_steps) / self.block_size) * self.block_size
        super().__init__(max_size=size)
        self.size = size
        self.gamma = float(gamma)
        self._reward_affine_t = torch.tensor([0.0, 1.0])  # (shift, scale) of the rewards: `learner_reward`
        self.bootstrap_timeouts = True  # False: a timed-out episode is stored as terminated (V(s_T) = 0)
        self._c_max_t = torch.tensor([math.inf, 0.0])  # (c_max, 1 / c_max) for the far-policy count
        # the sampler's slots are always in range, so the compiled gather may skip inductor's per-element bound
        # checks (~30 % of its time); storage.get(index) with user indices keeps the checked eager path
        self._sample_gather = (
            torch.compile(_gather_one, dynamic=False, options={"assert_indirect_indexing": False})
            if compile else gather_minibatch
        )
        self._replay_update = torch.compile(update_replayed_slots, dynamic=False) if compile else update_replayed_slots
        self.value_fn: Callable[[Tensor], Tensor] | None = None
        self.keys = None  # set by the buffer (sample keys)
        self.recurrence = BlockedLinearRecurrence(size, self.block_size, horizon=self.max_episode_steps)
        self._allocated = False
        self._reset_counters()

    @property
    def reward_col(self) -> int:
        """Column of the reward in the packed step rows (after observation, action, loc and scale)."""
        return self._reward_col

    @property
    def reward_scale(self) -> float:
        """Rewards enter the targets as ``(r - reward_shift) * reward_scale`` (`learner_reward`); the buffer sets
        both once training starts (1 / RMS and 0 by default)."""
        return float(self._reward_affine_t[1])

    @reward_scale.setter
    def reward_scale(self, value: float) -> None:
        self._reward_affine_t[1] = value

    @property
    def reward_shift(self) -> float:
        """What is subtracted from every reward before scaling (0 unless rewards are centred)."""
        return float(self._reward_affine_t[0])

    @reward_shift.setter
    def reward_shift(self, value: float) -> None:
        self._reward_affine_t[0] = value

    @property
    def c_max(self) -> float:
        """The ``c_max`` far-policy steps are counted with (the buffer keeps it at its schedule's ``c_max(k)``)."""
        return float(self._c_max_t[0])

    @c_max.setter
    def c_max(self, value: float) -> None:
        self._c_max_t[0], self._c_max_t[1] = value, 1.0 / value

    def _reset_counters(self) -> None:
        self._head = 0  # slot of the oldest stored step
        self._count = 0  # stored steps
        self._ep_head = 0  # slot of the oldest episode in the episode ring
        self._ep_count = 0
        self._episodes_added = 0
        self._far_count = 0

    # -- allocation ------------------------------------------------------------------------------------------
    def allocate(self, obs_shape: Sequence[int], action_dim: int, dtype: torch.dtype = torch.float32) -> None:
        """Allocate every tensor for observations of ``obs_shape`` and ``action_dim`` actions (called lazily)."""
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.obs_dim = int(math.prod(self.obs_shape))
        self.action_dim = int(action_dim)
        d, a = self.obs_dim, self.action_dim
        self.columns = {"observation": (0, d), "action": (d, d + a), "loc": (d + a, d + 2 * a),
                        "scale": (d + 2 * a, d + 3 * a), "reward": (d + 3 * a, d + 3 * a + 1)}
        self.width = d + 3 * a + 1
        self._reward_col = d + 3 * a
        n = self.size
        self._rows = torch.zeros(n, self.width, dtype=dtype)
        self._replay = torch.zeros(n, 3, dtype=dtype)
        self._replay[:, _RHO] = 1.0
        self._row_episode = torch.zeros(n, dtype=torch.int64)
        self._row_flags = torch.zeros(n, dtype=torch.uint8)
        # at most one episode per step: the episode ring has as many slots as the step ring
        self._ep_start = torch.zeros(n, dtype=torch.int64)
        self._ep_length = torch.zeros(n, dtype=torch.int64)
        self._ep_truncated = torch.zeros(n, dtype=torch.bool)
        self._ep_final_obs = torch.zeros(n, d, dtype=dtype)
        self._ep_final_value = torch.zeros(n, dtype=dtype)
        self._allocated = True

    # -- TorchRL Storage interface ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._count

    def set(self, cursor, data, *, set_cursor: bool = True):
        raise RuntimeError("EpisodeStorage is written whole episodes at a time, through EpisodeWriter.")

    def get(self, index: Tensor, *, _trusted: bool = False) -> TensorDict:
        """Minibatch at ring slots ``index``: stored observation/action/mu plus the current Retrace target."""
        keys = self.keys
        rec = self.recurrence
        gather = self._sample_gather if _trusted else gather_minibatch
        rows, targets = gather(self._rows, rec.table, index, rec.offsets, rec.follow, rec.identity)
        n = index.shape[0]
        c = self.columns
        obs = rows[:, c["observation"][0] : c["observation"][1]]
        if len(self.obs_shape) != 1:
            obs = obs.reshape(n, *self.obs_shape)
        return TensorDict(
            {
                keys.observation: obs,
                keys.action: rows[:, c["action"][0] : c["action"][1]],
                keys.loc: rows[:, c["loc"][0] : c["loc"][1]],
                keys.scale: rows[:, c["scale"][0] : c["scale"][1]],
                keys.retrace_target: targets,
                keys.index: index,
            },
            batch_size=[n],
        )

    def gather_inputs(self) -> tuple[Tensor, Tensor, Tensor, Tensor, int]:
        """What :func:`gather_minibatch` reads for this memory: ``(rows, table, offsets, follow, identity)`` (for a
        caller that gathers inside its own graph, `navrl.vracer.fused_step`; read only)."""
        rec = self.recurrence
        return self._rows, rec.table, rec.offsets, rec.follow, rec.identity

    def contains(self, item) -> bool:
        offset = (torch.as_tensor(item) - self._head) % self.size
        return bool((offset < self._count).all())

    def _empty(self) -> None:
        self._reset_counters()
        if self._allocated:
            self._replay.zero_()
            self._replay[:, _RHO] = 1.0
            self.recurrence.clear()

    # -- slots -----------------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return self._ep_count

    @property
    def far_count(self) -> int:
        return self._far_count

    def live_slots(self, offsets: Tensor | None = None) -> Tensor:
        """Ring slots of the stored steps at ``offsets`` (0 = oldest); all of them by default."""
        if offsets is None:
            offsets = torch.arange(self._count)
        return torch.remainder(offsets + self._head, self.size)

    def _live_ranges(self) -> list[slice]:
        """The stored steps as one or two contiguous slices of the ring (no gather needed)."""
        end = self._head + self._count
        if end <= self.size:
            return [slice(self._head, end)]
        return [slice(self._head, self.size), slice(0, end - self.size)]

    def live_episodes(self) -> Tensor:
        return torch.remainder(torch.arange(self._ep_count) + self._ep_head, self.size)

    def episode_slots(self, episode: int) -> Tensor:
        """Ring slots of the ``episode``-th stored episode (0 = oldest), in time order."""
        e = (self._ep_head + episode) % self.size
        start, length = int(self._ep_start[e]), int(self._ep_length[e])
        return torch.remainder(torch.arange(length) + start, self.size)

    # -- writing episodes ------------------------------------------------------------------------------------
    def add_episodes(self, episodes: list[Episode]) -> Tensor:
        """Append whole episodes (evicting the oldest first) and initialise their ``rho = 1``, ``V`` and targets.

        ``V(s_T)`` of truncated episodes comes from ``value_fn`` when one is attached, else from the value the
        actor recorded; ``V(s_t)`` likewise (it does not enter the initial targets, since ``rho = 1``).
        """
        if not episodes:
            return torch.zeros(0, dtype=torch.int64)
        if not self._allocated:
            raise RuntimeError("allocate() the storage before adding episodes")
        if not self.bootstrap_timeouts:  # the time limit as a terminal state: V(s_T) = 0, nothing to refresh
            episodes = [dataclasses.replace(ep, truncated=False) for ep in episodes]
        final_values = self._final_values_for(episodes)
        written = []
        for ep, final_value in zip(episodes, final_values, strict=True):
            written.append(self._add_episode(ep, final_value))
        slots = torch.cat(written)
        self._refresh_leaves(slots)
        self._replay[slots, _TARGET] = self.recurrence.query(slots)
        return slots

    def _final_values_for(self, episodes: list[Episode]) -> list[float]:
        out = [0.0] * len(episodes)
        need = [i for i, ep in enumerate(episodes) if ep.truncated]
        if not need:
            return out
        if self.value_fn is not None:
            obs = torch.stack([episodes[i].final_observation for i in need]).to(self._rows.dtype)
            values = self.value_fn(obs.reshape(len(need), *self.obs_shape)).reshape(-1).tolist()
        else:
            values = [episodes[i].final_value for i in need]
            if any(v is None for v in values):
                raise RuntimeError(
                    "A truncated episode needs V(s_T) for bootstrapping: attach a value network to the buffer "
                    "(value_network=...) or record ('next', 'state_value') in the collected data."
                )
        for i, v in zip(need, values, strict=True):
            out[i] = float(v)
        return out

    def _add_episode(self, ep: Episode, final_value: float) -> Tensor:
        length = ep.rows.shape[0]
        if length > self.max_episode_steps:
            raise ValueError(f"episode of {length} steps exceeds max_episode_steps={self.max_episode_steps}")
        while self._ep_count and self._count + length - int(self._ep_length[self._ep_head]) > self.capacity:
            self._evict_oldest()
        start = (self._head + self._count) % self.size
        slots = torch.remainder(torch.arange(length) + start, self.size)
        e = (self._ep_head + self._ep_count) % self.size
        self._rows.index_copy_(0, slots, ep.rows.to(self._rows.dtype))
        replay = torch.zeros(length, 3, dtype=self._replay.dtype)
        replay[:, _RHO] = 1.0
        if ep.values is not None:
            replay[:, _VALUE] = ep.values.to(replay.dtype)
        self._replay.index_copy_(0, slots, replay)
        self._row_episode.index_fill_(0, slots, e)
        flags = torch.zeros(length, dtype=torch.uint8)
        flags[0] |= _FIRST
        flags[-1] |= _LAST | (_TRUNCATED if ep.truncated else 0)
        self._row_flags.index_copy_(0, slots, flags)
        self._ep_start[e] = start
        self._ep_length[e] = length
        self._ep_truncated[e] = bool(ep.truncated)
        self._ep_final_obs[e] = ep.final_observation.reshape(-1).to(self._ep_final_obs.dtype)
        self._ep_final_value[e] = final_value if ep.truncated else 0.0
        self._count += length
        self._ep_count += 1
        self._episodes_added += 1
        return slots

    def _evict_oldest(self) -> None:
        e = self._ep_head
        length = int(self._ep_length[e])
        slots = torch.remainder(torch.arange(length) + int(self._ep_start[e]), self.size)
        self._far_count -= int(self._far(self._replay[slots, _RHO]).sum())
        self._head = (self._head + length) % self.size
        self._count -= length
        self._ep_head = (self._ep_head + 1) % self.size
        self._ep_count -= 1

    # -- Retrace coefficients --------------------------------------------------------------------------------
    def _leaves(self, slots: Tensor) -> tuple[Tensor, Tensor]:
        """Coefficients ``(a, b)`` of ``Q_t = a_t + b_t Q_{t+1}`` at ``slots`` from the stored fields."""
        return leaf_coefficients(slots, self._rows, self._replay, self._row_flags, self._row_episode,
                                 self._ep_final_value, self._reward_col, self._reward_affine_t, self.gamma, self.size)

    def final_value_inputs(self) -> tuple[Tensor, Tensor, Tensor]:
        """What refreshing ``V(s_T)`` of sampled truncated ends reads and writes: ``(row_episode, final_obs,
        final_value)`` (for a caller that does it inside its own graph, `navrl.vracer.fused_step`)."""
        return self._row_episode, self._ep_final_obs, self._ep_final_value

    def truncated_ends(self, slots: Tensor) -> Tensor:
        """Which of ring ``slots`` are the last step of a truncated (timed-out) episode, whose ``V(s_T)`` a replay
        of the slot refreshes."""
        return (self._row_flags[slots] & _TRUNCATED) != 0

    def set_far_count(self, count: int) -> None:
        """The far-policy count as a caller that updated it inside its own graph computed it."""
        self._far_count = int(count)

    def _refresh_leaves(self, slots: Tensor) -> None:
        a, b = self._leaves(slots)
        self.recurrence.assign(slots, a, b)
        self.recurrence.refresh_blocks(torch.unique(torch.div(slots, self.block_size, rounding_mode="floor")))

    def targets(self, index: Tensor) -> Tensor:
        """Current Retrace targets at ring slots ``index`` from the stored ``rho``, ``V`` and rewards."""
        return self.recurrence.query(index)

    # -- replay updates (hot path) ---------------------------------------------------------------------------
    def _far(self, rho: Tensor) -> Tensor:
        return (rho > self.c_max) | (rho < 1.0 / self.c_max)

    def write_replay(
        self, index: Tensor, importance_weight: Tensor, state_value: Tensor, target: Tensor
    ) -> Tensor:
        """Store the ``rho``, ``V`` (and the target used) of distinct sampled slots, update the far count and the
        Retrace coefficients of the preceding steps.  Returns the sampled slots that end a truncated episode."""
        dtype, device = self._replay.dtype, self._replay.device
        memory, settings = self.replay_update_inputs()
        far_delta, truncated = self._replay_update(
            *memory, index, importance_weight.reshape(-1).to(device, dtype), state_value.reshape(-1).to(device, dtype),
            target.reshape(-1).to(device, dtype), *settings,
        )
        return self.replay_written(index, far_delta, truncated)

    def replay_update_inputs(self) -> tuple[tuple[Tensor, ...], tuple]:
        """The arguments of :func:`update_replayed_slots` around ``(index, rho, value, target)``: the memory's
        tensors (written in place) and its settings, for a caller that updates inside its own graph
        (`navrl.vracer.fused_step`), which then hands the kernel's outputs to :meth:`replay_written`."""
        rec = self.recurrence
        return ((self._replay, self._rows, self._row_flags, rec.table),
                (self._c_max_t, self._reward_affine_t, self.gamma, rec.offsets, self._reward_col, rec.sink, rec.layout,
                 self.size))

    def replay_written(self, index: Tensor, far_delta: Tensor, truncated: Tensor) -> Tensor:
        """After :func:`update_replayed_slots` wrote slots ``index``: count the far-policy change; returns the
        sampled slots that end a truncated episode (their ``V(s_T)`` is refreshed next)."""
        self._far_count += int(far_delta)
        return index[truncated]

    def refresh_final_values(self, last_slots: Tensor) -> None:
        """Recompute ``V(s_T)`` (with ``value_fn``) of the episodes ending at ``last_slots`` and their coefficients."""
        if last_slots.numel() == 0 or self.value_fn is None:
            return
        episodes = self._row_episode[last_slots]
        obs = self._ep_final_obs[episodes].reshape(-1, *self.obs_shape)
        self._ep_final_value[episodes] = self.value_fn(obs).reshape(-1).to(self._ep_final_value.dtype)
        a, b = self._leaves(last_slots)
        self.recurrence.update(last_slots, a, b)

    # -- full passes -----------------------------------------------------------------------------------------
    def recount_far(self) -> None:
        """Exact far-policy count over the whole memory with the current ``c_max``."""
        self._far_count = sum(int(self._far(self._replay[r, _RHO]).sum()) for r in self._live_ranges())

    def _all_leaves(self) -> tuple[Tensor, Tensor]:
        """Coefficients of every ring slot at once (stale slots get harmless finite values): shifts, no gathers."""
        flags = self._row_flags
        last = (flags & _LAST) != 0
        reward = learner_reward(self._rows[:, self._reward_col], self._reward_affine_t)
        rho_bar = torch.roll(self._replay[:, _RHO], -1).clamp(max=1.0)
        value = torch.roll(self._replay[:, _VALUE], -1)
        final = torch.where((flags & _TRUNCATED) != 0, self._ep_final_value[self._row_episode], 0.0)
        a = torch.where(last, reward + self.gamma * final, reward + self.gamma * (1.0 - rho_bar) * value)
        b = torch.where(last, 0.0, self.gamma * rho_bar)
        return a, b

    def recompute_all(self) -> None:
        """Refresh ``V(s_T)`` of every truncated episode, every coefficient and every stored target; recount far."""
        if not self._count:
            return
        episodes = self.live_episodes()
        truncated = episodes[self._ep_truncated[episodes]]
        if truncated.numel() and self.value_fn is not None:
            obs = self._ep_final_obs[truncated].reshape(-1, *self.obs_shape)
            self._ep_final_value[truncated] = self.value_fn(obs).reshape(-1).to(self._ep_final_value.dtype)
        a, b = self._all_leaves()
        self.recurrence.assign_all(a, b)
        targets = self.recurrence.solve_all()
        for r in self._live_ranges():
            self._replay[r, _TARGET] = targets[r]
        self.recount_far()

    def reward_rms(self) -> float:
        """Root mean square of the stored rewards (rewards are scaled by its inverse; no mean is subtracted)."""
        return math.sqrt(self.reward_moments()[1])

    def reward_moments(self) -> tuple[float, float]:
        """``(E[r], E[r^2])`` of the stored rewards, one per stored transition, accumulated in float64."""
        if not self._count:
            return 0.0, 1.0
        first = second = 0.0
        for r in self._live_ranges():
            reward = self._rows[r, self._reward_col].double()
            first += float(reward.sum())
            second += float(reward.square().sum())
        return first / self._count, second / self._count

    def observation_moments(self) -> tuple[Tensor, Tensor]:
        """Mean and std of the stored observations (flattened), accumulated in float64."""
        first = torch.zeros(self.obs_dim, dtype=torch.float64)
        second = torch.zeros(self.obs_dim, dtype=torch.float64)
        for r in self._live_ranges():
            obs = self._rows[r, : self.obs_dim].double()
            first += obs.sum(0)
            second += obs.square().sum(0)
        mean = first / max(self._count, 1)
        var = (second / max(self._count, 1) - mean.square()).clamp(min=0.0)
        return mean.float(), var.sqrt().float()

    # -- read access for users and tests ---------------------------------------------------------------------
    def replay_fields(self, index: Tensor) -> dict[str, Tensor]:
        """Stored ``importance_weight``, ``state_value`` and ``retrace_target`` at ring slots ``index``."""
        r = self._replay[index]
        return {"importance_weight": r[:, _RHO], "state_value": r[:, _VALUE], "retrace_target": r[:, _TARGET]}

    def rows(self, index: Tensor) -> dict[str, Tensor]:
        """Stored observation/action/loc/scale/reward at ring slots ``index``."""
        r = self._rows[index]
        return {name: r[:, lo:hi] for name, (lo, hi) in self.columns.items()}

    def episode_info(self, episode: int) -> dict:
        """Length, truncation flag, final observation and ``V(s_T)`` of the ``episode``-th stored episode."""
        e = (self._ep_head + episode) % self.size
        return {"length": int(self._ep_length[e]), "truncated": bool(self._ep_truncated[e]),
                "final_observation": self._ep_final_obs[e].clone(), "final_value": float(self._ep_final_value[e])}

    # -- checkpointing ---------------------------------------------------------------------------------------
    _TENSORS = ("_rows", "_replay", "_row_episode", "_row_flags", "_ep_start", "_ep_length", "_ep_truncated",
                "_ep_final_obs", "_ep_final_value")
    _SCALARS = ("_head", "_count", "_ep_head", "_ep_count", "_episodes_added", "_far_count", "reward_scale", "c_max",
                "reward_shift")

    def state_dict(self) -> dict:
        state = {"allocated": self._allocated, "size": self.size, "capacity": self.capacity}
        state.update({name: getattr(self, name) for name in self._SCALARS})
        if self._allocated:
            state["obs_shape"] = list(self.obs_shape)
            state["action_dim"] = self.action_dim
            state["dtype"] = str(self._rows.dtype).removeprefix("torch.")
            state.update({name: getattr(self, name).clone() for name in self._TENSORS})
            state["recurrence"] = self.recurrence.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        if state["size"] != self.size or state["capacity"] != self.capacity:
            raise ValueError("checkpoint was made with a different capacity / max_episode_steps / block size")
        if state["allocated"]:
            self.allocate(state["obs_shape"], state["action_dim"], getattr(torch, state["dtype"]))
            for name in self._TENSORS:
                getattr(self, name).copy_(state[name])
            self.recurrence.load_state_dict(state["recurrence"])
        for name in self._SCALARS:
            if name == "reward_shift" and name not in state:  # a checkpoint from before rewards could be centred
                continue
            setattr(self, name, state[name])
        self._bump_mutation_revision()
