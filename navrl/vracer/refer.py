"""ReF-ER and V-RACER math as pure functions that broadcast over leading dims (steps, batches, stacked seeds).

Nothing here holds state except :class:`ReFERSchedule`, the small counter object that a replay buffer owns
(``k``, ``beta``) and that checkpoints as plain python scalars.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "LOG_RHO_CLIP",
    "PENALTIES",
    "ReFERSchedule",
    "annealed",
    "c_max_schedule",
    "far_policy_mask",
    "gaussian_kl",
    "gaussian_log_density",
    "log_importance_weight",
    "update_beta",
    "vracer_terms",
]

LOG_RHO_CLIP = 7.0  # log rho is clipped to [-7, 7] (spec: "computed in log space")
#: how ``beta`` weighs the trust-region term: ``(1 - beta)`` (the ReF-ER paper) or ``(1 - beta) / beta`` (smarties
#: from 2020-03-06, f04c4e8 on: ``Utils/FunctionUtilities.h`` penalizeReFER)
PENALTIES = ("paper", "smarties")


def annealed(value: float, step: int | Tensor, anneal: float) -> float | Tensor:
    """``value / (1 + anneal * step)``: the paper's schedule for the learning rate and for ``C`` in ``c_max``."""
    return value / (1.0 + anneal * step)


def c_max_schedule(step: int | Tensor, clip: float = 4.0, anneal: float = 5e-7) -> float | Tensor:
    """ReF-ER's trust region ``c_max(k) = 1 + C / (1 + A k)`` at gradient step ``k``."""
    return 1.0 + annealed(clip, step, anneal)


def far_policy_mask(importance_weight: Tensor, c_max: float | Tensor) -> Tensor:
    """Rule 1: True where ``rho > c_max`` or ``rho < 1 / c_max`` (``c_max`` broadcasts, e.g. ``[K, 1]`` per seed)."""
    c_max = torch.as_tensor(c_max, dtype=importance_weight.dtype, device=importance_weight.device)
    return (importance_weight > c_max) | (importance_weight < 1.0 / c_max)


def update_beta(
    beta: float | Tensor, far_fraction: float | Tensor, tolerance: float = 0.1, eta: float = 1e-4
) -> float | Tensor:
    """Rule 2's penalty weight: ``beta <- (1 - eta) beta`` if ``far_fraction > tolerance`` else ``+ eta`` on top.

    The fixed point moves towards 0 while too much of the memory is far-policy and towards 1 otherwise.
    """
    if isinstance(beta, Tensor) or isinstance(far_fraction, Tensor):
        near_enough = torch.as_tensor(far_fraction <= tolerance)
        return (1.0 - eta) * beta + eta * near_enough.to(torch.as_tensor(beta).dtype)
    return (1.0 - eta) * beta + (eta if far_fraction <= tolerance else 0.0)


def gaussian_log_density(x: Tensor, loc: Tensor, scale: Tensor, constant: bool = True) -> Tensor:
    """Log density of a diagonal Gaussian, summed over the last (action) dim."""
    z = (x - loc) / scale
    out = (-0.5 * z * z - torch.log(scale)).sum(-1)
    if constant:
        out = out - 0.5 * math.log(2 * math.pi) * x.shape[-1]
    return out


def log_importance_weight(
    action: Tensor, loc: Tensor, scale: Tensor, behavior_loc: Tensor, behavior_scale: Tensor
) -> tuple[Tensor, Tensor]:
    """``(log pi(a|s), log rho)`` with ``log rho = log pi - log mu`` clipped to ``[-7, 7]``.

    Both densities are the plain Gaussian ones (the ±3 redraw of the exploration noise is ignored, as in
    smarties); the normalising constants cancel and are dropped.
    """
    log_pi = gaussian_log_density(action, loc, scale, constant=False)
    log_mu = gaussian_log_density(action, behavior_loc, behavior_scale, constant=False)
    return log_pi, (log_pi - log_mu).clamp(-LOG_RHO_CLIP, LOG_RHO_CLIP)


def gaussian_kl(loc_p: Tensor, scale_p: Tensor, loc_q: Tensor, scale_q: Tensor) -> Tensor:
    """``D_KL(p || q)`` of diagonal Gaussians, summed over the last dim."""
    ratio = scale_p / scale_q
    diff = (loc_p - loc_q) / scale_q
    return (0.5 * (ratio * ratio + diff * diff) - torch.log(ratio) - 0.5).sum(-1)


def vracer_terms(
    state_value: Tensor,
    loc: Tensor,
    scale: Tensor,
    action: Tensor,
    behavior_loc: Tensor,
    behavior_scale: Tensor,
    retrace_target: Tensor,
    beta: Tensor,
    c_max: Tensor,
    kl_direction: str = "behavior_current",
    penalty: str = "paper",
) -> dict[str, Tensor]:
    """Per-sample V-RACER surrogate terms whose autograd gradients are the spec's per-sample rules.

    With ``A = Q_ret - V_w(s)`` and ``near = not far_policy_mask(rho, c_max)`` (``rho``, ``A``, ``beta`` held
    fixed):

    * ``policy = -beta * near * rho * A * log pi``        -> ascent ``beta rho A grad log pi``
    * ``value  = 0.5 * beta * near * rho_bar * (Q_ret - V)^2``  -> ascent ``beta rho_bar A grad V``
    * ``kl     = (1 - beta) * D_KL``                     -> descent on the trust-region penalty, always on

    ``penalty="smarties"`` weighs the penalty ``(1 - beta) / beta`` instead (smarties 2020: the RL gradient and the
    penalty's are combined as ``beta g + (1 - beta) / beta g_KL``), which with its initial ``beta = 1e-4`` starts at
    1e4 and grows without bound as ``beta`` falls while the memory is too far off-policy.

    ``kl_direction``: ``"behavior_current"`` is the paper's ``D_KL(mu || pi)``, ``"current_behavior"`` the
    smarties one ``D_KL(pi || mu)``.  Shapes: values/targets ``[...]``, Gaussians ``[..., action_dim]``,
    ``beta``/``c_max`` broadcastable to ``[...]``.
    """
    log_pi, log_rho = log_importance_weight(action, loc, scale, behavior_loc, behavior_scale)
    rho = torch.exp(log_rho.detach())
    log_c = torch.log(c_max)
    near = ((log_rho.detach() <= log_c) & (log_rho.detach() >= -log_c)).to(state_value.dtype)
    error = retrace_target - state_value
    advantage = error.detach()
    weight = beta * near
    if kl_direction == "behavior_current":
        kl = gaussian_kl(behavior_loc, behavior_scale, loc, scale)
    elif kl_direction == "current_behavior":
        kl = gaussian_kl(loc, scale, behavior_loc, behavior_scale)
    else:
        raise ValueError(f"kl_direction must be 'behavior_current' or 'current_behavior', got {kl_direction!r}")
    if penalty == "paper":
        kl_weight = 1.0 - beta
    elif penalty == "smarties":
        kl_weight = (1.0 - beta) / beta
    else:
        raise ValueError(f"penalty must be one of {PENALTIES}, got {penalty!r}")
    return {
        "policy": -(weight * rho * advantage) * log_pi,
        "value": 0.5 * weight * rho.clamp(max=1.0) * error * error,
        "kl": kl_weight * kl,
        "divergence": kl.detach(),
        "importance_weight": rho,
        "near": near,
        "error": advantage,
    }


@dataclass
class ReFERSchedule:
    """The ReF-ER counters a replay buffer owns: gradient step ``k``, penalty weight ``beta`` and ``c_max(k)``.

    Defaults are the paper-era values (C = 4, A = 5e-7, D = 0.1, eta = 1e-4).  ``beta`` starts at 1 (full RL
    gradient until the memory drifts off-policy); smarties starts it at 1e-4.
    """

    clip: float = 4.0  # C
    anneal: float = 5e-7  # A
    tolerance: float = 0.1  # D
    eta: float = 1e-4
    beta: float = 1.0
    step: int = 0

    @property
    def c_max(self) -> float:
        return float(c_max_schedule(self.step, self.clip, self.anneal))

    def advance(self, far_fraction: float) -> None:
        """After a gradient step: update ``beta`` from the memory's far-policy fraction, then ``k += 1``."""
        self.beta = float(update_beta(self.beta, far_fraction, self.tolerance, self.eta))
        self.step += 1

    def state_dict(self) -> dict:
        return {"clip": self.clip, "anneal": self.anneal, "tolerance": self.tolerance, "eta": self.eta,
                "beta": self.beta, "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        for name, value in state.items():
            setattr(self, name, type(getattr(self, name))(value))
