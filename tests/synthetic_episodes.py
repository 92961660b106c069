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


def naive_retrace_targets(storage, episode: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``episode``-th stored episode's slots and its Retrace (lambda 1) targets by a plain backward loop from the
    stored rho, V and V(s_T), with the rewards as the learner sees them, ``(r - shift) * scale``, written out here
    (not through the memory's own `learner_reward`)."""
    slots = storage.episode_slots(episode)
    info = storage.episode_info(episode)
    fields = storage.replay_fields(slots)
    rho_bar = fields["importance_weight"].double().clamp(max=1.0)
    value = fields["state_value"].double()
    reward = (storage.rows(slots)["reward"].double().flatten() - storage.reward_shift) * storage.reward_scale
    q = torch.zeros(len(slots), dtype=torch.float64)
    v_next = info["final_value"] if info["truncated"] else 0.0
    q_next, rho_next = v_next, 0.0
    for t in range(len(slots) - 1, -1, -1):
        q[t] = reward[t] + storage.gamma * (v_next + rho_next * (q_next - v_next))
        q_next, v_next, rho_next = q[t], value[t], rho_bar[t]
    return slots, q
