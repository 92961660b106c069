"""Collector-shaped batches of synthetic episodes for the replay-memory and learner tests."""

import torch
from tensordict import TensorDict


def episodes(n_envs: int = 6, steps: int = 90, episode: int = 30, obs_dim: int = 3, seed: int = 0,
             behaviour: bool = False) -> TensorDict:
    """``[n_envs, steps]`` of random steps in episodes of ``episode`` steps (odd trajectory ids truncated, even
    ones terminated), with collector trajectory ids.  ``behaviour``: random behaviour ``loc``/``scale`` (else
    ``N(0, 1)``)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(steps).expand(n_envs, steps)
    ids = torch.arange(n_envs).unsqueeze(-1) * 10 + t // episode
    done = ((t + 1) % episode == 0).unsqueeze(-1)
    odd = (ids % 2 == 1).unsqueeze(-1)
    observation = torch.randn(n_envs, steps, obs_dim, generator=g)
    action = torch.randn(n_envs, steps, 1, generator=g)
    if behaviour:
        loc = 0.3 * torch.randn(n_envs, steps, 1, generator=g)
        scale = torch.rand(n_envs, steps, 1, generator=g) + 0.3
    else:
        loc, scale = torch.zeros(n_envs, steps, 1), torch.ones(n_envs, steps, 1)
    return TensorDict({
        "observation": observation, "action": action, "loc": loc, "scale": scale,
        ("next", "reward"): torch.randn(n_envs, steps, 1, generator=g), ("next", "done"): done,
        ("next", "terminated"): done & ~odd, ("next", "truncated"): done & odd,
        ("next", "observation"): torch.randn(n_envs, steps, obs_dim, generator=g),
        ("collector", "traj_ids"): ids}, [n_envs, steps])
