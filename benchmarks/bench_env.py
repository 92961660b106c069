"""Environment throughput: swimmer-steps/s of the batched TorchRL env against gymnasium's SyncVectorEnv.

    python benchmarks/bench_env.py [--threads 2] [--sensors velocity] [--device cpu]

For batch sizes 1, 64, 1024 and 16384: `env.step` (no resets) and `env.step_and_maybe_reset` (what collectors
call, with partial resets of finished swimmers), each with a naive-heading action computed outside the timing.
Then 64 copies of the single-swimmer gymnasium env in a SyncVectorEnv, and the ratio at 64 swimmers.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import envs  # noqa: F401
from envs.navigation import NavigationEnv


def timed(fn, steps: int, repeats: int = 3) -> float:
    """Best seconds per call."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            fn()
        best = min(best, (time.perf_counter() - start) / steps)
    return best


def bench_batched(n: int, sensors: str, device: str) -> tuple[float, float]:
    env = NavigationEnv(n, sensors=sensors, device=device, seed=0)
    td = env.reset()
    action = torch.full((n, 1), 1.2, device=device)
    sync = torch.cuda.synchronize if env.device.type == "cuda" else (lambda: None)
    steps = max(20, min(400, 200_000 // n))

    state = {"td": td}

    def plain():
        t = state["td"]
        t["action"] = action
        state["td"] = env.step(t)["next"]
        sync()

    for _ in range(5):
        plain()
    env.reset()
    state["td"] = env.reset()
    t_plain = timed(plain, steps)

    state["td"] = env.reset()

    def auto():
        t = state["td"]
        t["action"] = action
        _, state["td"] = env.step_and_maybe_reset(t)
        sync()

    for _ in range(5):
        auto()
    t_auto = timed(auto, steps)
    return n / t_plain, n / t_auto


def bench_gym_vector(n: int, sensors: str) -> float:
    vec = gym.vector.SyncVectorEnv([lambda: gym.make("navrl/CylinderWake-v0", sensors=sensors) for _ in range(n)])
    vec.reset(seed=0)
    action = np.full((n, 1), 1.2, dtype=np.float32)

    def step():
        vec.step(action)

    for _ in range(5):
        step()
    return n / timed(step, 100)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sensors", default="velocity")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", type=int, nargs="*", default=[1, 64, 1024, 16384])
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"sensors={args.sensors} threads={torch.get_num_threads()} device={args.device}")
    print(f"{'swimmers':>9s} {'env.step steps/s':>18s} {'step_and_maybe_reset':>22s}")
    rates = {}
    for n in args.sizes:
        plain, auto = bench_batched(n, args.sensors, args.device)
        rates[n] = plain
        print(f"{n:9d} {plain:18,.0f} {auto:22,.0f}")
    gym_rate = bench_gym_vector(64, args.sensors)
    print(f"gymnasium SyncVectorEnv x64: {gym_rate:,.0f} swimmer-steps/s")
    if 64 in rates:
        print(f"batched env / SyncVectorEnv at 64 swimmers: {rates[64] / gym_rate:.1f}x")
    if 16384 in rates:
        print(f"batched env at 16384 / SyncVectorEnv x64: {rates[16384] / gym_rate:.0f}x")


if __name__ == "__main__":
    main()
