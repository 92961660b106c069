"""The per-step reward's mean and std under headings drawn as the initial V-RACER policy draws them, N(0, √0.2), on
the published task: what smarties' reward centring subtracts and divides by over the first full memory.

    python benchmarks/initial_reward_moments.py [--sensors flow_blind] [--transitions 28377] [--seed 0]
"""

from __future__ import annotations

import argparse
import math

import torch

from envs.navigation import NavigationEnv


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sensors", default="flow_blind")
    p.add_argument("--transitions", type=int, default=28_377, help="smarties' N for flow-blind")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    env = NavigationEnv(64, sensors=args.sensors, task="published", seed=args.seed)
    td, rewards, seen = env.reset(), [], 0
    while seen < args.transitions:
        td["action"] = math.sqrt(0.2) * torch.randn(64, 1)
        out, td = env.step_and_maybe_reset(td)
        rewards.append(out["next", "reward"].flatten())
        seen += 64
    r = torch.cat(rewards).double()
    std = r.std(correction=0)
    print(f"{r.numel()} transitions: mean {r.mean():.3f}, std {std:.3f}; a reward of 0 centred: {-r.mean() / std:.3f}")


if __name__ == "__main__":
    main()
