"""Train a navigation swimmer with TorchRL's PPO: the same env, run layer, evaluations and files as V-RACER.

    python recipes/ppo/train_ppo.py --sensors velocity --task published           # 20,000 episodes
    python recipes/ppo/train_ppo.py --sensors flow_blind --episodes 4000 --seed 1
    python recipes/ppo/train_ppo.py --resume                                       # after a kill
    python recipes/evaluate.py runs/ppo_velocity_seed0/policy.pt                  # like any policy

The story: an actor (squashed Gaussian heading, state-independent scale) and a critic, TorchRL's GAE and
`ClipPPOLoss`, one Adam — built in `ppo_factories.py` — and `PPOLearner.update`, the whole algorithm per
collected batch: advantages by GAE under the critic of the moment, then `ppo_epochs` passes of shuffled
minibatches (loss, backward, finite check, gradient clipping, Adam), the learning rate annealed with the
episodes seen.  `navrl.experiment.training.train` runs the rest (collectors, TensorBoard, periodic evaluation,
checkpoints, resume, fault handling, the exported policy, the summary), exactly as for V-RACER.
Hyper-parameters are TorchRL's PPO defaults (`ppo_factories.py`); every one is a flag (--help).
"""

from __future__ import annotations

import sys

import torch
from ppo_factories import PPOConfig, make_actor, make_critic, make_loss, make_optimizer
from tensordict import TensorDictBase

from envs.navigation import NavigationConfig
from navrl.experiment.export import policy_payload
from navrl.experiment.learner import finite_step
from navrl.experiment.training import main

LOSS_KEYS = ("loss_objective", "loss_critic", "loss_entropy")


class PPOLearner:
    """PPO behind the run layer's `navrl.experiment.learner.Learner` protocol."""

    algorithm = "ppo"

    def __init__(self, cfg: PPOConfig, task: NavigationConfig):
        self.cfg, self.task = cfg, task
        # 1. actor and critic, 2. loss and advantage, 3. optimiser
        self.net, self.policy = make_actor(cfg, task)
        self.critic = make_critic(cfg, self.net)
        self.loss, self.advantage = make_loss(cfg, self.policy, self.critic)
        self.optimizer = make_optimizer(cfg, self.loss)
        self.frames = self.steps_done = self.skipped_steps = self.episodes = 0
        self._last: TensorDictBase | None = None

    def update(self, data: TensorDictBase) -> int:
        """GAE on the batch (time is its last dimension), then `ppo_epochs` shuffled passes of minibatches."""
        cfg = self.cfg
        self.frames += data.numel()
        self.episodes += int(data.get(("next", "done")).sum())
        if cfg.anneal_lr:
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr * max(1.0 - self.episodes / cfg.episodes, 0.0)
        with torch.no_grad():
            data = self.advantage(data)
        flat = data.reshape(-1)
        steps = 0
        for _ in range(cfg.ppo_epochs):
            for idx in torch.randperm(flat.numel()).split(cfg.mini_batch_size):
                self.step(flat[idx])
                steps += 1
        return steps

    def step(self, batch: TensorDictBase) -> None:
        losses = self.loss(batch)
        total = sum(losses[k] for k in LOSS_KEYS)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        self.steps_done += 1
        if not finite_step(total, params, self.cfg.on_nonfinite, self.steps_done - 1):
            self.skipped_steps += 1
            return
        torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
        self.optimizer.step()
        self._last = losses.detach()

    def diagnostics(self) -> dict[str, float]:
        if self._last is None:
            return {}
        out = {f"loss/{k}": float(self._last[k]) for k in LOSS_KEYS}
        for k in ("entropy", "kl_approx", "clip_fraction", "ESS"):
            if k in self._last.keys():
                out[f"ppo/{k}"] = float(self._last[k])
        return out | {"train/lr": float(self.optimizer.param_groups[0]["lr"]), "train/gradient_steps": self.steps_done}

    def progress(self) -> dict[str, str]:
        return {"steps": str(self.steps_done), "lr": f"{self.optimizer.param_groups[0]['lr']:.1e}"}

    # -- checkpoints ------------------------------------------------------------------------------------------
    def policy_payload(self) -> dict:
        kwargs = {"hidden": tuple(self.cfg.hidden), "activation": self.cfg.activation, "scale_lb": self.cfg.scale_lb,
                  "scale": "independent"}
        return policy_payload(self.net, kwargs, self.cfg.sensors, self.task, self.cfg.sensor_noise, self.algorithm)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "frames": self.frames,
                "steps_done": self.steps_done, "skipped_steps": self.skipped_steps, "episodes": self.episodes}

    def load(self, checkpoint: dict) -> None:
        state = checkpoint["learner"]
        self.net.load_state_dict(checkpoint["policy"]["net"])
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.frames, self.steps_done = int(state["frames"]), int(state["steps_done"])
        self.skipped_steps, self.episodes = int(state["skipped_steps"]), int(state["episodes"])


if __name__ == "__main__":
    sys.exit(main(PPOConfig(), PPOLearner, description=__doc__))
