"""K independent Adam optimisers over stacked parameters, stepped by torch's fused Adam kernel in one call.

Why not ``torch.optim.Adam`` on the stacked tensors: it keeps one step count per tensor, so every run would share
its bias correction and learning rate, and a run that skips a step (still warming up, or frozen at its episode
budget) would still move.  Here every run ``k`` owns slice ``k`` of the moments and its own step counts; a step
hands the fused kernel the slices of the runs that step, grouped by learning rate (``lr / (1 + A k)`` depends on
each run's gradient-step count, so runs in lockstep form one group).  The kernel is the one
``torch.optim.Adam(fused=True)`` uses, so run ``k``'s update is bit-for-bit that of its own optimiser.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.optim.adam import adam

__all__ = ["StackedAdam"]


class StackedAdam:
    """Adam for ``K`` runs whose parameters are the leading dim of ``params`` (defaults: ``torch.optim.Adam``'s).

    Args:
        params: stacked leaf tensors ``[K, ...]`` (gradients in ``.grad``).
        lr: the base learning rate (the caller passes each step's annealed rates).
        betas, eps, weight_decay: as ``torch.optim.Adam``; None takes torch's defaults at run time.
        fused: torch's fused kernel (what the single runs use); False: its ``foreach`` implementation (for
            benchmarks; equal up to rounding).
    """

    def __init__(self, params: Sequence[Tensor], lr: float, betas: tuple[float, float] | None = None,
                 eps: float | None = None, weight_decay: float | None = None, fused: bool = True):
        self.params = list(params)
        self.fused = bool(fused)
        self.runs = int(self.params[0].shape[0])
        given = {"betas": betas, "eps": eps, "weight_decay": weight_decay}
        reference = torch.optim.Adam([torch.zeros(1)], lr=lr, fused=True).defaults  # torch's defaults, not copies
        self.defaults = {**reference, **{k: v for k, v in given.items() if v is not None}, "lr": float(lr)}
        if self.defaults["amsgrad"] or self.defaults["maximize"] or self.defaults.get("decoupled_weight_decay"):
            raise ValueError("StackedAdam implements plain Adam (no amsgrad, maximize or decoupled weight decay)")
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in self.params]
        # fused Adam's step counts are float32 tensors on the parameter's device, one per (run, tensor)
        self.steps = torch.zeros(self.runs, len(self.params), dtype=torch.float32, device=self.params[0].device)
        self.lr = [float(lr)] * self.runs  # the rate each run's last step used (its optimiser's param_groups lr)
        with torch.no_grad():
            self._p = [[p.detach()[k] for p in self.params] for k in range(self.runs)]
        self._m = [[m[k] for m in self.exp_avg] for k in range(self.runs)]
        self._v = [[v[k] for v in self.exp_avg_sq] for k in range(self.runs)]
        self._s = [[self.steps[k, j] for j in range(len(self.params))] for k in range(self.runs)]
        self._grads: list[Tensor | None] = [None] * len(self.params)
        self._g: list[list[Tensor]] = []

    def zero_grad(self) -> None:
        """Zero the stacked gradients in place (their per-run views stay valid, no reallocation per step)."""
        for p in self.params:
            if p.grad is not None:
                p.grad.zero_()

    def _grad_views(self) -> list[list[Tensor]]:
        if any(p.grad is not g for p, g in zip(self.params, self._grads, strict=True)):
            self._grads = [p.grad for p in self.params]
            if any(g is None for g in self._grads):
                raise RuntimeError("backward() before StackedAdam.step(): a stacked parameter has no gradient")
            self._g = [[g[k] for g in self._grads] for k in range(self.runs)]
        return self._g

    @torch.no_grad()
    def step(self, runs: Sequence[int], lrs: Sequence[float]) -> None:
        """One Adam step of each run in ``runs`` with its learning rate in ``lrs``; other runs stay untouched."""
        grads = self._grad_views()
        groups: dict[float, list[int]] = {}
        for k, lr in zip(runs, lrs, strict=True):
            groups.setdefault(float(lr), []).append(int(k))
            self.lr[int(k)] = float(lr)
        d = self.defaults
        beta1, beta2 = d["betas"]
        for lr, ks in groups.items():
            pick = lambda views, ks=ks: [t for k in ks for t in views[k]]  # noqa: E731
            adam(pick(self._p), pick(grads), pick(self._m), pick(self._v), [], pick(self._s), fused=self.fused,
                 foreach=not self.fused, amsgrad=False, beta1=beta1, beta2=beta2, lr=lr,
                 weight_decay=d["weight_decay"], eps=d["eps"], maximize=False)

    # -- one run's state in torch.optim.Adam's format (checkpoints a single run can resume from) ------------
    def run_state_dict(self, run: int) -> dict:
        """Run ``run``'s state as ``torch.optim.Adam(net.parameters(), fused=True).state_dict()`` would give it."""
        steps = self.steps[run]
        state = {} if not bool((steps > 0).any()) else {
            j: {"step": steps[j].clone(), "exp_avg": self.exp_avg[j][run].clone(),
                "exp_avg_sq": self.exp_avg_sq[j][run].clone()} for j in range(len(self.params))}
        group = {**self.defaults, "lr": self.lr[run], "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    @torch.no_grad()
    def load_run_state_dict(self, run: int, state: dict) -> None:
        """Load a ``torch.optim.Adam`` state dict (of a network of this architecture) into run ``run``."""
        group = state["param_groups"][0]
        if len(state["param_groups"]) != 1 or len(group["params"]) != len(self.params):
            raise ValueError("the optimiser state does not match the stacked network's parameters")
        self.lr[run] = float(group["lr"])
        for j, pid in enumerate(group["params"]):
            s = state["state"].get(pid, state["state"].get(str(pid)))
            if s is None:
                self.steps[run, j] = 0.0
                self.exp_avg[j][run].zero_()
                self.exp_avg_sq[j][run].zero_()
            else:
                self.steps[run, j] = float(s["step"])
                self.exp_avg[j][run].copy_(s["exp_avg"])
                self.exp_avg_sq[j][run].copy_(s["exp_avg_sq"])
