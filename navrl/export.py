"""A trained swimmer as a small stand-alone file: network weights, normaliser, sensor set and task numbers.

`load_policy(path)` gives back a TensorDict policy for `CylinderNavigationEnv` without the training stack
(no buffer, optimiser or collector); it reads exported policy files and full training checkpoints alike.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

from envs.navigation import CylinderNavigationEnv, NavigationConfig, task_name

from .checkpoint import load_checkpoint, save_checkpoint
from .networks import ActorCriticNet, make_actor_critic


def policy_payload(net: ActorCriticNet, net_kwargs: dict, sensors: str, config: NavigationConfig) -> dict:
    """The part of a checkpoint that defines the policy (also embedded in training checkpoints)."""
    return {
        "net": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "net_kwargs": {"obs_dim": net.obs_dim, "action_dim": net.action_dim, **net_kwargs},
        "sensors": sensors,
        "task": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "task_name": task_name(config),  # "letter", "published" or "custom": which task the policy learned
    }


def export_policy(path: str | Path, net: ActorCriticNet, net_kwargs: dict, sensors: str,
                  config: NavigationConfig, extra: dict | None = None) -> Path:
    """Write the small policy file (kilobytes) that `load_policy` and `recipes/evaluate.py` read."""
    return save_checkpoint(path, {"policy": policy_payload(net, net_kwargs, sensors, config), **(extra or {})},
                           kind="policy")


def task_config(payload: dict) -> NavigationConfig:
    """The task numbers a policy file was trained on."""
    task = {k: (tuple(v) if isinstance(v, list) else v) for k, v in payload["task"].items()}
    return NavigationConfig(**task)


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> tuple[TensorDictModuleBase, dict]:
    """(policy module, policy payload) from an exported policy or a training checkpoint.

    The module reads "observation" and writes "loc", "scale", "state_value" and "action"; evaluate it under
    `set_exploration_type(ExplorationType.DETERMINISTIC)` for the mean heading (as `navrl.evaluation` does).
    """
    ckpt = load_checkpoint(path, kind=("policy", "training"))
    payload = ckpt["policy"]
    kwargs = dict(payload["net_kwargs"])
    obs_dim, action_dim = kwargs.pop("obs_dim"), kwargs.pop("action_dim")
    ac = make_actor_critic(obs_dim, action_dim, **kwargs)
    ac.net.load_state_dict(payload["net"])
    ac.policy.to(device).eval()
    return ac.policy, payload


def env_for(payload: dict, num_swimmers: int, device: torch.device | str = "cpu", **kwargs) -> CylinderNavigationEnv:
    """The env a saved policy was trained for (same sensor set and task numbers)."""
    return CylinderNavigationEnv(num_swimmers, sensors=payload["sensors"], config=task_config(payload),
                                 device=device, **kwargs)
