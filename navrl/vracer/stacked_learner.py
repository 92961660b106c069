"""The stacked V-RACER gradient step: K runs' minibatches, one network evaluation, one Adam call, one memory update.

Per step, what is per run and what is shared:

* per run (a short Python loop, because each run has its own generator and schedule): drawing the B distinct
  slots with the run's memory sampler (the very ``DistinctUniformSampler`` call of a single run), reading its
  ``beta``/``c_max``, and finishing its memory update (``ReFERReplayBuffer.finish_replay_update``: ``V(s_T)`` of
  sampled truncated ends, ``beta``/``c_max``/far fraction, periodic full passes);
* batched over runs: the minibatch gather and Retrace targets and the store of ``rho``/``V`` with the coefficient
  refresh (the memory's own kernels over the arena, :class:`~navrl.vracer.arena.MemoryArena`), the forward of every
  run's network and the V-RACER surrogate (the one :class:`~navrl.vracer.loss.VRACERLoss`, holding the stacked
  parameters), backward and Adam (:class:`~navrl.vracer.stacked_adam.StackedAdam`).

Why a class beside :class:`~navrl.vracer.learner.VRACERTrainer` rather than one learner with K = 1: the two share
the loss, the memory kernels, the sampler's draws and the step accounting (``gradient_steps_owed``); what differs
is what a single run needs and a stack cannot give: a network whose weights multi-process and Ray collectors sync
(``RunView`` slices have none of their own), an accelerator device (the arena is host-side), and torch's own Adam
on ``net.parameters()`` (K independent Adams need per-run step counts, ``StackedAdam``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torch import Tensor

from navrl.vracer.arena import ArenaEpisodeStorage, MemoryArena
from navrl.vracer.learner import NonFiniteError, all_finite
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.refer import annealed
from navrl.vracer.replay import ReFERReplayBuffer, sample_distinct_rows
from navrl.vracer.stacked_adam import StackedAdam

__all__ = ["StackedVRACER"]


class StackedVRACER:
    """V-RACER + ReF-ER gradient steps of ``K`` runs sharing one stacked loss, optimiser and memory arena.

    Args:
        loss: a :class:`~navrl.vracer.loss.VRACERLoss` of the K runs' networks (stacked parameters).
        buffers: run ``k``'s :class:`ReFERReplayBuffer`, built on an :class:`ArenaEpisodeStorage` of ``arena``
            with ``value_network``/``obs_normalizer`` views of the stack (see ``navrl.experiment.stacked_runs``).
        arena: the shared memory arena.
        batch_size: B, distinct steps per run and step.
        lr, lr_anneal: base learning rate and ``A`` of ``lr / (1 + A k)`` (k: each run's gradient-step count).
        names: the runs' names, for the message of a non-finite step (which always stops: runs that step together
            cannot skip one run's minibatch; train that run alone with ``on_nonfinite="skip"``).
    """

    def __init__(self, loss: VRACERLoss, buffers: Sequence[ReFERReplayBuffer], arena: MemoryArena, *,
                 batch_size: int, lr: float, lr_anneal: float, names: Sequence[str] | None = None):
        stack = loss.stack
        if stack is None:
            raise ValueError("StackedVRACER needs the VRACERLoss of stacked runs (VRACERLoss([module, ...]))")
        if len(buffers) != stack.runs:
            raise ValueError(f"{len(buffers)} memories for {stack.runs} stacked networks")
        for k, buf in enumerate(buffers):
            if not isinstance(buf.storage, ArenaEpisodeStorage) or buf.storage.arena is not arena \
                    or buf.storage.run != k:
                raise ValueError(f"memory {k} does not live in region {k} of the arena")
        self.loss, self.stack, self.buffers, self.arena = loss, stack, list(buffers), arena
        self.optimizer = StackedAdam(stack.parameters(), lr=lr)
        self.base_lr, self.lr_anneal = float(lr), float(lr_anneal)
        self.batch_size = int(batch_size)
        self.names = list(names) if names is not None else [f"run {k}" for k in range(stack.runs)]
        # compiled kernels serve after the first all-runs step (see VRACERLoss's `compile`)
        self._compiled_ready = False
        self._run_index: dict[tuple[int, ...], tuple[Tensor | None, Tensor, tuple[Tensor, Tensor]]] = {}

    # -- helpers --------------------------------------------------------------------------------------------
    def _index(self, runs: tuple[int, ...]) -> tuple[Tensor | None, Tensor, tuple[Tensor, Tensor]]:
        """(runs tensor or None for all, per-slot run id, the arena bases of the slots), cached per run set."""
        cached = self._run_index.get(runs)
        if cached is None:
            per_slot = torch.tensor(runs).repeat_interleave(self.batch_size)
            selected = None if runs == tuple(range(self.stack.runs)) else torch.tensor(runs)
            cached = (selected, per_slot, self.arena.bases(self.buffers[0].storage, per_slot))
            self._run_index[runs] = cached
        return cached

    def _sample(self, buffers: list[ReFERReplayBuffer]) -> Tensor:
        """Every run's B distinct ring slots, run-major ``[A * B]``: exactly what each run's
        ``DistinctUniformSampler`` draws (``sample_distinct_rows``, each row from its run's generator, then the
        ring offset of ``live_slots``)."""
        for buf in buffers:
            buf.start_training()
        ordered = sample_distinct_rows([len(buf.storage) for buf in buffers], self.batch_size,
                                       [buf.sampler.generator for buf in buffers])
        heads = torch.tensor([buf.storage.head for buf in buffers]).unsqueeze(-1)
        return torch.remainder(ordered + heads, buffers[0].storage.size).flatten()

    # -- the step -------------------------------------------------------------------------------------------
    def step(self, runs: Sequence[int]) -> TensorDict:
        """One gradient step of each run in ``runs`` (sorted, distinct); returns the loss's per-run outputs
        ``[A]`` (losses and diagnostics, detached)."""
        runs = tuple(int(k) for k in runs)
        buffers = [self.buffers[k] for k in runs]
        B, n = self.batch_size, len(runs)
        lrs = [annealed(self.base_lr, buf.gradient_steps, self.lr_anneal) for buf in buffers]
        slots = self._sample(buffers)
        if n == self.stack.runs:
            self._compiled_ready = True
        compiled = self._compiled_ready
        selected, per_slot, bases = self._index(runs)
        storage = buffers[0].storage
        rows, targets = self.arena.gather(storage, slots, bases, compiled)
        cols = storage.columns
        take = lambda name: rows[:, cols[name][0] : cols[name][1]].reshape(n, B, -1)  # noqa: E731
        observation = take("observation")
        if len(storage.obs_shape) != 1:
            observation = observation.reshape(n, B, *storage.obs_shape)
        schedule = torch.tensor([[buf.schedule.beta, buf.schedule.c_max] for buf in buffers], dtype=torch.float32)
        keys = self.loss.tensor_keys
        sample = TensorDict({keys.observation: observation, keys.action: take("action"), keys.loc: take("loc"),
                             keys.scale: take("scale"), keys.retrace_target: targets.view(n, B),
                             keys.beta: schedule[:, :1], keys.c_max: schedule[:, 1:]}, batch_size=[n])
        out = self.loss(sample, runs=selected)
        losses = out["loss_policy"] + out["loss_value"] + out["loss_kl"]
        total = losses.sum()
        self.optimizer.zero_grad()
        total.backward()
        if not all_finite([total.detach(), *(p.grad for p in self.stack.parameters())]):
            self._non_finite(runs, losses.detach(), selected)
        self.optimizer.step(runs, lrs)
        with torch.no_grad():
            far_delta, truncated = self.arena.update_replayed(
                storage, slots, per_slot, bases, n, sample.get(keys.importance_weight).detach().reshape(-1),
                sample.get(keys.state_value).reshape(-1), targets, compiled,
            )
        ends = truncated.view(n, B)
        has_ends = ends.any(-1).tolist()
        slots_by_run = slots.view(n, B)
        for i, (buf, delta) in enumerate(zip(buffers, far_delta.tolist(), strict=True)):
            buf.storage.add_far_count(delta)
            buf.finish_replay_update(slots_by_run[i][ends[i]] if has_ends[i] else slots[:0])
        return out.detach()

    def _non_finite(self, runs: tuple[int, ...], losses: Tensor, selected: Tensor | None) -> None:
        """Raise :class:`NonFiniteError` naming the runs whose loss or gradient is not finite (before any update)."""
        bad_loss = [runs[i] for i in (~torch.isfinite(losses)).nonzero().flatten().tolist()]
        grads = [p.grad if selected is None else p.grad.index_select(0, selected) for p in self.stack.parameters()]
        bad_grad = [runs[i] for i in range(len(runs)) if not all_finite([g[i] for g in grads])]
        bad = bad_loss or bad_grad
        step = self.buffers[bad[0]].gradient_steps if bad else 0
        raise NonFiniteError("loss" if bad_loss else "gradient", step,
                             f" of {', '.join(self.names[k] for k in bad) or 'a stacked run'}", stacked=True)
