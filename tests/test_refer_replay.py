"""ReF-ER replay memory: episode assembly from real TorchRL collectors, FIFO-by-episode eviction, distinct uniform
sampling, in-place updates, far-policy bookkeeping and exact checkpoint round-trips."""

import functools
import io
import math
from collections import Counter
from itertools import combinations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.data import ReplayBuffer
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs import EnvBase, GymEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.weight_update import SharedMemWeightSyncScheme

from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer, sample_distinct, without_episodes_in_flight

pytestmark = pytest.mark.usefixtures("one_thread")


class WalkEnv(EnvBase):
    """A real (tiny) TorchRL env that terminates: x' = x + 0.3 clip(a, -1, 1); terminated when |x| > 1."""

    def __init__(self, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)))
        self.action_spec = Unbounded(shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self._rng = torch.Generator().manual_seed(seed)
        self._x = torch.zeros(1)
        self._t = 0

    def _obs(self):
        return torch.cat([self._x, torch.tensor([float(self._t)])])

    def _reset(self, tensordict=None):
        self._x = torch.rand(1, generator=self._rng) - 0.5
        self._t = 0
        return TensorDict({"observation": self._obs(), "done": torch.zeros(1, dtype=torch.bool),
                           "terminated": torch.zeros(1, dtype=torch.bool)}, [])

    def _step(self, tensordict):
        self._x = self._x + 0.3 * tensordict["action"].clamp(-1, 1)
        self._t += 1
        terminated = self._x.abs() > 1
        return TensorDict({"observation": self._obs(), "reward": -self._x.abs(), "done": terminated,
                           "terminated": terminated}, [])

    def _set_seed(self, seed):
        self._rng.manual_seed(seed or 0)


def make_walk(seed=0, max_steps=25):
    return TransformedEnv(WalkEnv(seed), StepCounter(max_steps=max_steps))


def _trajectories(batches):
    """Reference: every collected step grouped by trajectory id, in time order, from the raw collector output."""
    out = {}
    for batch in batches:
        flat = batch.reshape(-1) if batch.ndim > 1 else batch
        for i, tid in enumerate(flat["collector", "traj_ids"].tolist()):
            out.setdefault(tid, []).append(flat[i])
    return {tid: torch.stack(steps) for tid, steps in out.items()}


def _collect_and_check(buffer: ReFERReplayBuffer, collector) -> dict:
    """Run the collector to its end into the buffer, then check the stored episodes against the raw batches."""
    batches = []
    for data in collector:
        batches.append(data.clone())
        buffer.extend(data)
    collector.shutdown()
    return _check_assembly(buffer, batches)


def _check_assembly(buffer, batches):
    trajs = _trajectories(batches)
    complete = {tid: tr for tid, tr in trajs.items() if bool(tr["next", "done"][-1])}
    partial_steps = sum(tr.shape[0] for tid, tr in trajs.items() if tid not in complete)
    storage = buffer.storage
    stored = {}
    for e in range(storage.num_episodes):
        slots = storage.episode_slots(e)
        obs = storage.rows(slots)["observation"]
        matches = [tid for tid, tr in complete.items() if tr.shape[0] == len(slots)
                   and torch.equal(tr["observation"].reshape(len(slots), -1), obs)]
        assert len(matches) == 1, "each stored episode is exactly one collected trajectory"
        tr = complete[matches[0]]
        info = storage.episode_info(e)
        assert info["truncated"] == (not bool(tr["next", "terminated"][-1]))
        torch.testing.assert_close(info["final_observation"], tr["next", "observation"][-1].reshape(-1))
        rows = storage.rows(slots)
        torch.testing.assert_close(rows["loc"], tr["loc"].reshape(len(slots), -1))
        torch.testing.assert_close(rows["reward"], tr["next", "reward"].reshape(len(slots), -1))
        stored[matches[0]] = len(slots)
    assert set(stored) == set(complete), "no complete episode lost or duplicated"
    assert buffer.writer.staged_steps == partial_steps
    total = sum(b.numel() for b in batches)
    assert sum(stored.values()) + partial_steps == total
    return complete


def test_single_collector_pendulum_episodes_longer_than_batch():
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    ac = make_actor_critic(3, 1, action_spec=env.action_spec)
    buffer = ReFERReplayBuffer(10_000, max_episode_steps=200, value_network=ac.value)
    collector = Collector(env, ac.policy, frames_per_batch=64, total_frames=64 * 14,
                          auto_register_policy_transforms=False)
    complete = _collect_and_check(buffer, collector)
    assert len(complete) == 4 and all(tr.shape[0] == 200 for tr in complete.values())
    assert all(buffer.storage.episode_info(e)["truncated"] for e in range(4))
    # V(s_T) of truncated episodes comes from the value network on the kept final state
    info = buffer.storage.episode_info(0)
    with torch.no_grad():
        expected = ac.value(TensorDict({"observation": info["final_observation"].unsqueeze(0)}, [1]))["state_value"]
    assert math.isclose(info["final_value"], float(expected), rel_tol=1e-5, abs_tol=1e-6)


def test_split_trajs_collector_is_unpadded():
    env = GymEnv("Pendulum-v1")
    env.set_seed(1)
    ac = make_actor_critic(3, 1)
    buffer = ReFERReplayBuffer(10_000, max_episode_steps=200, value_network=ac.value)
    collector = Collector(env, ac.policy, frames_per_batch=150, total_frames=150 * 6, split_trajs=True,
                          auto_register_policy_transforms=False)
    batches = []
    for data in collector:
        batches.append(data[data["collector", "mask"]].clone())  # reference: the valid steps only
        buffer.extend(data)
    collector.shutdown()
    assert len(_check_assembly(buffer, batches)) == 4


@pytest.mark.parametrize("with_traj_ids", [True, False])
def test_batched_env_partial_resets_terminated_and_truncated(with_traj_ids):
    env = SerialEnv(3, [functools.partial(make_walk, s) for s in range(3)])
    ac = make_actor_critic(2, 1)
    buffer = ReFERReplayBuffer(10_000, max_episode_steps=25, value_network=ac.value)
    collector = Collector(env, ac.policy, frames_per_batch=21, total_frames=21 * 30,
                          auto_register_policy_transforms=False)
    batches = []
    for data in collector:
        assert data.shape == (3, 7)
        batches.append(data.clone())
        if not with_traj_ids:  # per-row streams
            data = data.exclude(("collector", "traj_ids"))
        buffer.extend(data)
    collector.shutdown()
    complete = _check_assembly(buffer, batches)
    kinds = Counter(bool(tr["next", "terminated"][-1]) for tr in complete.values())
    assert kinds[True] > 0 and kinds[False] > 0, "both terminated and truncated episodes occurred"


@pytest.mark.parametrize("collector_cls", [MultiSyncCollector, MultiAsyncCollector])
def test_multiprocess_collectors(collector_cls):
    make = functools.partial(GymEnv, "Pendulum-v1")
    ac = make_actor_critic(3, 1)
    buffer = ReFERReplayBuffer(10_000, max_episode_steps=200, value_network=ac.value)
    collector = collector_cls([make, make], ac.policy, frames_per_batch=100, total_frames=1000,
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
    complete = _collect_and_check(buffer, collector)
    assert len(complete) >= 2


def _episode(length, traj_id, obs_value, truncated=True):
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    obs = torch.full((length, 2), float(obs_value))
    return TensorDict({
        "observation": obs, "action": torch.zeros(length, 1), "loc": torch.zeros(length, 1),
        "scale": torch.ones(length, 1), ("next", "reward"): torch.ones(length, 1), ("next", "done"): done,
        ("next", "terminated"): done & (not truncated), ("next", "truncated"): done & truncated,
        ("next", "observation"): obs, ("next", "state_value"): torch.zeros(length, 1),
        ("collector", "traj_ids"): torch.full((length,), traj_id)}, [length])


def _stored_ids(buffer):
    s = buffer.storage
    return [int(s.rows(s.episode_slots(e))["observation"][0, 0]) for e in range(s.num_episodes)]


def test_fifo_by_episode_eviction_at_capacity_boundary():
    buffer = ReFERReplayBuffer(8, max_episode_steps=5, block_size=4)
    for i in range(3):
        buffer.extend(_episode(4, i, i))
    # 12 stored: 12 - len(oldest) = 8 is not > N = 8, so nothing is dropped
    assert len(buffer) == 12 and _stored_ids(buffer) == [0, 1, 2]
    buffer.extend(_episode(4, 3, 3))  # 16 - 4 = 12 > 8: drop 0; 12 - 4 = 8: stop
    assert len(buffer) == 12 and _stored_ids(buffer) == [1, 2, 3]
    buffer.extend(_episode(1, 4, 4))  # 13 - 4 = 9 > 8: drop 1 -> 9; 9 - 4 = 5: stop
    assert len(buffer) == 9 and _stored_ids(buffer) == [2, 3, 4]
    buffer.extend(_episode(5, 5, 5))  # 14 -> drop 2 (10) -> 10 - 4 = 6: stop
    assert len(buffer) == 10 and _stored_ids(buffer) == [3, 4, 5]
    # the ring wrapped around; memory statistics still cover exactly the stored steps
    storage = buffer.storage
    slots = storage.live_slots()
    assert slots.unique().numel() == 10 and slots.min() == 0 and slots.max() == 15  # two pieces: wrapped
    obs = storage.rows(slots)["observation"].double()
    mean, std = storage.observation_moments()
    torch.testing.assert_close(mean, obs.mean(0).float())
    torch.testing.assert_close(std, obs.std(0, unbiased=False).float())
    assert storage.reward_rms() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        buffer.extend(_episode(6, 6, 6))  # longer than max_episode_steps


def test_sample_distinct_is_uniform_over_subsets():
    g = torch.Generator().manual_seed(0)
    counts = Counter(tuple(sample_distinct(6, 3, g).tolist()) for _ in range(20_000))
    assert set(counts) == set(combinations(range(6), 3))  # sorted, distinct, every subset reachable
    expected = 20_000 / 20
    chi2 = sum((c - expected) ** 2 / expected for c in counts.values())
    assert chi2 < 60  # 19 dof: P(chi2 > 60) ~ 3e-6
    big = sample_distinct(1000, 256, g)
    assert big.unique().numel() == 256 and big.min() >= 0 and big.max() < 1000
    with pytest.raises(ValueError):
        sample_distinct(5, 6, g)


@pytest.mark.parametrize("n", [300, 65_536])
def test_a_distinct_draw_is_the_first_distinct_values_of_the_generators_stream(n):
    """`sample_distinct` is the first 256 distinct values of the generator's uniform stream, sorted, redraws
    included (most draws redraw at n = 300, about 40 % at 65,536), and leaves the generator where that stream
    ends: what the letter's sampler draws, whatever the implementation."""

    def by_torch(generator):
        out = torch.randint(n, (256,), generator=generator)
        while (out := torch.unique(out)).numel() < 256:
            out = torch.cat([out, torch.randint(n, (256 - out.numel(),), generator=generator)])
        return out

    ours, theirs = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    for _ in range(50):
        drawn, expected = sample_distinct(n, 256, ours), by_torch(theirs)
        assert drawn.dtype == expected.dtype and torch.equal(drawn, expected)
    assert torch.equal(ours.get_state(), theirs.get_state())


def test_draws_mapped_at_once_are_the_samplers_minibatches():
    """What the fused step does (`DistinctUniformSampler.draw` k times, then one `live_slots` over all k) gives the
    minibatches that k calls of `sample` give from the same generator state, on a wrapped ring."""
    buffer = ReFERReplayBuffer(8, batch_size=3, max_episode_steps=5, block_size=4, seed=11)
    for i in range(4):
        buffer.extend(_episode(4, i, i))
    storage, sampler = buffer.storage, buffer.sampler
    assert not torch.equal(storage.live_slots(), torch.arange(len(storage)))  # slots are not the offsets here
    state = sampler.generator.get_state()
    one_by_one = torch.stack([sampler.sample(storage, 3)[0] for _ in range(5)])
    sampler.generator.set_state(state)
    at_once = storage.live_slots(torch.stack([sampler.draw(storage, 3) for _ in range(5)]))
    assert torch.equal(at_once, one_by_one)


def test_sample_keys_update_and_far_fraction():
    buffer = ReFERReplayBuffer(1000, batch_size=16, max_episode_steps=50, clip=1.0, anneal=0.0, seed=3)
    assert isinstance(buffer, ReplayBuffer)
    for i in range(6):
        buffer.extend(_episode(40, i, i))
    s = buffer.sample()
    assert s["index"].unique().numel() == 16
    assert torch.all(s["refer_c_max"] == 2.0) and torch.all(s["refer_beta"] == 1.0)
    storage = buffer.storage
    # 4 of 16 steps come back far off-policy (rho > 2 or < 1/2): far fraction = 4 / 240 of the memory
    rho = torch.ones(16)
    rho[:2], rho[2:4] = 3.0, 0.25
    s["importance_weight"], s["state_value"] = rho, torch.full((16,), 7.0)
    buffer.update_replayed(s)
    fields = storage.replay_fields(s["index"])
    torch.testing.assert_close(fields["importance_weight"], rho)
    torch.testing.assert_close(fields["state_value"], torch.full((16,), 7.0))
    assert storage.far_count == 4 and math.isclose(buffer.far_fraction, 4 / 240)
    assert math.isclose(buffer.beta, (1 - 1e-4) * 1.0 + 1e-4)  # 1.7 % far <= D = 10 %: beta moves up (stays 1)
    storage.recount_far()
    assert storage.far_count == 4
    # replaying the same steps on-policy again clears them
    s2 = TensorDict({"index": s["index"], "importance_weight": torch.ones(16), "state_value": torch.zeros(16),
                     "retrace_target": s["retrace_target"]}, [16])
    buffer.update_replayed(s2)
    assert storage.far_count == 0


def _run_steps(buffer, net_seed, steps):
    """Deterministic pseudo gradient steps: rho and V from a seeded generator, as a loss would write them."""
    g = torch.Generator().manual_seed(net_seed)
    seen = []
    for _ in range(steps):
        s = buffer.sample()
        s["importance_weight"] = torch.exp(torch.randn(s.shape[0], generator=g))
        s["state_value"] = torch.randn(s.shape[0], generator=g)
        seen.append((s["index"].clone(), s["retrace_target"].clone(), s["refer_beta"][0].item()))
        buffer.update_replayed(s)
    return seen


def test_a_resumed_stream_does_not_splice_onto_an_episode_in_flight():
    """A checkpoint's unfinished episode waits under its trajectory id; a resumed run's new collector counts ids
    from 0 again.  Restored as is, the writer glues the new episode onto the old steps; restored through
    `without_episodes_in_flight`, the new episode is stored alone."""
    buffer = ReFERReplayBuffer(300, max_episode_steps=40, block_size=8)
    buffer.extend(_episode(30, 0, 0))
    buffer.extend(_episode(30, 5, 1)[:17])  # in flight at the checkpoint
    state = buffer.state_dict()
    assert buffer.writer.staged_steps == 17

    spliced, clean = (ReFERReplayBuffer(300, max_episode_steps=40, block_size=8) for _ in range(2))
    spliced.load_state_dict(state)
    clean.load_state_dict(without_episodes_in_flight(state))
    assert clean.writer.staged_steps == 0 and len(clean) == 30
    for b in (spliced, clean):
        b.extend(_episode(20, 5, 2))  # the new stream's episode with the same id
    s, c = spliced.storage, clean.storage
    assert s.rows(s.episode_slots(1))["observation"].shape[0] == 37  # what the old lifecycle stored
    assert c.rows(c.episode_slots(1))["observation"].shape[0] == 20
    assert bool((c.rows(c.episode_slots(1))["observation"] == 2).all())
    with pytest.raises(KeyError, match="not a ReFERReplayBuffer"):
        without_episodes_in_flight({"_storage": {}})


@pytest.mark.numerics
def test_checkpoint_round_trip_is_exact():
    def make():
        return ReFERReplayBuffer(300, batch_size=32, max_episode_steps=40, full_recompute_interval=7,
                                 far_recount_interval=3, tolerance=0.0, seed=11, block_size=8)

    buffer = make()
    for i in range(12):
        buffer.extend(_episode(30, i, i))
    buffer.extend(_episode(30, 99, 99)[:17])  # a partial episode waiting in the staging area
    _run_steps(buffer, 0, 10)
    stream = io.BytesIO()
    torch.save(buffer.state_dict(), stream)
    stream.seek(0)
    restored = make()
    restored.load_state_dict(torch.load(stream, weights_only=True))
    assert restored.gradient_steps == buffer.gradient_steps and restored.beta == buffer.beta
    assert restored.beta < 1.0  # tolerance 0: every step with any far sample pushed beta down
    # the staged partial episode completes identically in both
    for b in (buffer, restored):
        b.extend(_episode(30, 99, 99)[17:])
    a, b = _run_steps(buffer, 1, 15), _run_steps(restored, 1, 15)
    for (i1, q1, beta1), (i2, q2, beta2) in zip(a, b, strict=True):
        assert torch.equal(i1, i2) and torch.equal(q1, q2) and beta1 == beta2
    assert buffer.far_fraction == restored.far_fraction and buffer.c_max == restored.c_max
