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

then the eager step's host-side rest (the far count, ``ReFERReplayBuffer.finish_replay_update``: V(s_T) of sampled
truncated ends, beta, c_max, the periodic passes).  Nothing of the algorithm changes: the same slots (the
sampler's own draw), the same surrogate (:func:`~navrl.vracer.loss.vracer_core`), the same Adam update and state
(the ``torch.optim.Adam`` object keeps ``exp_avg``/``exp_avg_sq``/``step``, so checkpoints are unchanged), the same
ReF-ER updates (:func:`~navrl.vracer.episode_storage.update_replayed_slots`).  The results equal the eager step's to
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

from navrl.vracer.episode_storage import gather_minibatch, update_replayed_slots
from navrl.vracer.loss import CORE_KEYS, VRACERLoss, vracer_core
from navrl.vracer.replay import ReFERReplayBuffer

__all__ = ["FusedVRACERStep", "adam_update_", "fused_step_graph"]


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


def fused_step_graph(net: torch.nn.Module, params: dict[str, Tensor], buffers: dict[str, Tensor],
                     exp_avg: dict[str, Tensor], exp_avg_sq: dict[str, Tensor], step: dict[str, Tensor], lr: Tensor,
                     slots: Tensor, beta: Tensor, c_max: Tensor, memory: tuple[Tensor, ...], follow: Tensor,
                     identity: int, settings: tuple, columns: tuple[tuple[int, int], ...], obs_shape: tuple[int, ...],
                     kl_direction: str, betas: tuple[float, float], eps: float
                     ) -> tuple[Tensor, tuple[Tensor, ...], Tensor, Tensor]:
    """Gather, V-RACER loss, gradient, finite check, masked Adam and masked memory update: the body
    :class:`FusedVRACERStep` compiles.

    ``memory`` and ``settings``: `EpisodeStorage.replay_update_inputs` (``memory`` = rows, replay fields, flags and
    the Retrace table, written in place); ``follow``/``identity``: the Retrace query's; ``columns``: the row's
    (start, end) of observation, action, loc and scale; ``obs_shape`` the observation's shape (rows hold it flat).
    Returns the finite flag, :func:`~navrl.vracer.loss.vracer_core`'s outputs (losses, per-sample ``rho`` and ``V``,
    diagnostics), and :func:`~navrl.vracer.episode_storage.update_replayed_slots`' far-count change and truncated
    ends (0 and none when the step was not finite)."""
    replay, rows, row_flags, table = memory
    offsets = settings[3]
    batch, targets = gather_minibatch(rows, table, slots, offsets, follow, identity)
    observation, action, loc, scale = (batch[:, lo:hi] for lo, hi in columns)
    observation = observation.reshape(observation.shape[0], *obs_shape)

    def forward(p: dict[str, Tensor], b: dict[str, Tensor], obs: Tensor):
        return functional_call(net, {**p, **b}, (obs,))

    def total(p: dict[str, Tensor]) -> tuple[Tensor, tuple[Tensor, ...]]:
        values = vracer_core(forward, p, buffers, observation, action, loc, scale, targets, beta, c_max,
                             kl_direction)
        return values[0] + values[1] + values[2], values

    grads, (loss, values) = grad_and_value(total, has_aux=True)(params)
    finite = torch.isfinite(torch.stack([loss, *(g.sum() for g in grads.values())]).sum())
    adam_update_(params, grads, exp_avg, exp_avg_sq, step, lr, betas[0], betas[1], eps, finite)
    far_delta, truncated = update_replayed_slots(replay, rows, row_flags, table, slots, values[3], values[4],
                                                 targets, *settings, apply=finite)
    return finite, values, far_delta, truncated


class FusedVRACERStep:
    """One V-RACER + ReF-ER gradient step of a single run with everything from the gather to Adam in one graph.

    Args:
        loss: the run's :class:`~navrl.vracer.loss.VRACERLoss` (one network, on the memory's device).
        buffer: its :class:`~navrl.vracer.replay.ReFERReplayBuffer`.
        optimizer: its ``torch.optim.Adam`` over exactly the network's parameters (one group; no weight decay,
            amsgrad, maximize); its state tensors are updated in place, so its ``state_dict`` stays the checkpoint.
        compile: ``torch.compile`` the graph (False: the same function run eagerly, for tests).

    ``step(lr)`` returns ``(finite, out)``: whether the loss and gradients were finite (if not, nothing was
    applied and the memory is untouched) and the step's losses and diagnostics (``VRACERLoss``'s output keys).
    """

    def __init__(self, loss: VRACERLoss, buffer: ReFERReplayBuffer, optimizer: torch.optim.Optimizer,
                 compile: bool = True):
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
        self.net = loss.actor_critic
        names = {id(p): n for n, p in self.net.named_parameters()}
        if {id(p) for p in group["params"]} != set(names) or len(group["params"]) != len(names):
            raise ValueError("the optimizer must hold exactly the loss network's parameters")
        self.loss, self.buffer, self.optimizer = loss, buffer, optimizer
        self._named = [(names[id(p)], p) for p in group["params"]]
        self._lr = torch.tensor(float(group["lr"]) if not isinstance(group["lr"], Tensor) else group["lr"].item())
        self._graph = _own_compiled_graph() if compile else fused_step_graph
        self._constants: tuple | None = None

    def _state(self) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Tensor]]:
        """Adam's state tensors (created as torch's Adam creates them on its first step)."""
        m, v, t = {}, {}, {}
        for name, p in self._named:
            state = self.optimizer.state[p]
            if not state:
                state["step"] = torch.tensor(0.0, dtype=torch.float32)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            m[name], v[name], t[name] = state["exp_avg"], state["exp_avg_sq"], state["step"]
        return m, v, t

    def _fixed(self, storage, group: dict) -> tuple:
        """What the graph was compiled for besides tensors; its guards do not check it (see `_own_compiled_graph`),
        so this does, on every step."""
        c = storage.columns
        settings = storage.replay_update_inputs()[1]
        constants = (storage.recurrence.identity, tuple(c[k] for k in ("observation", "action", "loc", "scale")),
                     storage.obs_shape, self.loss.kl_direction, tuple(group["betas"]), float(group["eps"]),
                     tuple(x for x in settings if not isinstance(x, Tensor)))
        if self._constants is None:
            self._constants = constants
        elif constants != self._constants:
            raise RuntimeError("the memory's layout or the optimizer's betas/eps changed after the fused step was "
                               f"compiled ({self._constants} -> {constants}): build a new trainer")
        return constants

    def step(self, lr: float) -> tuple[bool, dict[str, Tensor]]:
        buffer = self.buffer
        buffer.start_training()
        storage = buffer.storage
        slots, _ = buffer.sampler.sample(storage, buffer.batch_size)  # the eager step's draw
        group = self.optimizer.param_groups[0]
        identity, columns, obs_shape, kl_direction, betas, eps = self._fixed(storage, group)[:6]
        if isinstance(group["lr"], Tensor):
            group["lr"].fill_(lr)
        else:
            group["lr"] = lr
        self._lr.fill_(lr)
        schedule = buffer.schedule
        beta = torch.tensor([schedule.beta])
        c_max = torch.tensor([schedule.c_max])
        memory, settings = storage.replay_update_inputs()
        params = {name: p.detach() for name, p in self._named}  # aliases: the update lands in the parameters
        buffers = dict(self.net.named_buffers())
        m, v, t = self._state()
        finite, values, far_delta, truncated = self._graph(
            self.net, params, buffers, m, v, t, self._lr, slots, beta, c_max, memory, storage.recurrence.follow,
            identity, settings, columns, obs_shape, kl_direction, betas, eps)
        out = {key: value for key, value in zip(CORE_KEYS, values, strict=True) if key not in ("rho", "state_value")}
        out["beta"], out["c_max"] = beta[0], c_max[0]
        if not bool(finite):
            return False, out
        buffer.finish_replay_update(storage.replay_written(slots, far_delta, truncated))
        return True, out


def _own_compiled_graph():
    """`fused_step_graph` compiled for one `FusedVRACERStep`, with guards on its tensor arguments only.

    Why: the graph takes ~40 tensors, a module and a dozen constants; checking all of dynamo's guards before every
    call cost ~0.5 ms of a ~1.9 ms step (measured, loaded 2-core machine), more than the loss's arithmetic.  The
    tensor guards (shape, dtype, device, strides) stay; the rest (the module's structure, the memory's layout, the
    optimizer's constants) is fixed for the life of one step object and checked by `FusedVRACERStep._fixed`.
    Dynamo keeps compiled graphs per code object, so each step object compiles its own copy of the function: two
    trainers with different networks can never share a graph whose module guards were dropped."""
    code = fused_step_graph.__code__.replace()  # a new code object: its own dynamo cache
    copy = types.FunctionType(code, fused_step_graph.__globals__, fused_step_graph.__name__,
                              fused_step_graph.__defaults__, fused_step_graph.__closure__)
    options = {"assert_indirect_indexing": False,  # the sampler's slots are in range (as the eager gather's)
               "guard_filter_fn": torch.compiler.keep_tensor_guards_unsafe}
    return torch.compile(copy, dynamic=False, options=options)
