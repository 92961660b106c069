"""Retrace targets: hand-computed 4-step episodes, the log-depth scan, and the replay memory's blocked solver
against a naive backward loop under random updates, eviction and ring wrap-around."""

import math

import pytest
import torch
from synthetic_episodes import naive_retrace_targets  # tests/ is on sys.path (pytest prepends it)
from tensordict import TensorDict

from navrl.vracer.replay import ReFERReplayBuffer
from navrl.vracer.retrace import (
    BlockedLinearRecurrence,
    retrace_coefficients,
    retrace_targets,
    reverse_linear_scan,
    vtbc,
)

GAMMA = 0.9
REWARDS = [1.0, 2.0, 3.0, 4.0]  # r_1 .. r_4
RHOS = [1.0, 0.5, 2.0, 0.25]  # last stored rho_0 .. rho_3 -> rho_bar = 1, .5, 1, .25
VALUES = [10.0, 20.0, 30.0, 40.0]  # last stored V_0 .. V_3
# Q_3 = r_4 (+ gamma V_T); Q_t = r_{t+1} + gamma [V_{t+1} + rho_bar_{t+1} (Q_{t+1} - V_{t+1})], by hand:
TERMINATED_Q = [23.4145, 29.81, 30.9, 4.0]
TRUNCATED_Q = [27.515125, 38.9225, 41.025, 49.0]  # with V(s_T) = 50
FINAL_VALUE = 50.0


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numerics]


def test_hand_computed_pure_function():
    reward = torch.tensor([REWARDS + [0.0, 0.0], REWARDS + [0.0, 0.0]])
    rho = torch.tensor([RHOS + [1.0, 1.0]] * 2)
    value = torch.tensor([VALUES + [0.0, 0.0]] * 2)
    mask = torch.tensor([[True] * 4 + [False] * 2] * 2)
    bootstrap = torch.tensor([0.0, FINAL_VALUE])
    q = retrace_targets(reward, rho, value, bootstrap, mask, GAMMA)
    torch.testing.assert_close(q[0, :4], torch.tensor(TERMINATED_Q))
    torch.testing.assert_close(q[1, :4], torch.tensor(TRUNCATED_Q))
    assert (q[:, 4:] == 0).all()
    # the V^tbc form of the same recursion: Q_t = r_{t+1} + gamma V^tbc_{t+1}
    v_tbc = vtbc(q, rho, value)
    torch.testing.assert_close(q[:, :3], reward[:, :3] + GAMMA * v_tbc[:, 1:4])


def test_scan_matches_loop_and_broadcasts():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 5, 37, generator=g, dtype=torch.float64)
    b = 0.99 * torch.rand(3, 5, 37, generator=g, dtype=torch.float64)
    expected = torch.zeros_like(a)
    nxt = torch.zeros(3, 5, dtype=torch.float64)
    for t in range(36, -1, -1):
        nxt = a[..., t] + b[..., t] * nxt
        expected[..., t] = nxt
    torch.testing.assert_close(reverse_linear_scan(a, b), expected)
    # broadcasting b over a leading (e.g. stacked-seed) dim
    torch.testing.assert_close(reverse_linear_scan(a, b[:1]), reverse_linear_scan(a, b[:1].expand_as(a)))


def _episode_td(rewards, traj_id, truncated, obs_dim=2, final_value=None, offset=0.0):
    t = len(rewards)
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[-1] = True
    obs = torch.arange(t * obs_dim, dtype=torch.float32).view(t, obs_dim) + offset
    td = TensorDict(
        {
            "observation": obs,
            "action": torch.zeros(t, 1),
            "loc": torch.zeros(t, 1),
            "scale": torch.ones(t, 1),
            ("next", "reward"): torch.tensor(rewards, dtype=torch.float32).view(t, 1),
            ("next", "done"): done,
            ("next", "terminated"): done & (not truncated),
            ("next", "truncated"): done & truncated,
            ("next", "observation"): obs + 1000,
            ("collector", "traj_ids"): torch.full((t,), traj_id),
        },
        [t],
    )
    if final_value is not None:
        td["next", "state_value"] = torch.full((t, 1), final_value)
    return td


@pytest.mark.parametrize("truncated", [False, True])
def test_hand_computed_through_the_memory(truncated):
    buffer = ReFERReplayBuffer(100, batch_size=4, max_episode_steps=10, gamma=GAMMA, block_size=4)
    # a 3-step episode first, so that the 4-step one straddles two Retrace blocks
    buffer.extend(_episode_td([0.5, 0.5, 0.5], 0, truncated=False))
    buffer.extend(_episode_td(REWARDS, 1, truncated=truncated, final_value=FINAL_VALUE))
    storage = buffer.storage
    slots = storage.episode_slots(1)
    assert slots.tolist() == [3, 4, 5, 6]
    # replay the 4 steps once: this is the real post-step path (stores rho, V and refreshes coefficients)
    q_before = storage.targets(slots)
    storage.write_replay(slots, torch.tensor(RHOS), torch.tensor(VALUES), q_before)
    expected = torch.tensor(TRUNCATED_Q if truncated else TERMINATED_Q)
    torch.testing.assert_close(storage.targets(slots), expected)
    storage.recompute_all()  # the periodic full pass writes the same targets into the stored field
    torch.testing.assert_close(storage.replay_fields(slots)["retrace_target"], expected)
    # before the replay rho = 1, so the initial target is the discounted return (+ gamma^k V_T)
    boot = FINAL_VALUE if truncated else 0.0
    mc = [sum(GAMMA**j * r for j, r in enumerate(REWARDS[t:])) + GAMMA ** (4 - t) * boot for t in range(4)]
    torch.testing.assert_close(q_before, torch.tensor(mc))




@pytest.mark.parametrize("block_size", [1, 4, 16])
def test_blocked_targets_match_naive_under_random_updates(block_size):
    g = torch.Generator().manual_seed(block_size)
    buffer = ReFERReplayBuffer(57, batch_size=8, max_episode_steps=12, gamma=0.97, block_size=block_size, seed=1)
    storage = buffer.storage
    traj = 0
    for _round in range(40):
        for _ in range(int(torch.randint(1, 3, (1,), generator=g))):  # new episodes: eviction and wrap-around
            length = int(torch.randint(1, 13, (1,), generator=g))
            truncated = bool(torch.rand(1, generator=g) < 0.5)
            rewards = torch.randn(length, generator=g).tolist()
            buffer.extend(_episode_td(rewards, traj, truncated, final_value=float(torch.randn(1, generator=g))))
            traj += 1
        storage.reward_scale = 0.5 + float(torch.rand(1, generator=g))
        storage.recompute_all()
        for _ in range(3):  # replays of distinct steps, as after gradient steps
            n = min(8, len(storage))
            index = storage.live_slots(torch.randperm(len(storage), generator=g)[:n])
            rho = torch.exp(3 * (2 * torch.rand(n, generator=g) - 1))
            storage.write_replay(index, rho, torch.randn(n, generator=g), storage.targets(index))
        for episode in range(storage.num_episodes):
            slots, q = naive_retrace_targets(storage, episode)
            torch.testing.assert_close(storage.targets(slots).double(), q, rtol=1e-5, atol=1e-5)
    assert storage._episodes_added > storage.num_episodes  # eviction happened
    storage.recompute_all()
    for episode in range(storage.num_episodes):
        slots, q = naive_retrace_targets(storage, episode)
        torch.testing.assert_close(storage.replay_fields(slots)["retrace_target"].double(), q, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("truncated", [False, True])
def test_gamma_one_gives_undiscounted_returns_over_the_longest_episode(truncated):
    """γ = 1 (the letter's eq. 4: the undiscounted return is −T_f plus a constant): nothing in the memory divides
    by 1 − γ or needs products to shrink. Over a 400-step episode (the task's time limit) the first targets are
    the undiscounted returns-to-go (+ V(s_T) if truncated), and after replays with off-policy weights the blocked
    solver still equals the naive backward loop."""
    g = torch.Generator().manual_seed(11)
    length = 400
    buffer = ReFERReplayBuffer(1024, batch_size=8, max_episode_steps=length, gamma=1.0, block_size=16, seed=2)
    storage = buffer.storage
    rewards = (torch.randn(length, generator=g) - 0.3).tolist()
    buffer.extend(_episode_td([0.5] * 7, 0, truncated=False))  # so that the long episode straddles blocks
    buffer.extend(_episode_td(rewards, 1, truncated, final_value=3.0))
    slots = storage.episode_slots(1)
    r = torch.tensor(rewards, dtype=torch.float64)
    returns = r.flip(0).cumsum(0).flip(0) + (3.0 if truncated else 0.0)
    torch.testing.assert_close(storage.targets(slots).double(), returns, rtol=1e-5, atol=1e-3)
    for _ in range(5):
        index = slots[torch.randperm(length, generator=g)[:64]]
        rho = torch.exp(2 * (2 * torch.rand(64, generator=g) - 1))
        storage.write_replay(index, rho, torch.randn(64, generator=g), storage.targets(index))
        _, q = naive_retrace_targets(storage, 1)
        got = storage.targets(slots).double()
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, q, rtol=1e-5, atol=1e-3)
    storage.recompute_all()
    torch.testing.assert_close(storage.replay_fields(slots)["retrace_target"].double(), q, rtol=1e-5, atol=1e-3)


def test_blocked_recurrence_solve_all_and_query_agree_with_padded_scan():
    g = torch.Generator().manual_seed(3)
    rec = BlockedLinearRecurrence(64, block_size=8, horizon=20)
    # chains of length <= 20 cut by b = 0, laid on the ring starting at slot 50 (wrapping around)
    lengths = [5, 20, 1, 13, 9, 16]
    start = 50
    padded_a = torch.zeros(len(lengths), 20)
    padded_b = torch.zeros(len(lengths), 20)
    slot_lists = []
    for i, n in enumerate(lengths):
        a = torch.randn(n, generator=g)
        b = 0.9 * torch.rand(n, generator=g)
        b[-1] = 0.0
        slots = torch.remainder(torch.arange(n) + start, 64)
        rec.assign(slots, a, b)
        padded_a[i, :n], padded_b[i, :n] = a, b
        slot_lists.append(slots)
        start += n
    rec.rebuild()
    expected = reverse_linear_scan(padded_a, padded_b)
    everything = rec.solve_all()
    for i, slots in enumerate(slot_lists):
        torch.testing.assert_close(rec.query(slots), expected[i, : len(slots)])
        torch.testing.assert_close(everything[slots], expected[i, : len(slots)])


def test_coefficients_last_step_ignores_rho_of_final_state():
    reward = torch.tensor([[1.0, 2.0]])
    a, b = retrace_coefficients(reward, torch.tensor([[0.3, 0.7]]), torch.tensor([[5.0, 6.0]]),
                                torch.tensor([2.0]), torch.tensor([[True, True]]), 0.5)
    torch.testing.assert_close(a, torch.tensor([[1.0 + 0.5 * 0.3 * 6.0, 2.0 + 0.5 * 2.0]]))
    torch.testing.assert_close(b, torch.tensor([[0.5 * 0.7, 0.0]]))
    assert math.isclose(float(retrace_targets(reward, torch.ones(1, 2), torch.zeros(1, 2), torch.tensor([2.0]),
                                              torch.tensor([[True, True]]), 0.5)[0, 0]), 1 + 0.5 * 3.0)
