"""The generic training step/loop on a real TorchRL collector over Pendulum-v1: accounting, lr annealing,
logging, checkpoints, the recipe script, and (slow) the learning result."""

import io
import math
import os
import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymEnv
from torchrl.record.loggers import CSVLogger

from navrl.vracer.learner import VRACERTrainer, evaluate_policy
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


def _setup(frames, warmup, frames_per_step=1.0, lr_anneal=5e-7, logger=None, seed=0):
    """Network, memory, learner, and the generic loop over a Pendulum collector (call it to train)."""
    torch.manual_seed(seed)
    env = GymEnv("Pendulum-v1")
    env.set_seed(seed)
    ac = make_actor_critic(3, 1, action_spec=env.action_spec, activation="tanh")
    buffer = ReFERReplayBuffer(4000, batch_size=64, max_episode_steps=200, gamma=0.99, value_network=ac.value,
                               obs_normalizer=ac.net.normalizer, full_recompute_interval=100, seed=seed)
    loss = VRACERLoss(ac.net)
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=1e-3)
    collector = Collector(env, ac.policy, frames_per_batch=100, total_frames=frames,
                          auto_register_policy_transforms=False)
    trainer = VRACERTrainer(buffer, loss, optimizer, warmup_frames=warmup, frames_per_gradient_step=frames_per_step,
                            lr_anneal=lr_anneal)
    return ac, buffer, trainer, partial(trainer.train, collector, logger=logger, log_interval=100)


def test_smoke_training_accounting_annealing_and_logging(tmp_path):
    logger = CSVLogger("smoke", log_dir=str(tmp_path))
    ac, buffer, trainer, train = _setup(frames=1500, warmup=600, frames_per_step=2.0, lr_anneal=1e-3, logger=logger)
    history = train()
    assert trainer.frames == 1500
    assert buffer.gradient_steps == (1500 - 600) // 2  # F = 2 observed transitions per gradient step
    k = buffer.gradient_steps - 1  # lr of the last step: lr / (1 + A k)
    assert math.isclose(trainer.optimizer.param_groups[0]["lr"], 1e-3 / (1 + 1e-3 * k), rel_tol=1e-9)
    assert buffer.training_started and buffer.num_episodes == 7 and buffer.writer.staged_steps == 100
    # statistics came from the memory: the normaliser is no longer the identity
    assert not torch.allclose(ac.net.normalizer.scale, torch.ones(3))
    assert buffer.storage.reward_scale != 1.0
    last = history[-1]
    for key in ("refer/beta", "refer/c_max", "refer/far_fraction_memory", "refer/importance_weight", "refer/kl",
                "loss/loss_policy", "loss/loss_value", "loss/loss_kl", "refer/policy_scale", "train/lr"):
        assert math.isfinite(last[key]), key
    assert last["refer/c_max"] == pytest.approx(1 + 4 / (1 + 5e-7 * last["train/gradient_steps"]))
    assert (last["refer/reward_shift"], last["refer/reward_scale"]) == pytest.approx(
        (buffer.storage.reward_shift, buffer.storage.reward_scale)) and last["refer/reward_scale"] != 1.0
    beta_csv = tmp_path / "smoke" / "scalars" / "refer" / "beta.csv"
    rows = [line.split(",") for line in beta_csv.read_text().split()]
    assert [int(step) for step, _ in rows] == [100 * (i + 1) for i in range(len(history))]
    assert float(rows[-1][1]) == pytest.approx(last["refer/beta"])


@pytest.mark.numerics
def test_trainer_checkpoint_round_trip(tmp_path):
    ac, buffer, trainer, train = _setup(frames=1000, warmup=500)
    train()
    stream = io.BytesIO()
    torch.save(trainer.state_dict(), stream)
    stream.seek(0)
    ac2, buffer2, trainer2, _ = _setup(frames=1000, warmup=500, seed=1)
    trainer2.load_state_dict(torch.load(stream, weights_only=True))
    for p1, p2 in zip(ac.net.state_dict().values(), ac2.net.state_dict().values(), strict=True):
        assert torch.equal(p1, p2)
    assert buffer2.gradient_steps == buffer.gradient_steps and buffer2.beta == buffer.beta
    # identical next steps: same sample, same update
    out1, out2 = trainer.step(), trainer2.step()
    for key in ("loss_policy", "loss_value", "loss_kl"):
        assert torch.equal(out1[key], out2[key])


def test_evaluation_is_deterministic():
    ac, _, _, _ = _setup(frames=100, warmup=100)
    env = GymEnv("Pendulum-v1")
    env.set_seed(5)
    first = evaluate_policy(env, ac.policy, episodes=2)
    env.set_seed(5)
    assert evaluate_policy(env, ac.policy, episodes=2) == first and len(first) == 2


def test_recipe_runs_with_a_short_budget(tmp_path):
    cmd = [sys.executable, str(ROOT / "recipes" / "pendulum_vracer.py"), "--frames", "1200", "--warmup", "600",
           "--memory", "2000", "--eval-episodes", "2", "--log-dir", str(tmp_path)]
    env = dict(os.environ, OMP_NUM_THREADS="1", RL_LOGGING_LEVEL="WARNING")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "mean return of the deterministic policy over 2 episodes" in done.stdout
    help_text = subprocess.run([sys.executable, str(ROOT / "recipes" / "pendulum_vracer.py"), "--help"],
                               capture_output=True, text=True, timeout=120, env=env)
    assert help_text.returncode == 0 and "--frames" in help_text.stdout


@pytest.mark.slow
def test_pendulum_learns_better_than_minus_300(tmp_path):
    """The recipe's defaults: 50k frames (45k gradient steps at F = 1 after a 5k warm-up), 20 evaluation episodes.

    A random or untrained policy scores about -1200; -300 needs the pendulum swung up and held in most episodes.
    """
    sys.path.insert(0, str(ROOT / "recipes"))
    try:
        import pendulum_vracer
    finally:
        sys.path.pop(0)
    mean = pendulum_vracer.main(["--frames", "50000", "--eval-episodes", "20", "--seed", "0",
                                 "--log-dir", str(tmp_path)])
    assert mean > -300
