"""Retrace targets (lambda = 1, "V^tbc") as linear recurrences, exact and vectorised.

The Retrace recursion of the spec,

    Q_t = r_{t+1} + gamma * [V_{t+1} + rho_bar_{t+1} * (Q_{t+1} - V_{t+1})],

is the affine recurrence ``Q_t = a_t + b_t * Q_{t+1}`` with

    a_t = r_{t+1} + gamma * (1 - rho_bar_{t+1}) * V_{t+1},   b_t = gamma * rho_bar_{t+1}      (t < T - 1)
    a_{T-1} = r_T + gamma * V_T,                              b_{T-1} = 0                    (last step)

where ``V_T`` is 0 on termination and ``V_w(s_T)`` on truncation (``Q_T = V_T``, so ``rho_bar_T`` never matters).
Two exact solvers live here:

* :func:`reverse_linear_scan` / :func:`retrace_targets`: a log-depth (Hillis-Steele) scan over padded
  ``[..., L]`` tensors; pure functions that broadcast over leading dims (episodes, stacked seeds).
* :class:`BlockedLinearRecurrence`: the replay memory's representation.  Coefficients sit on a flat ring with one
  cached affine summary per block of ``K`` slots, so after a gradient step only the touched blocks are refreshed
  and a target costs ``O(K + horizon / K)`` instead of a backward pass over the episode.  The values it returns
  are the same recursion, just associated differently.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "BlockedLinearRecurrence",
    "query_blocked",
    "refresh_blocks_",
    "retrace_coefficients",
    "retrace_targets",
    "reverse_linear_scan",
    "vtbc",
]


def reverse_linear_scan(a: Tensor, b: Tensor, levels: int | None = None) -> Tensor:
    """Solve ``Q_t = a_t + b_t * Q_{t+1}`` along the last dim (``Q`` past the end is 0) in log depth.

    Hillis-Steele doubling: after level ``j`` each element holds the composition of the next ``2**j`` maps.
    Shapes stay static (zero padding), so the function is ``torch.compile`` friendly and broadcasts over any
    leading dims.  ``levels`` defaults to ``ceil(log2(L))``; fewer suffice when every chain is cut by a
    ``b = 0`` within ``2**levels`` steps.
    """
    a, b = torch.broadcast_tensors(a, b)
    length = a.shape[-1]
    if levels is None:
        levels = max(0, math.ceil(math.log2(max(length, 1))))
    shift = 1
    for _ in range(levels):
        if shift >= length:
            break
        a_next = torch.nn.functional.pad(a[..., shift:], (0, shift))
        b_next = torch.nn.functional.pad(b[..., shift:], (0, shift))
        a = torch.addcmul(a, b, a_next)
        b = b * b_next
        shift *= 2
    return a


def retrace_coefficients(
    reward: Tensor,
    importance_weight: Tensor,
    state_value: Tensor,
    bootstrap_value: Tensor,
    mask: Tensor,
    gamma: float,
) -> tuple[Tensor, Tensor]:
    """Affine coefficients ``(a, b)`` of the Retrace recursion for padded episodes ``[..., L]``.

    Args:
        reward: ``r_{t+1}``, the reward of the transition leaving ``s_t`` (already scaled).
        importance_weight: the last stored ``rho_t`` of each step.
        state_value: the last stored ``V_t`` of each step.
        bootstrap_value: ``[...]``, ``V_T``: 0 for terminated episodes, ``V_w(s_T)`` for truncated ones.
        mask: bool ``[..., L]``, True on the steps of the episode (a prefix of the row).
        gamma: discount.
    """
    mask = mask.to(torch.bool)
    rho_bar = importance_weight.clamp(max=1.0)
    zero = torch.zeros_like(reward[..., :1])
    rho_bar_next = torch.cat([rho_bar[..., 1:], zero], -1)
    value_next = torch.cat([state_value[..., 1:], zero], -1)
    mask_next = torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], -1)
    is_last = mask & ~mask_next
    a_mid = reward + gamma * (1.0 - rho_bar_next) * value_next
    a_last = reward + gamma * bootstrap_value.unsqueeze(-1)
    a = torch.where(is_last, a_last, a_mid)
    b = torch.where(mask_next, gamma * rho_bar_next, torch.zeros_like(rho_bar_next))
    a = torch.where(mask, a, torch.zeros_like(a))
    return a, b


def retrace_targets(
    reward: Tensor,
    importance_weight: Tensor,
    state_value: Tensor,
    bootstrap_value: Tensor,
    mask: Tensor,
    gamma: float,
) -> Tensor:
    """Retrace targets ``Q_t`` of padded episodes ``[..., L]`` (0 on padding); see :func:`retrace_coefficients`."""
    a, b = retrace_coefficients(reward, importance_weight, state_value, bootstrap_value, mask, gamma)
    return reverse_linear_scan(a, b)


def vtbc(retrace_target: Tensor, importance_weight: Tensor, state_value: Tensor) -> Tensor:
    """``V^tbc_t = V_t + rho_bar_t * (Q_t - V_t)``: the value target the Retrace estimate implies for ``s_t``."""
    return state_value + importance_weight.clamp(max=1.0) * (retrace_target - state_value)


def _compose(ab: Tensor) -> Tensor:
    """Compose the affine maps ``x -> a_i + b_i x`` of ``ab[..., i, :] = (a_i, b_i)`` left to right.

    Returns ``[..., 2]``: ``(A, B)`` with ``A = sum_i (prod_{l<i} b_l) a_i`` and ``B = prod_i b_i``.  Products only
    shrink (``0 <= b <= gamma < 1``), so there is no overflow and underflow to 0 is the exact limit.
    """
    a, b = ab[..., 0], ab[..., 1]
    prod = torch.cumprod(b, -1)
    return torch.stack([a[..., 0] + (prod[..., :-1] * a[..., 1:]).sum(-1), prod[..., -1]], -1)


def refresh_blocks_(
    table: Tensor, blocks: Tensor, offsets: Tensor, layout: tuple[int, int, int], row_offset: Tensor | None = None
) -> None:
    """Recompute the summaries of ``blocks`` from the coefficients in ``table`` (see
    :class:`BlockedLinearRecurrence` for the layout); duplicates write identical values.

    ``row_offset`` (same shape as ``blocks``) shifts every table row read and written: with the tables of several
    recurrences laid end to end in one tensor (stacked runs, :class:`~navrl.vracer.arena.MemoryArena`), block ``j``
    of the table that starts at row ``o`` is ``(blocks=j, row_offset=o)``, so one call refreshes blocks of every table.
    """
    first_summary, num_blocks, num_follow = layout
    block_size = offsets.shape[0]
    rows = blocks.unsqueeze(-1) * block_size + offsets
    summary_rows = (torch.where(blocks == num_blocks, num_blocks + num_follow, blocks),  # sink summary: never read
                    torch.where(blocks < num_follow, num_blocks + blocks, num_blocks + num_follow))
    if row_offset is not None:
        rows = rows + row_offset.unsqueeze(-1)
        summary_rows = tuple(r + row_offset for r in summary_rows)
    summaries = _compose(table.index_select(0, rows.flatten()).view(-1, block_size, 2))
    table.index_copy_(0, first_summary + summary_rows[0], summaries)
    table.index_copy_(0, first_summary + summary_rows[1], summaries)


def query_blocked(
    table: Tensor, slots: Tensor, offsets: Tensor, follow: Tensor, identity: int, row_offset: Tensor | None = None
) -> Tensor:
    """``Q[slots]``: the rest of each slot's block composed with the summaries of the next ``len(follow)`` blocks.

    One gather: the block's coefficients at and after the slot (earlier ones replaced by the identity map) and
    the following block summaries (``follow`` holds their table rows relative to the block index).
    ``row_offset`` (same shape as ``slots``) reads slot ``s`` of the table starting at row ``o`` of a tensor that
    holds several tables end to end (see :func:`refresh_blocks_`).
    """
    block_size = offsets.shape[0]
    blocks = torch.div(slots, block_size, rounding_mode="floor")
    base = blocks * block_size
    local = torch.where(offsets >= (slots - base).unsqueeze(-1), base.unsqueeze(-1) + offsets, identity)
    index = torch.cat([local, blocks.unsqueeze(-1) + follow], -1)
    if row_offset is not None:
        index = index + row_offset.unsqueeze(-1)
    ab = table.index_select(0, index.flatten()).view(index.shape[0], index.shape[1], 2)
    prod = torch.cumprod(ab[..., 1], -1)
    return ab[:, 0, 0] + (prod[:, :-1] * ab[:, 1:, 0]).sum(-1)


class BlockedLinearRecurrence:
    """``Q[p] = a[p] + b[p] * Q[p + 1]`` on a ring of ``size`` slots, with cached per-block affine summaries.

    Every chain must end (``b = 0``) within ``horizon`` slots; in the replay memory each episode's last step
    is such a barrier, so slots of different episodes never mix and no per-episode bookkeeping is needed.

    One ``table [rows, 2]`` of ``(a, b)`` pairs holds, in order: the ring's coefficients; a scratch block (a write
    sink for updates that must go nowhere, keeping shapes static, whose last slot is a permanent identity map);
    the ring's block summaries ``(A_j, B_j)``; a copy of the first ``num_follow`` summaries (so that the blocks
    after a slot are contiguous rows even across the ring's end); the scratch block's summary.

    Costs: :meth:`query` and :meth:`update` of ``n`` slots are a handful of ops on ``[n, K + horizon / K]``
    tensors; :meth:`rebuild` and :meth:`solve_all` touch every slot and are meant for the periodic full pass.
    The functional kernels (:func:`query_blocked`, :func:`refresh_blocks_`) are what callers compile.
    """

    def __init__(self, size: int, block_size: int = 16, horizon: int = 1000, dtype: torch.dtype = torch.float32):
        if size % block_size:
            raise ValueError(f"size ({size}) must be a multiple of block_size ({block_size})")
        self.size = int(size)
        self.block_size = int(block_size)
        self.num_blocks = self.size // self.block_size
        self.horizon = int(horizon)
        self.num_follow = min(self.num_blocks, max(1, math.ceil(self.horizon / self.block_size)))
        self.sink = self.size  # first slot of the scratch block
        self.identity = self.size + self.block_size - 1  # last slot of the scratch block: (a, b) = (0, 1)
        self.first_summary = self.size + self.block_size
        self.layout = (self.first_summary, self.num_blocks, self.num_follow)
        self.table = torch.zeros(self.first_summary + self.num_blocks + self.num_follow + 1, 2, dtype=dtype)
        self.table[self.identity, 1] = 1.0
        self.ab = self.table[: self.first_summary]  # coefficients (view)
        self.summaries = self.table[self.first_summary : self.first_summary + self.num_blocks]  # ring blocks (view)
        self.offsets = torch.arange(self.block_size)
        self.follow = torch.arange(1, self.num_follow + 1) + self.first_summary

    def bind_(self, table: Tensor) -> None:
        """Keep the table in ``table`` (same shape; e.g. one run's region of a tensor shared by stacked runs, so
        that batched kernels can reach every run's recurrence at once).  The current contents are copied over."""
        if table.shape != self.table.shape:
            raise ValueError(f"table of shape {tuple(table.shape)} given, {tuple(self.table.shape)} needed")
        table.copy_(self.table)
        self.table = table
        self.ab = table[: self.first_summary]
        self.summaries = table[self.first_summary : self.first_summary + self.num_blocks]

    # -- updates --------------------------------------------------------------------------------------------
    def assign(self, slots: Tensor, a: Tensor, b: Tensor) -> None:
        """Write coefficients at ``slots`` without touching the summaries (follow with refresh/rebuild)."""
        self.ab.index_put_((slots,), torch.stack([a, b], -1).to(self.ab.dtype))

    def assign_all(self, a: Tensor, b: Tensor) -> None:
        """Write the coefficients of every ring slot (``[size]`` each; the scratch block is left alone)."""
        self.ab[: self.size, 0] = a
        self.ab[: self.size, 1] = b

    def update(self, slots: Tensor, a: Tensor, b: Tensor) -> None:
        """Write coefficients at ``slots`` (the sink slot for no-ops) and refresh the summaries of their blocks."""
        self.assign(slots, a, b)
        self.refresh_blocks(torch.div(slots, self.block_size, rounding_mode="floor"))

    def refresh_blocks(self, blocks: Tensor) -> None:
        """Recompute the summaries of ``blocks``."""
        refresh_blocks_(self.table, blocks, self.offsets, self.layout)

    def rebuild(self) -> None:
        """Recompute every block summary (and the wrapped copies) from the coefficients."""
        summaries = _compose(self.ab.view(self.num_blocks + 1, self.block_size, 2))
        s0, nb, nf = self.layout
        self.table[s0 : s0 + nb] = summaries[:nb]
        self.table[s0 + nb : s0 + nb + nf] = summaries[:nf]
        self.table[s0 + nb + nf] = summaries[nb]

    # -- reads ----------------------------------------------------------------------------------------------
    def query(self, slots: Tensor) -> Tensor:
        """``Q`` at ``slots``."""
        return query_blocked(self.table, slots, self.offsets, self.follow, self.identity)

    def solve_all(self) -> Tensor:
        """``Q`` at every ring slot ``[size]`` (one block-level doubling scan, then one within-block scan)."""
        self.rebuild()
        big_a, big_b = self.summaries[:, 0].clone(), self.summaries[:, 1].clone()
        span = 1
        while span < self.num_follow + 1:  # every chain ends within num_follow + 1 blocks
            big_a = big_a + big_b * torch.roll(big_a, -span)
            big_b = big_b * torch.roll(big_b, -span)
            span *= 2
        start_of_next = torch.roll(big_a, -1)
        ab = self.ab[: self.size].view(self.num_blocks, self.block_size, 2)
        a, b = ab[..., 0].clone(), ab[..., 1].clone()
        a[:, -1] += b[:, -1] * start_of_next
        b[:, -1] = 0.0
        return reverse_linear_scan(a, b).flatten()

    def clear(self) -> None:
        self.table.zero_()
        self.table[self.identity, 1] = 1.0

    # -- checkpointing --------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"ab": self.ab.clone(), "horizon": self.horizon}

    def load_state_dict(self, state: dict) -> None:
        if int(state["horizon"]) != self.horizon:
            raise ValueError(f"checkpoint horizon {state['horizon']} differs from {self.horizon}")
        self.ab.copy_(state["ab"])
        self.rebuild()
