"""The ReF-ER replay memory as a TorchRL ``ReplayBuffer`` built from a custom writer, sampler and storage.

Why this split: TorchRL's writer/sampler/storage roles map one to one onto what ReF-ER needs --
:class:`EpisodeWriter` turns collector batches (which cut episodes anywhere) into whole episodes,
:class:`DistinctUniformSampler` draws B distinct steps, :class:`~navrl.vracer.episode_storage.EpisodeStorage` keeps
flat tensors plus the Retrace state.  :class:`ReFERReplayBuffer` adds what is specific to ReF-ER: the ``beta``
and ``c_max`` schedules, the far-policy fraction, reward/observation statistics and the post-step update.
Its :meth:`~ReFERReplayBuffer.sample` is a lean version of TorchRL's (no locks, transforms or prefetch),
because the learner step is the bottleneck of this algorithm.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.data import ReplayBuffer
from torchrl.data.replay_buffers import Sampler, Writer

from navrl.vracer.episode_storage import Episode, EpisodeStorage
from navrl.vracer.keys import ReFERKeys
from navrl.vracer.networks import ObservationNormalizer
from navrl.vracer.refer import ReFERSchedule, annealed

__all__ = ["STANDARDISATIONS", "DistinctUniformSampler", "EpisodeWriter", "ReFERKeys", "ReFERReplayBuffer",
           "complete_distinct", "sample_distinct", "sample_distinct_rows", "smarties_moments_update",
           "without_episodes_in_flight"]


def _identity(data):
    return data


def sample_distinct(n: int, k: int, generator: torch.Generator | None = None) -> Tensor:
    """``k`` distinct integers in ``[0, n)``, uniform over all ``k``-subsets, sorted, without an ``O(n)`` permutation.

    Draw ``k`` with replacement; while duplicates remain, keep the distinct values and draw as many more as are
    missing.  The result is the set of the first ``k`` distinct values of an i.i.d. uniform stream, which is a
    uniformly random ``k``-subset.  Expected redraw rounds are ~1 + k^2 / (2n).  Equal, draw for draw, to one row of
    :func:`sample_distinct_rows`; one memory takes this path because ``unique`` on one row is ~14 us faster than the
    batched sort (measured), on every gradient step.
    """
    if k > n:
        raise ValueError(f"cannot draw {k} distinct steps from {n}")
    return complete_distinct(torch.randint(n, (k,), generator=generator), n, generator)


def sample_distinct_rows(lengths: Sequence[int], k: int, generators: Sequence[torch.Generator | None]) -> Tensor:
    """:func:`sample_distinct` for several memories at once: row ``r`` of the ``[R, k]`` result is what
    ``sample_distinct(lengths[r], k, generators[r])`` returns, from the same draws.  Every row's first draw is
    sorted in one batched call; only rows whose first draw repeats a value are completed one by one
    (:func:`complete_distinct`).  A single memory's sampler is the one-row case, stacked runs the K-row one."""
    for n in lengths:
        if k > n:
            raise ValueError(f"cannot draw {k} distinct steps from {n}")
    draws = torch.stack([torch.randint(n, (k,), generator=g) for n, g in zip(lengths, generators, strict=True)])
    ordered = draws.sort(-1).values
    for i in (ordered[:, 1:] == ordered[:, :-1]).any(-1).nonzero().flatten().tolist():
        ordered[i] = complete_distinct(draws[i], lengths[i], generators[i])
    return ordered


def complete_distinct(draw: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
    """The rest of :func:`sample_distinct` after its first draw ``draw`` (``k`` values in ``[0, n)``): keep the
    distinct values, sorted, and top them up from ``generator`` until there are ``k``.  Separate so that stacked
    runs can make every run's first draw, sort them as one batch and finish only the rows with duplicates."""
    k = draw.numel()
    out = draw
    while True:
        out = torch.unique(out)  # sorted
        missing = k - out.numel()
        if missing == 0:
            return out
        out = torch.cat([out, torch.randint(n, (missing,), generator=generator)])


class DistinctUniformSampler(Sampler):
    """B distinct steps, uniformly over every stored step (ReF-ER samples without replacement)."""

    requires_shared_state = False

    @property
    def generator(self) -> torch.Generator | None:
        """The generator the draws come from (the buffer's, seeded by its ``seed``)."""
        return self._rng

    def draw(self, storage: EpisodeStorage, batch_size: int) -> Tensor:
        """The offsets (0 = oldest stored step) of one minibatch: B distinct, sorted; ``storage.live_slots`` maps
        them to ring slots (`sample` does both; a caller drawing several minibatches at once maps them in one
        call)."""
        return sample_distinct(len(storage), batch_size, self._rng)

    def sample(self, storage: EpisodeStorage, batch_size: int) -> tuple[Tensor, dict]:
        return storage.live_slots(self.draw(storage, batch_size)), {}

    def _empty(self) -> None:
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass

    def dumps(self, path):
        pass

    def loads(self, path):
        pass


class EpisodeWriter(Writer):
    """Assemble whole episodes from collector batches and commit them to an :class:`EpisodeStorage`.

    Batches are ``[T]`` or ``[n_envs, T]`` (time last; padded ``split_trajs=True`` batches are unpadded with
    ``("collector", "mask")``).  Steps are grouped by ``("collector", "traj_ids")`` when present, otherwise by
    row (one stream per env row, which must then keep its place across batches).  Partial
    episodes wait in a staging area; an episode is committed once its last step is done (terminated or
    truncated), with ``("next", "observation")`` of that step kept as ``s_T``.
    """

    def __init__(self, keys: ReFERKeys | None = None):
        super().__init__()
        self.keys = keys or ReFERKeys()
        self._staging: dict[int, list[Tensor]] = {}

    def register_storage(self, storage: EpisodeStorage) -> None:
        super().register_storage(storage)
        storage.keys = self.keys

    def add(self, data: TensorDictBase) -> Tensor:
        return self.extend(data.unsqueeze(-1))

    def _packed(self, data: TensorDictBase) -> tuple[Tensor, ...]:
        k = self.keys
        if data.device is not None and data.device.type != "cpu":
            data = data.cpu()  # the memory lives in host RAM
        if data.ndim == 0:
            data = data.unsqueeze(0)
        mask = data.get(k.mask, None)
        if mask is not None:  # split_trajs=True: rows are padded trajectories; keep the valid steps, in order
            data = data[mask.reshape(data.shape)].unsqueeze(0)
        if data.ndim == 1:
            data = data.unsqueeze(0)
        elif data.ndim > 2:
            data = data.reshape(-1, data.shape[-1])
        n, t = data.shape
        obs = data.get(k.observation)
        storage: EpisodeStorage = self._storage
        if not storage._allocated:
            storage.allocate(obs.shape[2:], data.get(k.action).shape[-1], torch.float32)
        flat = lambda x: x.reshape(n, t, -1).to(torch.float32)  # noqa: E731
        parts = [flat(obs), flat(data.get(k.action)), flat(data.get(k.loc)), flat(data.get(k.scale)),
                 flat(data.get(k.reward))]
        value = data.get(k.state_value, None)
        parts.append(flat(value) if value is not None else torch.full((n, t, 1), math.nan))
        next_value = data.get(k.next_state_value, None)
        parts.append(flat(next_value) if next_value is not None else torch.full((n, t, 1), math.nan))
        rows = torch.cat(parts, -1)
        terminated = data.get(k.terminated, None)
        truncated = data.get(k.truncated, None)
        done = data.get(k.done, None)
        if done is None:
            done = terminated | truncated
        done = done.reshape(n, t)
        terminated = done.clone() if terminated is None else terminated.reshape(n, t)
        ids = data.get(k.traj_ids, None)
        if ids is None:  # one stream per row, keyed -1, -2, ... (collector traj ids are >= 0)
            ids = -(torch.arange(n).unsqueeze(-1) + 1).expand(n, t)
        ids = ids.reshape(n, t)
        next_obs = data.get(k.next_observation).reshape(n, t, -1)
        return rows, done, terminated, ids, next_obs

    def extend(self, data: TensorDictBase) -> Tensor:
        """Stage the steps of ``data``; commit every episode that ends in it.  Returns the slots written."""
        rows, done, terminated, ids, next_obs = self._packed(data)
        n, t = done.shape
        starts = torch.ones(n, t, dtype=torch.bool)
        starts[:, 1:] = (ids[:, 1:] != ids[:, :-1]) | done[:, :-1]
        rows, done, terminated, ids = rows.flatten(0, 1), done.flatten(), terminated.flatten(), ids.flatten()
        next_obs = next_obs.flatten(0, 1)
        first = starts.flatten().nonzero().flatten()
        last = torch.cat([first[1:], torch.tensor([n * t])]) - 1
        width = self._storage.width
        # each segment's stream, whether it ends its episode, how, and its episode's V(s_T): one read each, not
        # one per segment (a batch holds a segment per env and one more per episode that ends in it)
        segments = zip(first.tolist(), (last + 1).tolist(), ids[first].tolist(), done[last].tolist(),
                       terminated[last].tolist(), rows[last, width + 1].tolist(), strict=True)
        complete: list[Episode] = []
        for start, end, key, ends, terminal, final_value in segments:
            chunks = self._staging.setdefault(key, [])
            chunks.append(rows[start:end])
            if ends:
                del self._staging[key]
                ep_rows = torch.cat(chunks) if len(chunks) > 1 else chunks[0]
                values = ep_rows[:, width]
                complete.append(Episode(
                    rows=ep_rows[:, :width],
                    final_observation=next_obs[end - 1],
                    truncated=not terminal,
                    values=None if torch.isnan(values).any() else values,
                    final_value=None if math.isnan(final_value) else final_value,
                ))
            elif sum(c.shape[0] for c in chunks) > self._storage.max_episode_steps:
                raise ValueError(f"an episode grew past max_episode_steps={self._storage.max_episode_steps}")
        return self._storage.add_episodes(complete)

    @property
    def staged_steps(self) -> int:
        """Steps waiting in the staging area (episodes not finished yet)."""
        return sum(c.shape[0] for chunks in self._staging.values() for c in chunks)

    def _empty(self, empty_write_count: bool = True) -> None:
        self._staging.clear()

    def state_dict(self) -> dict:
        """The staged steps, keyed by trajectory id: restoring them continues the same collector stream.  A
        resumed run starts a new stream (see :func:`without_episodes_in_flight`)."""
        return {"staging": {str(k): torch.cat(v) for k, v in self._staging.items()}}

    def load_state_dict(self, state_dict: dict) -> None:
        self._staging = {int(k): [v.clone()] for k, v in state_dict["staging"].items()}

    def dumps(self, path):
        raise NotImplementedError("checkpoint ReFERReplayBuffer with state_dict() / torch.save")

    def loads(self, path):
        raise NotImplementedError("checkpoint ReFERReplayBuffer with state_dict() / torch.save")


#: the reward and state standardisations a memory offers (see `ReFERReplayBuffer`)
STANDARDISATIONS = ("rms", "smarties")


def smarties_moments_update(mean: float, std: float, data_mean: float, data_second: float, rate: float
                            ) -> tuple[float, float]:
    """smarties' running standardisation (52b615d, `ReplayMemory/MemoryProcessing.cpp` updateRewardsStats): with
    ``d = x - mean`` over the memory (``E[x]``, ``E[x^2]`` given) and rate ``w``,

        mean' = mean + w E[d];   var = E[d^2] - E[d]^2 (2w - w^2);   std' = std + w (sqrt(var) - std)

    so ``w = 1`` gives the memory's exact mean and (centred) std.  The variance is floored at float32's eps, as
    smarties floors it.  Returns ``(mean', std')``."""
    first = data_mean - mean
    second = data_second - 2.0 * mean * data_mean + mean * mean
    var = max(second - first * first * (2.0 * rate - rate * rate), float(torch.finfo(torch.float32).eps))
    return mean + rate * first, std + rate * (math.sqrt(var) - std)


def without_episodes_in_flight(buffer_state: dict) -> dict:
    """A :class:`ReFERReplayBuffer` state (``state_dict()``) with the writer's staging area emptied.

    Why: a run resumed from a checkpoint builds a new collector, whose trajectory counter starts again at 0, and
    its envs restart the episodes that were in flight.  Restored as they are, the checkpoint's unfinished
    episodes would wait under trajectory ids that the new collector hands out again later, and the writer would
    splice a new episode onto an old one's steps (a corrupted episode per id, or "an episode grew past
    max_episode_steps" once the two together are too long).  Those episodes never finish, so their steps go.
    """
    if "_writer" not in buffer_state:
        raise KeyError("not a ReFERReplayBuffer state_dict (no '_writer' entry)")
    return {**buffer_state, "_writer": {**buffer_state["_writer"], "staging": {}}}


class ReFERReplayBuffer(ReplayBuffer):
    """Remember-and-Forget Experience Replay memory (Novati & Koumoutsakos 2019) as a TorchRL replay buffer.

    * ``extend(collector_batch)``: assembles whole episodes (see :class:`EpisodeWriter`), FIFO-evicts whole
      episodes beyond ``capacity`` steps.
    * ``sample()``: ``batch_size`` distinct steps, uniformly, with the stored behaviour ``loc``/``scale``, the
      current Retrace target (``"retrace_target"``), the storage ``"index"`` and the current ``beta``/``c_max``
      (``"refer_beta"``/``"refer_c_max"``, per sample).
    * ``update_replayed(sample)`` after the gradient step (the loss wrote ``"importance_weight"`` and
      ``"state_value"`` into the sample): stores ``rho``/``V``, updates the far-policy fraction of the whole memory,
      ``beta`` and ``c_max``, refreshes the Retrace targets of the sampled episodes; every
      ``full_recompute_interval`` steps rescales rewards by their RMS, moves the observation normaliser and
      recomputes every target.

    Args:
        capacity: ``N`` stored steps.  max_episode_steps: the longest possible episode.  gamma: discount.
        clip, anneal, tolerance, eta, beta: ReF-ER's ``C``, ``A``, ``D``, ``eta`` and the initial ``beta``.
        value_network: module writing ``"state_value"`` from ``"observation"``, used (without grad) for
            ``V(s_T)`` of truncated episodes.  obs_normalizer: the policy's :class:`ObservationNormalizer`.
        obs_norm_weight: weight of each periodic normaliser update (1 for the first, at the start of training).
        standardisation: how rewards and states are standardised (`STANDARDISATIONS`).  ``"rms"`` (default):
            rewards scaled by ``1 / RMS``, recomputed exactly at every full pass (smarties before 2020-03-06), the
            normaliser moved by ``obs_norm_weight``.  ``"smarties"``: rewards centred and scaled, ``(r - mu) /
            sigma``, with ``mu``, ``sigma`` exact over the memory when training starts, then moved at every full
            pass at rate ``min(1, 10 lr_k)``, ``lr_k = lr / (1 + lr_anneal k)``, and the normaliser at the same
            rate (smarties 52b615d, `ReplayMemory/MemoryProcessing.cpp` updateRewardsStats).
        lr, lr_anneal: the learning rate and its annealing, for the rate of ``"smarties"`` standardisation.
        bootstrap_timeouts: a timed-out episode bootstraps ``V(s_T)`` (default: smarties' ``sendLastState``);
            False: it is stored as terminated, ``V(s_T) = 0`` (``sendTermState``).
        seed: seeds the buffer's own ``torch.Generator`` (sampling).
        compile: ``torch.compile`` the two per-step kernels (minibatch gather + targets, post-step update).
        storage_cls: the :class:`EpisodeStorage` class (or a factory with its signature) to build the memory with,
            e.g. one whose tensors live in a region shared by stacked runs (``navrl.experiment.stacked_runs``).
    """

    def __init__(
        self,
        capacity: int = 2**18,
        *,
        batch_size: int = 256,
        max_episode_steps: int = 1000,
        gamma: float = 0.995,
        clip: float = 4.0,
        anneal: float = 5e-7,
        tolerance: float = 0.1,
        eta: float = 1e-4,
        beta: float = 1.0,
        full_recompute_interval: int = 1000,
        far_recount_interval: int = 100,
        value_network: TensorDictModuleBase | None = None,
        obs_normalizer: ObservationNormalizer | None = None,
        obs_norm_weight: float = 1e-3,
        standardisation: str = "rms",
        lr: float = 1e-4,
        lr_anneal: float = 5e-7,
        bootstrap_timeouts: bool = True,
        block_size: int = 16,
        keys: ReFERKeys | None = None,
        seed: int = 0,
        compile: bool = False,
        storage_cls: Callable[..., EpisodeStorage] = EpisodeStorage,
    ):
        if standardisation not in STANDARDISATIONS:
            raise ValueError(f"unknown standardisation {standardisation!r}: choose one of {STANDARDISATIONS}")
        self.keys = keys or ReFERKeys()
        storage = storage_cls(
            capacity, max_episode_steps=max_episode_steps, gamma=gamma, block_size=block_size, compile=compile
        )
        super().__init__(
            storage=storage,
            sampler=DistinctUniformSampler(),
            writer=EpisodeWriter(self.keys),
            batch_size=batch_size,
            collate_fn=_identity,
            generator=torch.Generator().manual_seed(int(seed)),
        )
        self.schedule = ReFERSchedule(clip=clip, anneal=anneal, tolerance=tolerance, eta=eta, beta=beta)
        self.full_recompute_interval = int(full_recompute_interval)
        self.far_recount_interval = int(far_recount_interval)
        self.obs_norm_weight = float(obs_norm_weight)
        self.standardisation = standardisation
        self.lr, self.lr_anneal = float(lr), float(lr_anneal)
        storage.bootstrap_timeouts = bool(bootstrap_timeouts)
        self.obs_normalizer = obs_normalizer
        self.value_network = value_network
        self.training_started = False

    # -- attachments ----------------------------------------------------------------------------------------
    @property
    def value_network(self) -> TensorDictModuleBase | None:
        return self._value_network

    @value_network.setter
    def value_network(self, module: TensorDictModuleBase | None) -> None:
        self._value_network = module
        self._storage.value_fn = None if module is None else self._state_values

    @torch.no_grad()
    def _state_values(self, observation: Tensor) -> Tensor:
        parameters = getattr(self._value_network, "parameters", None)
        parameter = None if parameters is None else next(parameters(), None)
        device = observation.device if parameter is None else parameter.device
        td = TensorDict({self.keys.observation: observation.to(device)}, batch_size=observation.shape[:1])
        return self._value_network(td).get(self.keys.state_value).reshape(-1).to(observation.device)

    # -- read-outs ------------------------------------------------------------------------------------------
    @property
    def beta(self) -> float:
        return self.schedule.beta

    @property
    def c_max(self) -> float:
        return self.schedule.c_max

    @property
    def gradient_steps(self) -> int:
        return self.schedule.step

    @property
    def far_fraction(self) -> float:
        """Fraction of stored steps whose last ``rho`` is outside ``[1/c_max, c_max]``."""
        n = len(self._storage)
        return self._storage.far_count / n if n else 0.0

    @property
    def num_episodes(self) -> int:
        return self._storage.num_episodes

    # -- the ReF-ER cycle ------------------------------------------------------------------------------------
    def start_training(self) -> None:
        """Once, before the first sample: exact reward RMS and observation moments from memory, all targets."""
        if self.training_started:
            return
        if len(self._storage) == 0:
            raise RuntimeError("the replay memory is empty: collect (warm up) before sampling")
        self.training_started = True
        self._storage.c_max = self.schedule.c_max
        self.refresh_statistics(weight=1.0)

    def statistics_rate(self) -> float:
        """The rate the ``"smarties"`` standardisation moves its moments at now: ``min(1, 10 lr_k)``."""
        return min(1.0, 10.0 * float(annealed(self.lr, self.schedule.step, self.lr_anneal)))

    def refresh_statistics(self, weight: float | None = None) -> None:
        """Reward standardisation and normaliser moments from the memory (``weight`` 1: exactly its moments; None:
        the periodic update of `standardisation`), then recompute every target."""
        storage = self._storage
        if self.standardisation == "rms":
            storage.reward_scale = 1.0 / (storage.reward_rms() + 1e-7)
            obs_weight = self.obs_norm_weight if weight is None else weight
        else:
            rate = self.statistics_rate() if weight is None else float(weight)
            mean, std = smarties_moments_update(storage.reward_shift, 1.0 / storage.reward_scale,
                                                *storage.reward_moments(), rate)
            storage.reward_shift, storage.reward_scale = mean, 1.0 / std
            obs_weight = rate
        if self.obs_normalizer is not None:
            mean, std = storage.observation_moments()
            self.obs_normalizer.update_(mean, std, obs_weight)
        storage.recompute_all()

    def sample(self, batch_size: int | None = None, return_info: bool = False):
        """``batch_size`` distinct stored steps with their current Retrace targets and ``beta``/``c_max``."""
        self.start_training()
        n = self._batch_size if batch_size is None else int(batch_size)
        index, info = self._sampler.sample(self._storage, n)
        td = self._storage.get(index, _trusted=isinstance(self._sampler, DistinctUniformSampler))
        td.set(self.keys.beta, torch.full((n,), self.schedule.beta))
        td.set(self.keys.c_max, torch.full((n,), self.schedule.c_max))
        return (td, info) if return_info else td

    def update_replayed(self, sample: TensorDictBase) -> None:
        """After a gradient step on ``sample``: store ``rho``/``V``, refresh targets, advance ``beta``/``c_max``."""
        k = self.keys
        storage = self._storage
        truncated_ends = storage.write_replay(
            sample.get(k.index),
            sample.get(k.importance_weight).detach(),
            sample.get(k.state_value).detach(),
            sample.get(k.retrace_target),
        )
        self.finish_replay_update(truncated_ends)

    def finish_replay_update(self, truncated_ends: Tensor) -> None:
        """The rest of :meth:`update_replayed` once the sampled ``rho``/``V`` are stored (``write_replay``):
        ``V(s_T)`` of the sampled truncated episode ends, then ``beta``, ``c_max`` and the periodic full passes.

        Public so that a caller that stores the replayed fields itself (stacked runs write every run's memory with
        one batched kernel, ``navrl.experiment.stacked_runs``) finishes the step exactly as ``update_replayed`` does.
        """
        storage = self._storage
        if truncated_ends.numel() and storage.value_fn is not None:
            storage.refresh_final_values(truncated_ends)
        self.schedule.advance(self.far_fraction)
        storage.c_max = self.schedule.c_max
        step = self.schedule.step
        if step % self.full_recompute_interval == 0:
            self.refresh_statistics()
        elif step % self.far_recount_interval == 0:
            storage.recount_far()

    def recompute_all(self) -> None:
        """Recompute ``V(s_T)`` of truncated episodes and every Retrace target (done every 1000 steps anyway)."""
        self._storage.recompute_all()

    def retrace_targets(self, index: Tensor) -> Tensor:
        """Current Retrace targets at storage slots ``index``."""
        return self._storage.targets(index)

    # -- checkpointing ---------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = super().state_dict()
        state["refer"] = {"schedule": self.schedule.state_dict(), "training_started": self.training_started}
        return state

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        self.schedule.load_state_dict(state_dict["refer"]["schedule"])
        self.training_started = bool(state_dict["refer"]["training_started"])
