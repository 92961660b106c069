"""V-RACER (RACER with a zero advantage head) surrogate loss as a TorchRL ``LossModule``, for one network or K.

One loss serves a single run and a stack of runs: given one TensorDict module it evaluates a ``[B]`` minibatch;
given K modules (or a :class:`~navrl.vracer.stacked_net.StackedActorCritic`) it holds their parameters as stacked
``[K, ...]`` leaves and evaluates a ``[A, B]`` minibatch of ``A`` of the runs at once through ``torch.func.vmap``
over the unchanged network (the way TorchRL's ``SACLoss`` serves its Q-value ensemble).  Both go through the one
function :func:`vracer_core`, so slice ``k`` of a stacked evaluation is bit for bit run ``k`` evaluated alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from navrl.vracer.keys import SampleKeys
from navrl.vracer.refer import PENALTIES, vracer_terms
from navrl.vracer.stacked_net import StackedActorCritic

__all__ = ["CORE_KEYS", "VRACERLoss", "vracer_core"]

#: what :func:`vracer_core` returns, in order: the three losses (sum them for the gradient), the per-sample
#: ``rho`` and ``V`` the memory stores, then batch-mean diagnostics
CORE_KEYS = ("loss_policy", "loss_value", "loss_kl", "rho", "state_value", "importance_weight", "far_fraction",
             "kl", "value_error", "policy_scale")


_PER_SAMPLE = ("rho", "state_value")  # written into the minibatch, not returned


def vracer_core(
    forward,
    params: dict[str, Tensor] | None,
    buffers: dict[str, Tensor] | None,
    observation: Tensor,
    action: Tensor,
    behavior_loc: Tensor,
    behavior_scale: Tensor,
    retrace_target: Tensor,
    beta: Tensor,
    c_max: Tensor,
    kl_direction: str,
    penalty: str = "paper",
) -> tuple[Tensor, ...]:
    """Network forward + the V-RACER surrogate, averaged over the minibatch (the last batch dim).

    ``forward(observation)`` for one network (``params`` None), ``forward(params, buffers, observation)`` for
    stacked runs.  Shapes: ``[B, ...]`` inputs for one run, ``[A, B, ...]`` for ``A`` stacked runs; ``beta`` and
    ``c_max`` broadcast to ``[..., B]``.  Returns the values of :data:`CORE_KEYS`: means ``[]`` or ``[A]``, and
    ``rho``/``V`` per sample.  One function so that ``torch.compile`` fuses it end to end.
    """
    loc, scale, value = forward(observation) if params is None else forward(params, buffers, observation)
    value = value.squeeze(-1)
    t = vracer_terms(value, loc, scale, action, behavior_loc, behavior_scale, retrace_target, beta, c_max,
                     kl_direction, penalty)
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
        scale.detach().flatten(-2).mean(-1),
    )


class VRACERLoss(LossModule):
    """V-RACER with ReF-ER: off-policy policy gradient with Retrace value targets, far-policy skipping (Rule 1)
    and a ``beta``-weighted KL trust region towards the replayed behaviour (Rule 2).

    Reads per sample (keys: :class:`~navrl.vracer.keys.SampleKeys`, configurable with :meth:`set_keys`):
    ``observation``, ``action``, the behaviour ``loc``/``scale`` (mu), ``retrace_target``, ``beta`` and ``c_max``
    (the ReF-ER memory writes the last three).  Returns ``loss_policy``, ``loss_value``, ``loss_kl`` (sum them for
    the gradient) and diagnostics ``importance_weight`` (mean rho), ``far_fraction`` (of this batch), ``beta``,
    ``c_max``, ``kl``, ``value_error`` (mean (Q_ret - V)^2) and ``policy_scale`` (mean sigma).  Writes the new
    per-sample ``importance_weight`` and ``state_value`` into the input so that the memory can store them.

    Args:
        actor_critic: a TensorDict module writing ``loc``, ``scale``, ``state_value`` from the observation
            (``make_actor_critic(...).module``), or the bare network it wraps; or a sequence of K of them (or a
            ``StackedActorCritic``): stacked runs, evaluated ``[A, B]`` at a time (``forward(td, runs=...)``).
        kl_direction: ``"behavior_current"`` (paper, ``D_KL(mu || pi)``, default) or ``"current_behavior"``
            (smarties, ``D_KL(pi || mu)``).
        penalty: how ``beta`` weighs the KL term: ``"paper"`` ``(1 - beta)`` (default) or ``"smarties"``
            ``(1 - beta) / beta`` (`navrl.vracer.refer.vracer_terms`).
        compile: compile network forward + surrogate with ``torch.compile`` (fewer, fused ops).  Stacked: the
            first compiled call is an all-runs step, so that its static graph serves the common case; a later
            call with fewer runs compiles once more, dynamic in the number of runs.
    """

    @dataclass
    class _AcceptedKeys(SampleKeys):
        pass

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _OUT_KEYS = ("loss_policy", "loss_value", "loss_kl", "importance_weight", "far_fraction", "beta", "c_max", "kl",
                 "value_error", "policy_scale")

    def __init__(self, actor_critic: TensorDictModuleBase | nn.Module | Sequence | StackedActorCritic, *,
                 kl_direction: str = "behavior_current", penalty: str = "paper", compile: bool = False):
        super().__init__()
        if kl_direction not in ("behavior_current", "current_behavior"):
            raise ValueError(f"unknown kl_direction {kl_direction!r}")
        if penalty not in PENALTIES:
            raise ValueError(f"unknown penalty {penalty!r}: choose one of {PENALTIES}")
        self.kl_direction = kl_direction
        self.penalty = penalty
        if isinstance(actor_critic, Sequence):
            actor_critic = StackedActorCritic([_network(m) for m in actor_critic])
        if isinstance(actor_critic, StackedActorCritic):
            self.stack: StackedActorCritic | None = actor_critic  # leaves live in the stack, not in this module
            self.actor_critic = None
            probe = next(iter(actor_critic.params.values()))
        else:
            self.stack = None
            self.actor_critic = _network(actor_critic)
            probe = next(self.actor_critic.parameters())
        # a plain list, so that the parameter is not registered twice; it is the same object after .to(device)
        self._device_probe = [probe]
        self._eager = vracer_core
        self._compiled = torch.compile(vracer_core) if compile else None
        self._all_runs_seen = self.stack is None

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.observation, k.action, k.loc, k.scale, k.retrace_target, k.beta, k.c_max]

    @property
    def out_keys(self) -> list[NestedKey]:
        return list(self._OUT_KEYS)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # targets come from the replay memory, there is no value estimator

    def forward(self, tensordict: TensorDictBase, runs: Tensor | None = None) -> TensorDictBase:
        """The losses of one minibatch: ``[B]`` for one network, ``[A, B]`` for the stacked runs ``runs`` (a
        sorted index tensor; None: all K).  Stacked ``beta``/``c_max`` may be ``[A, 1]`` (one value per run)."""
        k = self.tensor_keys
        inputs = [tensordict.get(key) for key in self.in_keys]
        device = self._device_probe[0].device
        if inputs[0].device != device:  # e.g. a CPU replay memory feeding a network on an accelerator
            inputs = [x.to(device, non_blocking=True) for x in inputs]
        if self.stack is None:
            forward, params, buffers = self.actor_critic, None, None
        else:
            forward = self.stack.functional
            params, buffers = self.stack.select(runs)
            self._all_runs_seen |= runs is None
        core = self._compiled if self._compiled is not None and self._all_runs_seen else self._eager
        values = core(forward, params, buffers, *inputs, self.kl_direction, self.penalty)
        tensordict.set(k.importance_weight, values[3])
        tensordict.set(k.state_value, values[4])
        out = {key: value for key, value in zip(CORE_KEYS, values, strict=True) if key not in _PER_SAMPLE}
        out["beta"], out["c_max"] = inputs[5][..., 0], inputs[6][..., 0]  # one value per run
        return TensorDict(out, batch_size=values[0].shape)

    @torch.no_grad()
    def state_values(self, observation: Tensor) -> Tensor:
        """``V_w(s)`` for a batch of raw observations (no grad), e.g. for bootstrapping truncated episodes."""
        if self.stack is not None:
            raise RuntimeError("state_values of stacked runs: use each run's value view (StackedActorCritic.run_view)")
        return self.actor_critic(observation)[2].squeeze(-1)


def _network(module: TensorDictModuleBase | nn.Module) -> nn.Module:
    """The tensor network inside a TensorDict module (``observation -> (loc, scale, state_value)``)."""
    if isinstance(module, TensorDictModuleBase):
        if list(module.out_keys) != ["loc", "scale", "state_value"]:
            raise ValueError(f"VRACERLoss needs a module writing loc, scale, state_value; this one writes "
                             f"{module.out_keys} (use make_actor_critic(...).module)")
        return module.module
    return module
