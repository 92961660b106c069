"""K :class:`~navrl.vracer.networks.ActorCriticNet` of one architecture held as stacked ``[K, ...]`` tensors.

Why ``torch.func`` (``vmap`` over ``functional_call``) and not hand-written batched matmuls: the learner then runs
the very ``ActorCriticNet.forward`` a single run uses (no second copy of the architecture to keep in sync), and on
this CPU it lowers to the same batched GEMMs.  Measured (2 loaded cores, K = 15, forward + V-RACER loss +
backward + Adam, ``benchmarks/bench_multirun.py``): compiled, 9.6–10.7 ms per stacked step with ``vmap`` against
9.8–11.6 ms with explicit ``baddbmm`` layers, i.e. no consistent difference.  Each slice ``k`` of a
forward/backward is bit-for-bit the unbatched computation with MKL, which is what lets stacked runs equal separate
runs exactly.

Each run also gets *views*: an ``nn.Module`` that computes run ``k`` alone from slice ``k`` (what its collector
and its replay memory call), and an :class:`~navrl.vracer.networks.ObservationNormalizer` whose buffers are slice ``k``
of the stacked ones (so the run's memory moves them in place, as in a single run).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from functools import partial

import torch
from torch import Tensor, nn
from torch.func import functional_call, stack_module_state, vmap

from navrl.vracer.networks import ActorCriticNet, ObservationNormalizer

__all__ = ["RunView", "StackedActorCritic"]


def _call(template: nn.Module, params: dict[str, Tensor], buffers: dict[str, Tensor], observation: Tensor):
    return functional_call(template, (params, buffers), (observation,))


class RunView(nn.Module):
    """Run ``k`` of a :class:`StackedActorCritic` as a module ``observation -> (loc, scale, state_value)``.

    It holds no parameters of its own: it reads detached views of slice ``k``, so what it computes always uses the
    run's current weights (the stacked optimiser updates them in place) and a collector cannot copy or re-sync
    them behind the learner's back.  For acting and bootstrapping only (no gradient flows through it).
    """

    def __init__(self, stack: StackedActorCritic, run: int):
        super().__init__()
        self.run = int(run)
        self.obs_dim, self.action_dim = stack.obs_dim, stack.action_dim
        self._template = [stack.template]  # a list: not registered as a submodule
        self._params = {name: p.detach()[run] for name, p in stack.params.items()}
        self._buffers_k = {name: b[run] for name, b in stack.buffers.items()}

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return _call(self._template[0], self._params, self._buffers_k, observation)


class StackedActorCritic:
    """Stacked parameters (leaf tensors ``[K, ...]``, one per ``ActorCriticNet`` parameter) and buffers.

    ``forward(observation [A, B, obs_dim], runs)`` evaluates the ``A`` runs listed in ``runs`` (all ``K`` when
    ``runs`` is None) at once; gradients flow into the stacked leaves (zero for runs not listed).
    """

    def __init__(self, nets: Sequence[ActorCriticNet]):
        if not nets:
            raise ValueError("need at least one network")
        shapes = {name: tuple(t.shape) for name, t in nets[0].state_dict().items()}
        for net in nets[1:]:
            if type(net) is not type(nets[0]) or {n: tuple(t.shape) for n, t in net.state_dict().items()} != shapes \
                    or [type(m) for m in net.modules()] != [type(m) for m in nets[0].modules()]:
                raise ValueError("stacked runs need networks of one architecture (same sizes and activation)")
        params, buffers = stack_module_state(list(nets))
        self.params: dict[str, Tensor] = {n: p.detach().clone().requires_grad_(True) for n, p in params.items()}
        self.buffers: dict[str, Tensor] = {n: b.detach().clone() for n, b in buffers.items()}
        self.template = copy.deepcopy(nets[0]).to("meta")  # the architecture; weights come from the stacks
        self.runs = len(nets)
        self.obs_dim, self.action_dim = nets[0].obs_dim, nets[0].action_dim
        self.functional = vmap(partial(_call, self.template))

    # -- the learner's forward ------------------------------------------------------------------------------
    def select(self, runs: Tensor | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Parameters and buffers of ``runs`` (the stacks themselves when ``runs`` is None)."""
        if runs is None:
            return self.params, self.buffers
        return ({n: p.index_select(0, runs) for n, p in self.params.items()},
                {n: b.index_select(0, runs) for n, b in self.buffers.items()})

    def forward(self, observation: Tensor, runs: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        params, buffers = self.select(runs)
        return self.functional(params, buffers, observation)

    __call__ = forward

    # -- per-run views --------------------------------------------------------------------------------------
    def run_view(self, run: int) -> RunView:
        return RunView(self, run)

    def normalizer(self, run: int) -> ObservationNormalizer:
        """An :class:`ObservationNormalizer` whose ``loc``/``scale`` are slice ``run`` of the stacked buffers."""
        template = self.template.normalizer
        norm = ObservationNormalizer(self.obs_dim, min_scale=template.min_scale)
        norm.loc = self.buffers["normalizer.loc"][run]
        norm.scale = self.buffers["normalizer.scale"][run]
        return norm

    def parameters(self) -> list[Tensor]:
        return list(self.params.values())

    # -- one run as a plain network (export, checkpoints) ---------------------------------------------------
    def run_state_dict(self, run: int) -> dict[str, Tensor]:
        """Run ``run``'s ``ActorCriticNet.state_dict()`` (copies)."""
        keys = self.template.state_dict().keys()
        tensors = {**self.params, **self.buffers}
        return {k: tensors[k].detach()[run].clone() for k in keys}

    def load_run_state_dict(self, run: int, state: dict[str, Tensor]) -> None:
        """Copy an ``ActorCriticNet`` state dict into slice ``run`` (in place: views stay valid)."""
        tensors = {**self.params, **self.buffers}
        if set(state) != set(tensors):
            raise ValueError(f"state dict keys {sorted(state)} do not match the stacked network {sorted(tensors)}")
        with torch.no_grad():
            for name, value in state.items():
                tensors[name][run].copy_(value)

    def net(self, run: int, **net_kwargs) -> ActorCriticNet:
        """A stand-alone ``ActorCriticNet`` holding a copy of run ``run`` (``net_kwargs``: its constructor args)."""
        net = ActorCriticNet(self.obs_dim, self.action_dim, **net_kwargs)
        net.load_state_dict(self.run_state_dict(run))
        return net
