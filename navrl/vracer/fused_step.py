"""The V-RACER gradient step from the minibatch gather to the memory update as one compiled graph (CPU runs).

The eager step (:meth:`navrl.vracer.learner.VRACERTrainer.step`) is a dozen Python-level calls per gradient step:
sample, gather (compiled), loss forward (compiled), autograd backward, the finite check, ``Adam.step``, the memory
update (compiled).  For the small network of this task (two hidden layers of 128, B = 256, ~27 MFLOP a step) the
time is in those calls and in dynamo's guards before each compiled one, not in the arithmetic.
:class:`FusedVRACERStep` takes the same step as one graph between drawing the slots and ReF-ER's scalar updates::

    rows, Q_ret = gather(memory, slots)                            the memory's own minibatch gather
    grads, losses = grad_and_value(vracer_core)(params, rows, ...)  the loss's own surrogate
    finite = isfinite(loss + sum of every gradient)                the eager step's all_finite
    p, m, v, t = Adam(p, m, v, t, grads, lr)    if finite           torch's Adam update, in place
    rho, V, Q_ret -> memory; Retrace coefficients, summaries  if finite   the memory's own kernel
    V(s_T) of the sampled truncated ends -> memory                 the eager step's finish_replay_update

then, in the graph too, the rest of the eager step's ``ReFERReplayBuffer.finish_replay_update`` (the far count,
beta, c_max); the periodic passes stay on the host, between graphs.  ``V(s_T)`` is refreshed where the eager step
refreshes it, at the sampled last steps of timed-out episodes, on a fixed number of rows a minibatch (see
``FusedVRACERStep(ends_per_step=...)``): the graph's shapes are static, and such ends are rare.

Nothing of the algorithm changes: the same slots (the sampler's own draw), the same surrogate
(:func:`~navrl.vracer.loss.vracer_core`), the same Adam update and state (the ``torch.optim.Adam`` object keeps
``exp_avg``/``exp_avg_sq``/``step``, so checkpoints are unchanged), the same ReF-ER updates
(:func:`~navrl.vracer.episode_storage.update_replayed_slots`).  The results equal the eager step's to
float rounding (the two associate sums differently; ``tests/test_fused_step.py`` states the tolerance).

Why ``torch.func.grad_and_value`` rather than ``backward()``: the functional gradient traces into the same graph as
the forward, the optimiser and the memory update, so inductor sees one function and no ``.grad`` is written.  What
stays on the host is what the algorithm needs there: the sampler's draw (the memory's generator), the finite flag
(a non-finite step is discarded inside the graph, then stops or is counted) and ReF-ER's scalar schedule.
"""

from __future__ import annotations

import types

import torch
from torch import Tensor
from torch.func import functional_call, grad_and_value

from navrl.vracer.episode_storage import gather_minibatch, leaf_coefficients, update_replayed_slots
from navrl.vracer.loss import VRACERLoss, vracer_core
from navrl.vracer.refer import annealed, update_beta
from navrl.vracer.replay import DistinctUniformSampler, ReFERReplayBuffer
from navrl.vracer.retrace import refresh_blocks_

__all__ = ["FusedVRACERStep", "adam_update_", "ends_first", "fused_steps_graph"]


def adam_update_(params: dict[str, Tensor], grads: dict[str, Tensor], exp_avg: dict[str, Tensor],
                 exp_avg_sq: dict[str, Tensor], step: dict[str, Tensor], lr: Tensor, beta1: float, beta2: float,
                 eps: float, apply: Tensor) -> None:
    """``torch.optim.Adam``'s update (no weight decay, no amsgrad), in place, only where ``apply`` is True:

        t += 1;  m = lerp(m, g, 1 - beta1);  v = beta2 v + (1 - beta2) g^2
        p -= lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

    With ``apply`` False (a non-finite loss or gradient) nothing changes: the new values are computed and
    discarded, so that the graph has no branch."""
    for name, p in params.items():
        g, m, v, t = grads[name], exp_avg[name], exp_avg_sq[name], step[name]
        t_new = t + 1
        m_new = torch.lerp(m, g, 1.0 - beta1)
        v_new = torch.addcmul(v * beta2, g, g, value=1.0 - beta2)
        bias1 = 1.0 - torch.pow(beta1, t_new)
        bias2_sqrt = torch.sqrt(1.0 - torch.pow(beta2, t_new))
        p_new = p - (lr / bias1) * m_new / (torch.sqrt(v_new) / bias2_sqrt + eps)
        p.copy_(torch.where(apply, p_new, p))
        m.copy_(torch.where(apply, m_new, m))
        v.copy_(torch.where(apply, v_new, v))
        t.copy_(torch.where(apply, t_new, t))


def fused_steps_graph(net: torch.nn.Module, params: dict[str, Tensor], buffers: dict[str, Tensor],
                      exp_avg: dict[str, Tensor], exp_avg_sq: dict[str, Tensor], step: dict[str, Tensor],
                      slots: Tensor, schedule: Tensor, hyper: Tensor, memory: tuple[Tensor, ...],
                      final: tuple[Tensor, ...] | None, follow: Tensor, identity: int, settings: tuple,
                      columns: tuple[tuple[int, int], ...], obs_shape: tuple[int, ...], kl_direction: str,
                      betas: tuple[float, float], eps: float, ends: int, penalty: str = "paper"
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """``k = len(slots)`` V-RACER + ReF-ER gradient steps, each the eager step's sequence: the body
    :class:`FusedVRACERStep` compiles (one graph for ``k`` steps).

    Per step ``i`` (minibatch ``slots[i]``, drawn by the memory's sampler beforehand: its draws do not depend on the
    memory's contents), with ``k_i`` the gradient-step count before it:

    1. ``lr = lr_0 / (1 + A k_i)``, ``c_max = 1 + C / (1 + A k_i)``, the current ``beta`` (float64, as the host's);
    2. gather the rows and Retrace targets; the V-RACER surrogate and its gradient; the finite check;
    3. Adam, then the memory's replay update (``rho``, ``V``, targets, Retrace coefficients, far count);
    4. ``V(s_T)`` of the sampled truncated episode ends with the updated network, and their coefficients and
       block summaries (``final`` given: the memory's `EpisodeStorage.final_value_inputs`), on ``ends`` rows of
       the minibatch: its truncated ends first (the caller guarantees at most ``ends`` a minibatch), then rows whose
       writes store what is there;
    5. ReF-ER's schedule: ``beta`` from the memory's far fraction (rule 2), ``k += 1``, the memory's ``c_max``.

    A step that is not finite, and every later step of the graph, applies nothing (masks, no branches).
    ``schedule`` is ``[k_0, beta, far_count, stored steps]`` (float64), ``hyper`` ``[lr_0, A_lr, C, A, D, eta]``
    (float64); ``memory``, ``settings`` are `EpisodeStorage.replay_update_inputs`; ``columns`` the row's (start,
    end) of observation, action, loc and scale; ``obs_shape`` the observation's shape.  Returns the steps applied,
    the schedule after them ``[k, beta, far_count]`` and each step's scalars ``[k, 10]``
    (`FusedVRACERStep.OUT_KEYS`)."""
    replay, rows, row_flags, table = memory
    c_max_t, reward_affine, gamma, offsets, reward_col, sink, layout, size = settings
    lr0, lr_anneal, clip, anneal, tolerance, eta = hyper.unbind()
    k, beta, far_count, stored = schedule.unbind()
    apply = torch.ones((), dtype=torch.bool)
    applied = torch.zeros((), dtype=torch.int64)
    scalars = []

    def forward(p: dict[str, Tensor], b: dict[str, Tensor], obs: Tensor):
        return functional_call(net, {**p, **b}, (obs,))

    for index in slots.unbind():
        lr = (lr0 / (1.0 + lr_anneal * k)).to(torch.float32)
        c_max64 = 1.0 + clip / (1.0 + anneal * k)
        beta_f, c_max_f = beta.to(torch.float32).reshape(1), c_max64.to(torch.float32).reshape(1)
        batch, targets = gather_minibatch(rows, table, index, offsets, follow, identity)
        observation, action, loc, scale = (batch[:, lo:hi] for lo, hi in columns)
        observation = observation.reshape(observation.shape[0], *obs_shape)

        def total(p: dict[str, Tensor], observation=observation, action=action, loc=loc, scale=scale,
                  targets=targets, beta_f=beta_f, c_max_f=c_max_f) -> tuple[Tensor, tuple[Tensor, ...]]:
            values = vracer_core(forward, p, buffers, observation, action, loc, scale, targets, beta_f, c_max_f,
                                 kl_direction, penalty)
            return values[0] + values[1] + values[2], values

        grads, (loss, values) = grad_and_value(total, has_aux=True)(params)
        finite = torch.isfinite(torch.stack([loss, *(g.sum() for g in grads.values())]).sum())
        apply = apply & finite
        adam_update_(params, grads, exp_avg, exp_avg_sq, step, lr, betas[0], betas[1], eps, apply)
        far_delta, truncated = update_replayed_slots(replay, rows, row_flags, table, index, values[3], values[4],
                                                     targets, *settings, apply=apply)
        far_count = far_count + far_delta.to(torch.float64).sum()
        if final is not None:  # V(s_T) of the sampled truncated ends: at most `ends` of them (the host checked)
            row_episode, final_obs, final_value = final
            position = ends_first(truncated, ends)
            valid, end_slots = truncated[position], index[position]  # the ends first, then other (distinct) slots
            episodes = row_episode[end_slots]
            v_final = forward(params, buffers, final_obs[episodes].reshape(-1, *obs_shape))[2].reshape(-1)
            # old + (-old) = 0 and 0 + V = V exactly; the other rows (maybe of the same episodes) add exact zeros
            final_value.index_put_((episodes,), torch.where(valid, -final_value[episodes], 0.0), accumulate=True)
            final_value.index_put_((episodes,), torch.where(valid, v_final.to(final_value.dtype), 0.0),
                                   accumulate=True)
            a, b = leaf_coefficients(end_slots, rows, replay, row_flags, row_episode, final_value, reward_col,
                                     reward_affine, gamma, size)
            table.index_put_((end_slots,), torch.where(valid.unsqueeze(-1), torch.stack([a, b], -1),
                                                       table[end_slots]))
            # the ends' blocks; the other rows refresh the scratch block, whose summary nothing reads
            blocks = torch.where(valid, torch.div(end_slots, offsets.shape[0], rounding_mode="floor"), layout[1])
            refresh_blocks_(table, blocks, offsets, layout)
        beta = torch.where(apply, update_beta(beta, far_count / stored, tolerance, eta), beta)
        k = torch.where(apply, k + 1.0, k)
        c_next = 1.0 + clip / (1.0 + anneal * k)
        c_max_t.copy_(torch.stack([c_next, 1.0 / c_next]).to(c_max_t.dtype))
        applied = applied + apply.to(torch.int64)
        scalars.append(torch.stack([values[0], values[1], values[2], *values[5:], beta_f[0], c_max_f[0]]))
    return applied, torch.stack([k, beta, far_count]), torch.stack(scalars)


def ends_first(truncated: Tensor, ends: int) -> Tensor:
    """The first ``ends`` rows of a minibatch with its truncated episode ends first: the rows where ``truncated``
    holds, in order, then the others, in order; ``torch.sort(~truncated, stable=True).indices[:ends]`` without the
    sort: a cumulative sum and one scatter where a stable sort of all 256 flags ran every step for 16 rows
    (docs/benchmarks.md, "The ends without a sort").

    Row ``i`` goes to place ``c_i - 1`` if it is an end (``c_i``: the ends up to and including it), else to
    ``n + i - c_i`` (``n``: all the ends; ``i - c_i``: the other rows before it): a permutation, inverted by one
    scatter with no repeated index."""
    row = torch.arange(truncated.shape[0], device=truncated.device)
    before = torch.cumsum(truncated.to(torch.int64), 0)
    place = torch.where(truncated, before - 1, before[-1] + row - before)
    return torch.empty_like(row).scatter_(0, place, row)[:ends]


class FusedVRACERStep:
    """V-RACER + ReF-ER gradient steps of a single run, ``k`` at a time in one compiled graph.

    Args:
        loss: the run's :class:`~navrl.vracer.loss.VRACERLoss` (one network, on the memory's device).
        buffer: its :class:`~navrl.vracer.replay.ReFERReplayBuffer`.
        optimizer: its ``torch.optim.Adam`` over exactly the network's parameters (one group; no weight decay,
            amsgrad, maximize); its state tensors are updated in place, so its ``state_dict`` stays the checkpoint.
        compile: ``torch.compile`` the graph (False: the same function run eagerly, for tests).
        steps_per_graph: ``k`` of the graph that takes several steps (a second graph takes one: for the steps
            before a periodic pass of the memory, which runs on the host between graphs, and for the rest of a
            batch's steps).
        cpp_wrapper: compile the graph's host code (the calls of its kernels and matrix products, its buffer
            allocations) to C++ as well as its kernels (inductor's ``cpp_wrapper``).  Inductor's default Python
            host code for this graph is ~100 calls and ~400 allocations a step: ~0.44 ms of a ~2 ms step under
            the profiler (one thread), which the C++ host code removes (`benchmarks/bench_vracer_step.py` times
            both).  Its first compilation takes as long (104 against 105 s with a cold cache, measured).
        ends_per_step: how many rows of a minibatch the graph refreshes ``V(s_T)`` on: its sampled truncated
            episode ends (a timed-out episode's last step), then rows whose writes change nothing.  A memory holds
            at most one such end in ``max_episode_steps`` steps (400 in this task: under 0.64 a minibatch of 256
            on average), so 16 leaves essentially no minibatch out; one that has more (checked on the host before
            every graph) is taken by a second graph that refreshes every row, compiled when first needed.  The eager
            step refreshes exactly the ends; refreshing every row (what the graph did until 2026-12-23) takes three of
            the step's eleven matrix products and ~1.14× the step's time (`benchmarks/bench_fused_ends.py`).

    `steps` returns ``(applied, out)``: how many of the asked steps were applied (fewer: the next one was not
    finite, and nothing of it or after it was applied, memory included) and the scalars of the last applied step
    (of the failed one, if any) under ``VRACERLoss``'s output keys.
    """

    #: the scalars each step returns, in the graph's order
    OUT_KEYS = ("loss_policy", "loss_value", "loss_kl", "importance_weight", "far_fraction", "kl", "value_error",
                "policy_scale", "beta", "c_max")

    def __init__(self, loss: VRACERLoss, buffer: ReFERReplayBuffer, optimizer: torch.optim.Optimizer,
                 compile: bool = True, steps_per_graph: int = 4, cpp_wrapper: bool = True, ends_per_step: int = 16):
        if loss.stack is not None:
            raise ValueError("FusedVRACERStep is a single run's step; stacked runs step with StackedVRACER")
        if not isinstance(optimizer, torch.optim.Adam) or len(optimizer.param_groups) != 1:
            raise ValueError("FusedVRACERStep runs torch.optim.Adam's update: give it an Adam with one parameter "
                             "group (or use the eager step)")
        group = optimizer.param_groups[0]
        unsupported = [k for k in ("amsgrad", "maximize") if group.get(k)] + (
            ["weight_decay"] if group.get("weight_decay") else [])
        if unsupported:
            raise ValueError(f"FusedVRACERStep runs plain Adam; this one sets {', '.join(unsupported)}: use the "
                             "eager step")
        if not isinstance(buffer.sampler, DistinctUniformSampler):
            raise ValueError("FusedVRACERStep gathers without bound checks, which only the memory's own "
                             f"DistinctUniformSampler guarantees safe; this memory samples with "
                             f"{type(buffer.sampler).__name__}: use the eager step")
        if steps_per_graph < 1:
            raise ValueError(f"steps_per_graph must be at least 1, got {steps_per_graph}")
        if ends_per_step < 1:
            raise ValueError(f"ends_per_step must be at least 1, got {ends_per_step}")
        self.net = loss.actor_critic
        names = {id(p): n for n, p in self.net.named_parameters()}
        if {id(p) for p in group["params"]} != set(names) or len(group["params"]) != len(names):
            raise ValueError("the optimizer must hold exactly the loss network's parameters")
        self.loss, self.buffer, self.optimizer = loss, buffer, optimizer
        self.steps_per_graph = int(steps_per_graph)
        self._named = [(names[id(p)], p) for p in group["params"]]
        # the graph's views of the network, made once (a step reads and writes the same tensors every call):
        # detached aliases of the parameters (Adam's update lands in them) and the buffers, by module and name
        self._params = {name: p.detach() for name, p in self._named}
        self._buffer_owners = [(name, *_owner(self.net, name)) for name, _ in self.net.named_buffers()]
        self._adam: tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Tensor]] | None = None
        self.ends_per_step = min(int(ends_per_step), buffer.batch_size)
        # one graph per `ends` (its guards do not check constants): the usual one, and one for every row
        self._graphs: dict[int, object] = {}
        self._compile, self._cpp_wrapper = compile, cpp_wrapper
        self._constants: tuple | None = None

    def _state(self) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Tensor]]:
        """Adam's state tensors (created as torch's Adam creates them on its first step); the same dicts while
        the optimizer holds the same tensors (``load_state_dict`` replaces them)."""
        if self._adam is not None:
            name, p = self._named[0]
            if self.optimizer.state[p].get("exp_avg") is self._adam[0][name]:
                return self._adam
        m, v, t = {}, {}, {}
        for name, p in self._named:
            state = self.optimizer.state[p]
            if not state:
                state["step"] = torch.tensor(0.0, dtype=torch.float32)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            m[name], v[name], t[name] = state["exp_avg"], state["exp_avg_sq"], state["step"]
        self._adam = m, v, t
        return m, v, t

    def _graph(self, ends: int):
        """The graph that refreshes ``V(s_T)`` on ``ends`` rows a minibatch (compiled on first use)."""
        graph = self._graphs.get(ends)
        if graph is None:
            graph = self._graphs[ends] = _own_compiled_graph(self._cpp_wrapper) if self._compile else fused_steps_graph
        return graph

    def _ends(self, slots: Tensor) -> int:
        """``ends_per_step``, or the whole minibatch if a minibatch of ``slots`` ``[k, B]`` holds more truncated
        episode ends than that."""
        most = int(self.buffer.storage.truncated_ends(slots).sum(-1).max())
        return self.ends_per_step if most <= self.ends_per_step else slots.shape[-1]

    def _buffers(self) -> dict[str, Tensor]:
        """The network's buffers by name (read from their modules: a buffer reassigned there is seen)."""
        return {name: getattr(module, attr) for name, module, attr in self._buffer_owners}

    def _fixed(self, storage, group: dict, settings: tuple) -> tuple:
        """What the graph was compiled for besides tensors; its guards do not check it (see `_own_compiled_graph`),
        so this does, on every call."""
        c = storage.columns
        constants = (storage.recurrence.identity, tuple(c[k] for k in ("observation", "action", "loc", "scale")),
                     storage.obs_shape, self.loss.kl_direction, tuple(group["betas"]), float(group["eps"]),
                     storage.value_fn is not None, tuple(x for x in settings if not isinstance(x, Tensor)),
                     self.loss.penalty)
        if self._constants is None:
            self._constants = constants
        elif constants != self._constants:
            raise RuntimeError("the memory's layout or the optimizer's betas/eps changed after the fused step was "
                               f"compiled ({self._constants} -> {constants}): build a new trainer")
        return constants

    def block(self, remaining: int) -> int:
        """How many of ``remaining`` owed steps the next graph takes: ``steps_per_graph`` unless fewer remain or a
        periodic pass of the memory (every ``far_recount_interval`` / ``full_recompute_interval`` steps) falls
        before the last of them; else 1."""
        k, done = self.steps_per_graph, self.buffer.gradient_steps
        if k == 1 or remaining < k:
            return 1
        for interval in (self.buffer.far_recount_interval, self.buffer.full_recompute_interval):
            if (done // interval + 1) * interval < done + k:
                return 1
        return k

    def steps(self, k: int, base_lr: float, lr_anneal: float) -> tuple[int, dict[str, Tensor]]:
        """Take ``k`` gradient steps (`block` says how many may go together) with the learning rate
        ``base_lr / (1 + lr_anneal * step)``."""
        buffer = self.buffer
        buffer.start_training()
        storage = buffer.storage
        # the sampler's k draws (as k calls of its `sample` would make them), mapped to ring slots in one call
        slots = storage.live_slots(torch.stack([buffer.sampler.draw(storage, buffer.batch_size) for _ in range(k)]))
        group = self.optimizer.param_groups[0]
        memory, settings = storage.replay_update_inputs()
        identity, columns, obs_shape, kl_direction, betas, eps, refresh = self._fixed(storage, group, settings)[:7]
        schedule = buffer.schedule
        state = torch.tensor([schedule.step, schedule.beta, storage.far_count, len(storage)], dtype=torch.float64)
        hyper = torch.tensor([base_lr, lr_anneal, schedule.clip, schedule.anneal, schedule.tolerance, schedule.eta],
                             dtype=torch.float64)
        m, v, t = self._state()
        ends = self._ends(slots) if refresh else 0
        applied, after, scalars = self._graph(ends)(
            self.net, self._params, self._buffers(), m, v, t, slots, state, hyper, memory,
            storage.final_value_inputs() if refresh else None, storage.recurrence.follow, identity, settings,
            columns, obs_shape, kl_direction, betas, eps, ends, self.loss.penalty)
        applied = int(applied)
        last = min(applied, k - 1)  # the last applied step, or the one that failed
        out = dict(zip(self.OUT_KEYS, scalars[last].unbind(), strict=True))
        if applied:
            step_count, beta, far_count = after.tolist()
            schedule.step, schedule.beta = int(step_count), float(beta)
            storage.set_far_count(int(far_count))
            storage.c_max = schedule.c_max
        # the learning rate of the last step tried, applied or not, as the eager steps leave it
        lr = annealed(base_lr, schedule.step - (1 if applied == k else 0), lr_anneal)
        if isinstance(group["lr"], Tensor):
            group["lr"].fill_(lr)
        else:
            group["lr"] = lr
        if applied and schedule.step % buffer.full_recompute_interval == 0:  # the periodic passes, as after an
            buffer.refresh_statistics()                                        # eager step
        elif applied and schedule.step % buffer.far_recount_interval == 0:
            storage.recount_far()
        return applied, out


def _owner(net: torch.nn.Module, name: str) -> tuple[torch.nn.Module, str]:
    """The submodule of `net` that holds buffer ``name`` (dotted), and the buffer's name there."""
    path, _, attr = name.rpartition(".")
    return (net.get_submodule(path) if path else net), attr


def _own_compiled_graph(cpp_wrapper: bool = True):
    """`fused_steps_graph` compiled for one `FusedVRACERStep`, with guards on its tensor arguments only.

    Why: the graph takes ~40 tensors, a module and a dozen constants; checking all of dynamo's guards before every
    call cost ~0.5 ms of a ~1.9 ms step (measured, loaded 2-core machine), more than the loss's arithmetic.  The
    tensor guards (shape, dtype, device, strides) stay; the rest (the module's structure, the memory's layout, the
    optimizer's constants) is fixed for the life of one step object and checked by `FusedVRACERStep._fixed`.
    Dynamo keeps compiled graphs per code object, so each step object compiles its own copy of the function: two
    trainers with different networks can never share a graph whose module guards were dropped."""
    code = fused_steps_graph.__code__.replace()  # a new code object: its own dynamo cache
    copy = types.FunctionType(code, fused_steps_graph.__globals__, fused_steps_graph.__name__,
                              fused_steps_graph.__defaults__, fused_steps_graph.__closure__)
    options = {"assert_indirect_indexing": False,  # the sampler's slots are in range (as the eager gather's)
               "guard_filter_fn": torch.compiler.keep_tensor_guards_unsafe,
               "cpp_wrapper": cpp_wrapper}  # the host code in C++ too (see FusedVRACERStep)
    return torch.compile(copy, dynamic=False, options=options)
