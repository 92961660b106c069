"""The TensorDict keys V-RACER + ReF-ER read and write, declared once.

`SampleKeys` are the fields of a replayed minibatch: what the memory writes into a sample and the loss reads (and
writes back for the memory).  `ReFERKeys` adds what the memory reads from collected data.  `VRACERLoss` accepts
`SampleKeys` (its `_AcceptedKeys`), the memory `ReFERKeys`; a renamed key is renamed in one place for both.
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict.utils import NestedKey

__all__ = ["ReFERKeys", "SampleKeys"]


@dataclass
class SampleKeys:
    """A replayed step: what the behaviour policy saw and did, its Retrace target and the ReF-ER state."""

    observation: NestedKey = "observation"
    action: NestedKey = "action"
    loc: NestedKey = "loc"  # behaviour policy mean (mu), written by the actor
    scale: NestedKey = "scale"  # behaviour policy std
    retrace_target: NestedKey = "retrace_target"
    beta: NestedKey = "refer_beta"
    c_max: NestedKey = "refer_c_max"
    # written by the loss, read back by the memory after the gradient step
    importance_weight: NestedKey = "importance_weight"
    state_value: NestedKey = "state_value"


@dataclass
class ReFERKeys(SampleKeys):
    """`SampleKeys` plus what the memory reads from collector batches and the storage index it writes."""

    reward: NestedKey = ("next", "reward")
    done: NestedKey = ("next", "done")
    terminated: NestedKey = ("next", "terminated")
    truncated: NestedKey = ("next", "truncated")
    next_observation: NestedKey = ("next", "observation")
    next_state_value: NestedKey = ("next", "state_value")
    traj_ids: NestedKey = ("collector", "traj_ids")
    mask: NestedKey = ("collector", "mask")  # padding mask of split_trajs=True collectors
    index: NestedKey = "index"
