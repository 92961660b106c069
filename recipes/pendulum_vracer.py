"""V-RACER + ReF-ER on gymnasium's Pendulum-v1, built from navrl's TorchRL pieces.

    python recipes/pendulum_vracer.py            # defaults: the budget of the learning test
    python recipes/pendulum_vracer.py --help

Pendulum hyper-parameters differ from the paper's navigation ones: lr 1e-3 (paper 1e-4), gamma 0.99 (0.995),
memory 2^15 (2^18), tanh trunk; C, D, A, B = 256 and F = 1 are the paper's.
"""

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, RewardSum, TransformedEnv
from torchrl.record.loggers import CSVLogger

from navrl.vracer.learner import VRACERTrainer, evaluate_policy
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer


def main(argv=None) -> float:
    parser = argparse.ArgumentParser(description="V-RACER + ReF-ER on Pendulum-v1")
    parser.add_argument("--frames", type=int, default=50_000, help="environment steps (= gradient steps + warm-up)")
    parser.add_argument("--warmup", type=int, default=5_000, help="N_min: transitions before the first step")
    parser.add_argument("--memory", type=int, default=2**15, help="N: replay memory size in steps")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--compile", action="store_true", help="torch.compile the loss and the buffer kernels")
    parser.add_argument("--log-dir", default="runs/pendulum_vracer")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)

    env = TransformedEnv(GymEnv("Pendulum-v1"), RewardSum())  # RewardSum: each episode's return, for the log
    env.set_seed(args.seed)
    actor_critic = make_actor_critic(3, 1, action_spec=env.action_spec, activation="tanh")
    buffer = ReFERReplayBuffer(args.memory, batch_size=256, max_episode_steps=200, gamma=args.gamma,
                               value_network=actor_critic.value, obs_normalizer=actor_critic.net.normalizer,
                               seed=args.seed, compile=args.compile)
    loss = VRACERLoss(actor_critic.module, compile=args.compile)
    optimizer = torch.optim.Adam(actor_critic.net.parameters(), lr=args.lr, fused=True)
    collector = Collector(env, actor_critic.policy, frames_per_batch=200, total_frames=args.frames,
                          auto_register_policy_transforms=False)
    logger = CSVLogger("pendulum_vracer", log_dir=args.log_dir)
    trainer = VRACERTrainer(buffer, loss, optimizer, warmup_frames=args.warmup)  # F = 1 transition per step

    history = trainer.train(collector, logger=logger, log_interval=1000, progress=True)
    collector.shutdown()
    for row in history[9::10]:  # every 10,000 gradient steps
        print(f"step {row['train/gradient_steps']:6d}  frames {row['train/frames']:7d}  return "
              f"{row.get('train/episode_return', float('nan')):8.1f}  beta {row['refer/beta']:.3f}  "
              f"far {row['refer/far_fraction_memory']:.3f}", flush=True)

    eval_env = GymEnv("Pendulum-v1")
    eval_env.set_seed(10_000 + args.seed)
    returns = evaluate_policy(eval_env, actor_critic.policy, episodes=args.eval_episodes)
    mean = sum(returns) / len(returns)
    print(f"mean return of the deterministic policy over {len(returns)} episodes: {mean:.1f}")
    return mean


if __name__ == "__main__":
    main()
