"""V-RACER (RACER with a zero advantage head) surrogate loss as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from navrl.vracer.networks import ActorCriticNet
from navrl.vracer.refer import vracer_terms

__all__ = ["VRACERLoss"]


def _vracer_core(
    net: ActorCriticNet,
    observation: Tensor,
    action: Tensor,
    behavior_loc: Tensor,
    behavior_scale: Tensor,
    retrace_target: Tensor,
    beta: Tensor,
    c_max: Tensor,
    kl_direction: str,
) -> tuple[Tensor, ...]:
    """Forward + batch-mean surrogate; one function so that ``torch.compile`` can fuse it end to end."""
    loc, scale, value = net(observation)
    value = value.squeeze(-1)
    t = vracer_terms(value, loc, scale, action, behavior_loc, behavior_scale, retrace_target, beta, c_max,
                     kl_direction)
    return (
        t["policy"].mean(),
        t["value"].mean(),
        t["kl"].mean(),
        t["importance_weight"],
        value.detach(),
        t["importance_weight"].mean(),
        1.0 - t["near"].mean(),
        t["divergence"].mean(),
        t["error"].square().mean(),
        scale.detach().mean(),
    )


class VRACERLoss(LossModule):
    """V-RACER with ReF-ER: off-policy policy gradient with Retrace value targets, far-policy skipping (Rule 1)
    and a ``beta``-weighted KL trust region towards the replayed behaviour (Rule 2).

    Reads per sample (keys configurable with :meth:`set_keys`): ``observation``, ``action``, the behaviour
    ``loc``/``scale`` (mu), ``retrace_target``, ``beta`` and ``c_max`` (the ReF-ER buffer writes the last three).
    Returns ``loss_policy``, ``loss_value``, ``loss_kl`` (sum them for the gradient) and diagnostics
    ``importance_weight`` (mean rho), ``far_fraction`` (of this batch), ``beta``, ``c_max``, ``kl``,
    ``value_error`` (mean (Q_ret - V)^2) and ``policy_scale`` (mean sigma).  Writes the new per-sample
    ``importance_weight`` and ``state_value`` into the input so that the buffer can store them.

    Args:
        actor_critic: the :class:`~navrl.vracer.networks.ActorCriticNet` (the same module the actor wraps).
        kl_direction: ``"behavior_current"`` (paper, ``D_KL(mu || pi)``, default) or ``"current_behavior"``
            (smarties, ``D_KL(pi || mu)``).
        compile: compile network forward + surrogate with ``torch.compile`` (fewer, fused ops).
    """

    @dataclass
    class _AcceptedKeys:
        observation: NestedKey = "observation"
        action: NestedKey = "action"
        loc: NestedKey = "loc"
        scale: NestedKey = "scale"
        retrace_target: NestedKey = "retrace_target"
        beta: NestedKey = "refer_beta"
        c_max: NestedKey = "refer_c_max"
        importance_weight: NestedKey = "importance_weight"
        state_value: NestedKey = "state_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _OUT_KEYS = ("loss_policy", "loss_value", "loss_kl", "importance_weight", "far_fraction", "beta", "c_max", "kl",
                 "value_error", "policy_scale")

    def __init__(self, actor_critic: ActorCriticNet, *, kl_direction: str = "behavior_current", compile: bool = False):
        super().__init__()
        if kl_direction not in ("behavior_current", "current_behavior"):
            raise ValueError(f"unknown kl_direction {kl_direction!r}")
        self.actor_critic = actor_critic
        # a plain list, so that the parameter is not registered twice; it is the same object after .to(device)
        self._device_probe = [next(actor_critic.parameters())]
        self.kl_direction = kl_direction
        self._core = torch.compile(_vracer_core, dynamic=False) if compile else _vracer_core

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.observation, k.action, k.loc, k.scale, k.retrace_target, k.beta, k.c_max]

    @property
    def out_keys(self) -> list[NestedKey]:
        return list(self._OUT_KEYS)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # targets come from the replay memory, there is no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        inputs = [tensordict.get(key) for key in (k.observation, k.action, k.loc, k.scale, k.retrace_target, k.beta,
                                                   k.c_max)]
        device = self._device_probe[0].device
        if inputs[0].device != device:  # e.g. a CPU replay memory feeding a network on an accelerator
            inputs = [x.to(device, non_blocking=True) for x in inputs]
        out = self._core(self.actor_critic, *inputs, self.kl_direction)
        policy, value, kl, rho, state_value, rho_mean, far, divergence, error, sigma = out
        tensordict.set(k.importance_weight, rho)
        tensordict.set(k.state_value, state_value)
        return TensorDict(
            {
                "loss_policy": policy,
                "loss_value": value,
                "loss_kl": kl,
                "importance_weight": rho_mean,
                "far_fraction": far,
                "beta": inputs[5][0],
                "c_max": inputs[6][0],
                "kl": divergence,
                "value_error": error,
                "policy_scale": sigma,
            },
            batch_size=[],
        )

    @torch.no_grad()
    def state_values(self, observation: Tensor) -> Tensor:
        """``V_w(s)`` for a batch of raw observations (no grad), e.g. for bootstrapping truncated episodes."""
        return self.actor_critic(observation)[2].squeeze(-1)
