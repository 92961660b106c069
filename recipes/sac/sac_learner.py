"""SAC behind the run layer: one run's learner (`SACLearner`) and K runs trained as one stack (`StackedSACGroup`).

`SACLearner.update` is the whole algorithm per collected batch: store it, then once the memory holds
`init_random_frames` transitions take `utd_ratio` gradient steps per new transition (sample, TorchRL's
`SACLoss`, backward, finite check, Adam, Polyak update of the target critics).

`StackedSACGroup` trains K such runs (seeds) in one process, one gradient step for all of them.  The K runs'
loss parameters (actor, critics, target critics, log α) are stacked, leading dim K, in one TensorDict; one
template `SACLoss` is evaluated on each run's slice and minibatch under ``torch.vmap`` (``TensorDict.to_module``
swaps the slice in, the way TorchRL's losses evaluate their critic ensembles); then one backward, K independent
Adams in one fused call (`navrl.vracer.stacked_adam.StackedAdam`) and the Polyak update of the stacked targets.
It saves the host code around K steps, not their matrix products (60 % of a step on one core): measured by
``python benchmarks/bench_sac_step.py --stacked 5``.

Is a stacked run a single run?  Its step's arithmetic is (``tests/test_sac_stacked.py`` holds a stacked step to K
single steps on the same minibatches and noise, to float32 rounding: the runs' Adams are torch's fused kernel, a
single run's the for-loop one).  Its draws are not bit for bit: the runs' minibatches and the actor's sampling noise
come from the stack's learning stream (seeded by the runs' seeds, saved with every checkpoint), in another order
than K processes would draw them (the same distributions; the noise independent across runs, vmap's
``randomness="different"``).  Each run collects in its own RNG stream (`navrl.experiment.stacked_runs.RunRNG`), and
its checkpoint is a single run's (`SACLearner.state_dict`): a stacked run resumes alone or in a stack.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from sac_factories import (
    TRANSITION_KEYS,
    SACConfig,
    make_actor,
    make_loss,
    make_optimizer,
    make_qvalue,
    make_replay_buffer,
    optimizer_groups,
)
from tensordict import TensorDict, TensorDictBase

from envs.navigation import NavigationConfig
from navrl.experiment.export import policy_payload
from navrl.experiment.learner import finite_step
from navrl.experiment.stacked_runs import RunRNG, StackedGroup, check_stackable
from navrl.vracer.learner import NonFiniteError, all_finite
from navrl.vracer.stacked_adam import StackedAdam

__all__ = ["LOSS_KEYS", "SACLearner", "StackedSACGroup", "StackedSACRun"]

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_alpha")
#: what a stacked step returns per run: the three losses, then alpha and the policy's entropy (as `SACLoss` does)
STEP_KEYS = (*LOSS_KEYS, "alpha", "entropy")


class SACLearner:
    """SAC behind the run layer's `navrl.experiment.learner.Learner` protocol."""

    algorithm = "sac"

    def __init__(self, cfg: SACConfig, task: NavigationConfig):
        self.cfg, self.task = cfg, task
        # 1. actor and critics, 2. loss and target update, 3. memory, 4. optimiser
        self.net, self.policy = make_actor(cfg, task)
        self.loss, self.target_update = make_loss(cfg, self.policy, make_qvalue(cfg, self.net))
        self.buffer = make_replay_buffer(cfg)
        self.optimizer = make_optimizer(cfg, self.loss)
        self.frames = self.steps_done = self.skipped_steps = 0
        self._last: TensorDictBase | None = None

    def observe(self, data: TensorDictBase) -> int:
        """Store the batch's transitions; returns the gradient steps now owed: `utd_ratio` per new transition once
        the memory holds `init_random_frames`, else none."""
        self.buffer.extend(data.reshape(-1).select(*TRANSITION_KEYS))
        self.frames += data.numel()
        if self.frames < self.cfg.init_random_frames:
            return 0
        return int(data.numel() * self.cfg.utd_ratio)

    def update(self, data: TensorDictBase) -> int:
        """Store the batch (`observe`), then take the gradient steps it owes."""
        steps = self.observe(data)
        for _ in range(steps):
            self.step()
        return steps

    def step(self) -> None:
        sample = self.buffer.sample()
        losses = self.loss(sample)
        total = sum(losses[k] for k in LOSS_KEYS)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        self.steps_done += 1
        if not finite_step(total, params, self.cfg.on_nonfinite, self.steps_done - 1):
            self.skipped_steps += 1
            return
        self.optimizer.step()
        self.target_update.step()
        self._last = losses.detach()

    def diagnostics(self) -> dict[str, float]:
        if self._last is None:
            return {}
        out = {f"loss/{k}": float(self._last[k]) for k in LOSS_KEYS}
        out |= {"sac/alpha": float(self._last["alpha"]), "sac/entropy": float(self._last["entropy"]),
                "train/lr": self.cfg.lr, "train/gradient_steps": self.steps_done,
                "train/memory_transitions": len(self.buffer)}
        return out

    def progress(self) -> dict[str, str]:
        # log alpha is a parameter (it requires grad): detached, so that float() does not warn on every update
        return {"steps": str(self.steps_done), "alpha": f"{float(self.loss.log_alpha.detach().exp()):.3f}"}

    # -- checkpoints ------------------------------------------------------------------------------------------
    def policy_payload(self) -> dict:
        kwargs = {"hidden": tuple(self.cfg.hidden), "activation": self.cfg.activation, "scale_lb": self.cfg.scale_lb,
                  "scale": "state"}
        return policy_payload(self.net, kwargs, self.cfg.sensors, self.task, self.cfg.sensor_noise, self.algorithm)

    def state_dict(self) -> dict:
        return {"buffer": self.buffer.state_dict(), "loss": self.loss.state_dict(),
                "optimizer": self.optimizer.state_dict(), "frames": self.frames, "steps_done": self.steps_done,
                "skipped_steps": self.skipped_steps}

    def load(self, checkpoint: dict) -> None:
        state = checkpoint["learner"]
        self.net.load_state_dict(checkpoint["policy"]["net"])
        self.loss.load_state_dict(state["loss"])
        self.buffer.load_state_dict(state["buffer"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.frames, self.steps_done = int(state["frames"]), int(state["steps_done"])
        self.skipped_steps = int(state["skipped_steps"])


class StackedSACRun(SACLearner):
    """Run ``index`` of a `StackedSACGroup` as the loop sees a run's learner: a whole `SACLearner` (its memory, the
    actor its collector runs, its diagnostics and checkpoints) whose weights and Adam state the group's stacked
    step moves.  It does not learn alone (`update` refuses)."""

    def __init__(self, group: StackedSACGroup, index: int, cfg: SACConfig, task: NavigationConfig):
        super().__init__(cfg, task)
        self.group, self.index = group, index
        self.owed = 0
        self.last: tuple[TensorDictBase, int] | None = None  # the last stacked step's outputs and this run's row

    def observe(self, data: TensorDictBase) -> int:
        self.owed = super().observe(data)
        return self.owed

    def update(self, data: TensorDictBase) -> int:
        raise TypeError("a stacked run learns with its stack: StackedSACGroup.update({run: batch, ...})")

    def diagnostics(self) -> dict[str, float]:
        if self.last is not None:
            out, row = self.last
            self._last = out[row]
        return super().diagnostics()

    def state_dict(self) -> dict:
        self.group.export_run(self.index)
        return super().state_dict()

    def load(self, checkpoint: dict) -> None:
        super().load(checkpoint)
        self.group.import_run(self.index)


@contextmanager
def _vmappable_normal() -> Iterator[None]:
    """torch.distributions' Normal draws its reparametrised noise in place (``torch.empty(shape).normal_()``), which
    ``vmap(randomness="different")`` refuses for a tensor without the vmapped dim; ``torch.randn(shape)`` draws the
    same numbers out of place (the test holds it to that), and vmap gives each run its own.  Swapped in for the
    stacked loss only."""
    import torch.distributions.normal as normal

    original = normal._standard_normal
    normal._standard_normal = lambda shape, dtype, device: torch.randn(shape, dtype=dtype, device=device)
    try:
        yield
    finally:
        normal._standard_normal = original


class StackedSACGroup(StackedGroup):
    """K SAC runs as one `LearnerGroup` (module docstring): each run a `StackedSACRun`, built from its seed exactly
    as a single run's learner; their loss parameters stacked; one gradient step for every run that owes one.

    Args:
        configs: one `SACConfig` per run, differing only in `navrl.experiment.stacked_runs.PER_RUN_FIELDS`.
        task: the task they train on.
        randomness: vmap's randomness for the actor's sampling noise: ``"different"`` (each run its own; training)
            or ``"same"`` (every run the noise a single run would draw; for tests).
    """

    def __init__(self, configs: list[SACConfig], task: NavigationConfig, randomness: str = "different"):
        check_stackable(configs)
        super().__init__()
        self.members: list[StackedSACRun] = []
        for k, cfg in enumerate(configs):
            self.members.append(StackedSACRun(self, k, cfg, task))
            self.add_stream()
        self.start_streams()
        self.cfg = configs[0]
        self.names = [c.run_name for c in configs]
        for m in self.members:  # SACLoss registers its target-entropy buffer on first use: every run's now, alike
            m.loss.target_entropy  # noqa: B018
        # every run's loss tensors, aliasing its modules' (what its actor acts with and its checkpoint saves)
        self._own = [TensorDict.from_module(m.loss, as_module=False) for m in self.members]
        with torch.no_grad():
            self.params = torch.stack([td.detach().clone() for td in self._own]).contiguous()
        key_of = {t.data_ptr(): key for key, t in self._own[0].items(include_nested=True, leaves_only=True)}
        self._trainable = [key_of[p.data_ptr()] for group in optimizer_groups(self.members[0].loss) for p in group]
        leaves = [self.params.get(key).requires_grad_(True) for key in self._trainable]
        self.optimizer = StackedAdam(leaves, lr=self.cfg.lr)  # torch.optim.Adam's defaults, as make_optimizer's
        target, source = self.params.get("target_qvalue_network_params"), self.params.get("qvalue_network_params")
        self._polyak = [(target.get(k), source.get(k)) for k in target.keys(include_nested=True, leaves_only=True)]
        self._template = copy.deepcopy(self.members[0].loss)  # evaluated on each run's slice
        self._template._make_vmap()  # its own critic ensemble calls (deepcopy keeps member 0's functions)
        self._losses = torch.vmap(self._run_losses, (0, 0), randomness=randomness)
        # the stack's learning stream (minibatches and the actor's noise), from the runs' seeds; saved with each run
        seed = int(hashlib.sha256(" ".join(str(c.seed) for c in configs).encode()).hexdigest()[:15], 16)
        self._learning = RunRNG(torch.Generator().manual_seed(seed).get_state())

    def _run_losses(self, params: TensorDictBase, batch: TensorDictBase) -> torch.Tensor:
        """One run's `SACLoss` outputs (`STEP_KEYS`) with its parameters swapped into the template."""
        loss = self._template
        loss.__dict__.pop("_cache", None)  # SACLoss caches its detached critic parameters: this run's, not the last
        with params.to_module(loss):
            out = loss(batch)
        loss.__dict__.pop("_cache", None)
        return torch.stack([out[k] for k in STEP_KEYS])

    def step(self, runs: list[int]) -> TensorDictBase:
        """One gradient step of each run in `runs` (sorted, distinct); their `STEP_KEYS`, ``[len(runs)]``."""
        n = len(runs)
        selected = None if n == len(self.members) else torch.tensor(runs)
        params = self.params if selected is None else self.params[selected]
        with self._learning:
            batch = torch.stack([self.members[k].buffer.sample() for k in runs])
            with _vmappable_normal():
                out = self._losses(params, batch)
        total = out[:, : len(LOSS_KEYS)].sum()
        self.optimizer.zero_grad()
        total.backward()
        if not all_finite([total.detach(), *(p.grad for p in self.optimizer.params)]):
            self._non_finite(runs, out.detach())
        self.optimizer.step(runs, [self.cfg.lr] * n)
        self._soft_update(selected)
        return TensorDict(dict(zip(STEP_KEYS, out.detach().unbind(-1), strict=True)), batch_size=[n])

    @torch.no_grad()
    def _soft_update(self, selected: torch.Tensor | None) -> None:
        """TorchRL's `SoftUpdate`: target ← eps · target + (1 − eps) · critic, for the runs that stepped."""
        weight = 1.0 - self.cfg.target_update_polyak
        for target, source in self._polyak:
            if selected is None:
                target.lerp_(source, weight)
            else:
                target.index_copy_(0, selected, target.index_select(0, selected).lerp_(source.index_select(0, selected),
                                                                                        weight))

    def _non_finite(self, runs: list[int], out: torch.Tensor) -> None:
        bad = [runs[i] for i in (~torch.isfinite(out[:, : len(LOSS_KEYS)])).any(-1).nonzero().flatten().tolist()]
        step = self.members[(bad or runs)[0]].steps_done
        raise NonFiniteError("loss" if bad else "gradient", step,
                             f" of {', '.join(self.names[k] for k in bad) or 'stacked runs ' + ', '.join(self.names)}",
                             stacked=True)

    @torch.no_grad()
    def after_steps(self) -> None:
        """The stacked weights into each run's own modules: its collector acts with them."""
        for k, own in enumerate(self._own):
            own.update_(self.params[k])

    def rng_state(self, index: int) -> dict:
        """Run ``index``'s collection stream, and the stack's learning stream (``"learner"``)."""
        return {**super().rng_state(index), "learner": self._learning.state.clone()}

    def set_rng_state(self, index: int, state: dict) -> None:
        """Restore run ``index``'s stream; the learning stream from its checkpoint when it has one (a single run's
        has none: the seeded stream stands; the runs' checkpoints, saved at different episodes, hold different
        snapshots of it: the last run loaded gives it)."""
        super().set_rng_state(index, state)
        if "learner" in state:
            self._learning.state = state["learner"].clone()

    # -- one run's state in a single run's format -------------------------------------------------------------
    def export_run(self, index: int) -> None:
        """Run ``index``'s weights and Adam state into its `SACLearner`'s modules and optimiser (for its checkpoint)."""
        with torch.no_grad():
            self._own[index].update_(self.params[index])
        member = self.members[index]
        state = member.optimizer.state_dict()
        ids = [pid for group in state["param_groups"] for pid in group["params"]]
        stacked = self.optimizer.run_state_dict(index)["state"]
        state["state"] = {pid: stacked[j] for j, pid in enumerate(ids)} if stacked else {}
        member.optimizer.load_state_dict(state)

    def import_run(self, index: int) -> None:
        """Run ``index``'s weights and Adam state from its `SACLearner` (after it loaded a checkpoint)."""
        with torch.no_grad():
            self.params[index].update_(self._own[index])
        state = self.members[index].optimizer.state_dict()
        ids = [pid for group in state["param_groups"] for pid in group["params"]]
        self.optimizer.load_run_state_dict(index, {
            "state": {j: state["state"][pid] for j, pid in enumerate(ids) if pid in state["state"]},
            "param_groups": [{"lr": state["param_groups"][0]["lr"], "params": list(range(len(ids)))}]})
