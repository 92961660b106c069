"""A stored policy becomes a module here: one builder per algorithm, chosen by the payload's ``algorithm``.

`build_policy(payload)` rebuilds the acting module of any learner's exported policy or training checkpoint
(`navrl.experiment.export.load_policy` reads the file): V-RACER's actor-critic, or the tanh-normal actor of the
TorchRL learners (SAC, PPO).  A policy file from before the run layer knew other learners has no ``algorithm``:
it is V-RACER's.
"""

from __future__ import annotations

from collections.abc import Callable

from tensordict.nn import TensorDictModuleBase

__all__ = ["POLICY_BUILDERS", "build_policy", "payload_algorithm"]


def _vracer(payload: dict) -> TensorDictModuleBase:
    from navrl.vracer.networks import make_actor_critic

    kwargs = dict(payload["net_kwargs"])
    ac = make_actor_critic(kwargs.pop("obs_dim"), kwargs.pop("action_dim"), **kwargs)
    ac.net.load_state_dict(payload["net"])
    return ac.policy


def _tanh_normal(payload: dict) -> TensorDictModuleBase:
    from .tanh_normal import make_tanh_normal_actor

    kwargs = dict(payload["net_kwargs"])
    kwargs["hidden"] = tuple(kwargs["hidden"])
    net, actor = make_tanh_normal_actor(kwargs.pop("obs_dim"), kwargs.pop("action_dim"), **kwargs)
    net.load_state_dict(payload["net"])
    return actor


#: algorithm name -> payload -> acting module (weights loaded)
POLICY_BUILDERS: dict[str, Callable[[dict], TensorDictModuleBase]] = {
    "vracer": _vracer, "sac": _tanh_normal, "ppo": _tanh_normal}


def payload_algorithm(payload: dict) -> str:
    """The algorithm that trained a policy payload (``vracer`` for files that predate the field)."""
    return payload.get("algorithm", "vracer")


def build_policy(payload: dict) -> TensorDictModuleBase:
    """The acting module of a policy payload, weights loaded, on the CPU."""
    algorithm = payload_algorithm(payload)
    if algorithm not in POLICY_BUILDERS:
        raise ValueError(f"a policy trained by {algorithm!r}, which this navrl cannot rebuild (it knows "
                         f"{', '.join(POLICY_BUILDERS)}): update navrl")
    return POLICY_BUILDERS[algorithm](payload)
