"""Gradient steps per second at B = 256: bare eager MLP + Adam versus the full V-RACER + ReF-ER step.

The full step is: sample B distinct steps from a full 2^18-step memory, gather them with their current Retrace
targets, forward, surrogate loss, backward, Adam, then the in-place buffer update (rho, V, far-policy count,
beta, c_max, Retrace coefficients and block summaries of the sampled episodes), i.e. ``VRACERTrainer.step``.
Variants (eager / fused Adam / compiled loss / compiled buffer kernels / compiled Adam / the fused step of
`navrl.vracer.fused_step`, one step per graph and a run's batch of 128 steps, 4 per graph, which is what a run
with ``compile=True`` takes) are timed interleaved,
best of several rounds, so that a loaded machine biases them alike.  Also timed: the per-step Retrace
recompute of the sampled episodes done literally (padded backward scan over their prefixes), for comparison
with the blocked solver the memory uses.

    python benchmarks/bench_vracer_step.py [--threads 1] [--episode-steps 400] [--activation tanh] [--profile 300]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import torch
from tensordict import TensorDict

from navrl.vracer.fused_step import FusedVRACERStep
from navrl.vracer.learner import VRACERTrainer
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer
from navrl.vracer.retrace import retrace_targets


def synthetic_batch(n_envs: int, steps: int, episode_steps: int, obs_dim: int, action_dim: int, seed: int):
    """Collector-shaped data: ``n_envs`` rows of ``steps`` steps, episodes of ``episode_steps``, half truncated."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(steps).expand(n_envs, steps)
    ids = torch.arange(n_envs).unsqueeze(-1) * (steps // episode_steps + 1) + t // episode_steps
    done = ((t + 1) % episode_steps == 0).unsqueeze(-1)
    odd = (ids % 2 == 1).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.randn(n_envs, steps, obs_dim, generator=g),
            "action": torch.randn(n_envs, steps, action_dim, generator=g),
            "loc": 0.1 * torch.randn(n_envs, steps, action_dim, generator=g),
            "scale": torch.full((n_envs, steps, action_dim), 0.45),
            ("next", "reward"): torch.randn(n_envs, steps, 1, generator=g),
            ("next", "done"): done,
            ("next", "terminated"): done & ~odd,
            ("next", "truncated"): done & odd,
            ("next", "observation"): torch.randn(n_envs, steps, obs_dim, generator=g),
            ("collector", "traj_ids"): ids,
        },
        [n_envs, steps],
    )


def make_full_step(args, compile_loss: bool, compile_buffer: bool, adam: str, fused: bool = False,
                   steps_per_call: int = 1, cpp_wrapper: bool = True, steps_per_graph: int = 4,
                   ends_per_step: int = 16):
    ac = make_actor_critic(args.obs_dim, args.action_dim, activation=args.activation)
    buffer = ReFERReplayBuffer(args.memory, batch_size=args.batch, max_episode_steps=args.episode_steps,
                               value_network=ac.value, obs_normalizer=ac.net.normalizer, compile=compile_buffer)
    n_envs = math.ceil(args.memory / args.episode_steps) + 1
    buffer.extend(synthetic_batch(n_envs, args.episode_steps, args.episode_steps, args.obs_dim, args.action_dim, 0))
    loss = VRACERLoss(ac.net, compile=compile_loss)
    lr = torch.tensor(1e-4) if adam == "compiled" else 1e-4  # a tensor lr does not recompile when annealed
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=lr, fused=adam == "fused")
    if adam == "compiled":
        optimizer.step = torch.compile(optimizer.step)
    trainer = VRACERTrainer(buffer, loss, optimizer, warmup_frames=0, fused=fused)
    if fused and (not cpp_wrapper or steps_per_graph != 4 or ends_per_step != 16):  # another fused step
        trainer._fused = FusedVRACERStep(loss, buffer, optimizer, cpp_wrapper=cpp_wrapper,
                                         steps_per_graph=steps_per_graph, ends_per_step=ends_per_step)
    if steps_per_call == 1:
        return trainer.step
    step = lambda: trainer.take_steps(steps_per_call)  # noqa: E731
    step.steps = steps_per_call  # timed per step
    step.trainer = trainer  # for probes that compare trainers' weights
    return step


def make_bare_step(args, fused: bool):
    act = {"tanh": torch.nn.Tanh, "softsign": torch.nn.Softsign, "relu": torch.nn.ReLU}[args.activation]
    width = 2 * args.action_dim + 1
    net = torch.nn.Sequential(torch.nn.Linear(args.obs_dim, 128), act(), torch.nn.Linear(128, 128), act(),
                              torch.nn.Linear(128, width))
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4, fused=fused)
    x, y = torch.randn(args.batch, args.obs_dim), torch.randn(args.batch, width)

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = (net(x) - y).square().mean()
        loss.backward()
        optimizer.step()

    return step


def make_literal_retrace(args):
    """Per-step recompute of the sampled episodes as the spec words it: padded backward scan of their prefixes."""
    ac = make_actor_critic(args.obs_dim, args.action_dim, activation=args.activation)
    buffer = ReFERReplayBuffer(args.memory, batch_size=args.batch, max_episode_steps=args.episode_steps,
                               value_network=ac.value)
    n_envs = math.ceil(args.memory / args.episode_steps) + 1
    buffer.extend(synthetic_batch(n_envs, args.episode_steps, args.episode_steps, args.obs_dim, args.action_dim, 0))
    storage = buffer.storage
    index = buffer.sample()["index"]
    episode_of = storage._row_episode  # benchmark-only peek at the layout
    length = args.episode_steps
    steps = torch.arange(length)
    reward = storage._rows[:, storage._reward_col]
    replay = storage._replay

    def step():
        episodes, inverse = torch.unique(episode_of[index], return_inverse=True)
        start = storage._ep_start[episodes]
        t = torch.remainder(index - start[inverse], storage.size)
        latest = torch.zeros_like(episodes).scatter_reduce(0, inverse, t, "amax")
        slots = torch.remainder(start.unsqueeze(-1) + steps, storage.size)
        mask = steps <= latest.unsqueeze(-1)
        q = retrace_targets(reward[slots], replay[slots, 0], replay[slots, 1], storage._ep_final_value[episodes],
                            mask, storage.gamma)
        replay[slots[mask], 2] = q[mask]

    return step


def timed(fns: dict, rounds: int, iters: int, warmup: int) -> dict:
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    best = {name: math.inf for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls := max(1, iters // getattr(fn, "steps", 1))):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / (calls * getattr(fn, "steps", 1)))
    return best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--memory", type=int, default=2**18)
    parser.add_argument("--episode-steps", type=int, default=400)
    parser.add_argument("--obs-dim", type=int, default=4)
    parser.add_argument("--action-dim", type=int, default=1)
    parser.add_argument("--activation", default="softsign", choices=["softsign", "tanh", "relu"])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--iters", type=int, default=100)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    parser.add_argument("--fused-only", action="store_true",
                        help="of the compiled variants only the fused step's (a run's batch): faster to compile")
    parser.add_argument("--profile", type=int, default=0, metavar="STEPS",
                        help="also profile STEPS steps of the previous default and of the fused step (torch.profiler, "
                             "self CPU time per op, top 15 each)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
          f"{args.threads} threads, B={args.batch}, memory={args.memory}, episodes of {args.episode_steps} steps, "
          f"obs_dim={args.obs_dim}, {args.activation}; load average {os.getloadavg()[0]:.2f}")
    fns = {
        "bare eager MLP + Adam": make_bare_step(args, fused=False),
        "bare eager MLP + fused Adam": make_bare_step(args, fused=True),
        "V-RACER eager, Adam": make_full_step(args, False, False, "eager"),
        "V-RACER eager, fused Adam": make_full_step(args, False, False, "fused"),
    }
    if not args.no_compile:
        t0 = time.perf_counter()
        variants = {} if args.fused_only else {
            "V-RACER compiled loss, fused Adam": make_full_step(args, True, False, "fused"),
            "V-RACER compiled loss+buffer, fused Adam": make_full_step(args, True, True, "fused"),
            "V-RACER compiled loss+buffer+Adam": make_full_step(args, True, True, "compiled"),
            "V-RACER fused: gather..Adam one graph, 1 step": make_full_step(args, True, True, "fused", True),
        }
        variants |= {
            "V-RACER fused, a run's batch (128 steps, 4 per graph)": make_full_step(args, True, True, "fused", True,
                                                                                    128),
            "  the same, V(s_T) on every row (the cost before)": make_full_step(
                args, True, True, "fused", True, 128, ends_per_step=args.batch),
            "  the same, Python host code (cpp_wrapper off)": make_full_step(args, True, True, "fused", True, 128,
                                                                             cpp_wrapper=False),
        }
        if not args.fused_only:
            variants["  the same, 8 steps per graph"] = make_full_step(args, True, True, "fused", True, 128,
                                                                        steps_per_graph=8)
        for fn in variants.values():
            for _ in range(3):
                fn()  # compile outside the timings
        print(f"(compilation took {time.perf_counter() - t0:.0f} s)")
        fns.update(variants)
    fns["retrace: literal padded scan of sampled episodes (alone)"] = make_literal_retrace(args)
    best = timed(fns, args.rounds, args.iters, warmup=10)
    floor = best["bare eager MLP + Adam"]
    print(f"{'variant':58s} {'steps/s':>9s} {'ms/step':>8s} {'x bare eager':>12s}")
    for name, seconds in best.items():
        print(f"{name:58s} {1 / seconds:9.0f} {1e3 * seconds:8.3f} {seconds / floor:12.2f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.profile and not args.no_compile:
        from torch.profiler import ProfilerActivity, profile

        for name in ("V-RACER compiled loss+buffer, fused Adam",
                     "V-RACER fused, a run's batch (128 steps, 4 per graph)",
                     "  the same, V(s_T) on every row (the cost before)"):
            if name not in fns:
                continue
            fn = fns[name]
            calls = max(1, args.profile // getattr(fn, "steps", 1))  # a batch variant takes `steps` steps a call
            steps = calls * getattr(fn, "steps", 1)
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(calls):
                    fn()
            print(f"\n{name}: {steps} steps, self CPU time per op (per step: divide by {steps})")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
