"""Train a navigation swimmer with TorchRL's SAC: the same env, run layer, evaluations and files as V-RACER.

    python recipes/sac/train_sac.py --sensors velocity --task published           # 20,000 episodes
    python recipes/sac/train_sac.py --sensors flow_blind --episodes 4000 --seed 1
    python recipes/sac/train_sac.py --resume                                       # after a kill
    python recipes/evaluate.py runs/sac_velocity_seed0/policy.pt                  # like any policy

The story: an actor (squashed Gaussian heading) and two Q nets, TorchRL's `SACLoss` with its Polyak target
update, a uniform replay memory, one Adam — built in `sac_factories.py` — and `SACLearner.update`, which is the
whole algorithm per collected batch: store it, then once the memory holds `init_random_frames` transitions take
`utd_ratio` gradient steps per new transition (sample, loss, backward, finite check, Adam, target update).
`navrl.experiment.training.train` runs the rest (collectors, TensorBoard, periodic evaluation, checkpoints,
resume, fault handling, the exported policy, the summary), exactly as for V-RACER.  Hyper-parameters are
TorchRL's SAC defaults (`sac_factories.py` says which and the two changes); every one is a flag (--help).
"""

from __future__ import annotations

import sys

from sac_factories import (
    TRANSITION_KEYS,
    SACConfig,
    make_actor,
    make_loss,
    make_optimizer,
    make_qvalue,
    make_replay_buffer,
)
from tensordict import TensorDictBase

from envs.navigation import NavigationConfig
from navrl.experiment.export import policy_payload
from navrl.experiment.learner import finite_step
from navrl.experiment.training import main

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_alpha")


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

    def update(self, data: TensorDictBase) -> int:
        """Store the batch's transitions; then `utd_ratio` gradient steps per new transition once the memory
        holds `init_random_frames`."""
        self.buffer.extend(data.reshape(-1).select(*TRANSITION_KEYS))
        self.frames += data.numel()
        if self.frames < self.cfg.init_random_frames:
            return 0
        steps = int(data.numel() * self.cfg.utd_ratio)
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


if __name__ == "__main__":
    sys.exit(main(SACConfig(), SACLearner, description=__doc__))
