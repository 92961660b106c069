"""The one-off measurements behind docs/benchmarks.md's "The step's host code, and what else was tried" (2026-12-23).

Run from the repository root (``PYTHONPATH`` set to the tree measured); each prints what the docs quote:

    python benchmarks/probes_step_host_code.py rate --threads 2 --mode eager
    python benchmarks/probes_step_host_code.py rate --threads 2 --mode compiled
    python benchmarks/probes_step_host_code.py rate --threads 1 --mode compiled
    TORCHINDUCTOR_CACHE_DIR=$(mktemp -d) python benchmarks/probes_step_host_code.py rate --threads 2 \
        --mode compiled [--inductor-flag cpp_wrapper_build_separate]    # a cold first call: the compile time
    python benchmarks/probes_step_host_code.py profile               # torch.profiler over 512 fused steps
    python benchmarks/probes_step_host_code.py evaluation POLICY.pt  # 500/2,500-episode evaluations
    python benchmarks/probes_step_host_code.py pyspy RAW.txt[.gz]    # shares of a `py-spy record -f raw -t`

Records: results/benchmarks/step_host_code/ (its README says the machine, the load and the commits measured).

`rate` and `profile` step a V-RACER trainer on a full synthetic 2^16-step memory of 400-step episodes
(``benchmarks/bench_vracer_step.synthetic_batch``), B = 256, 4 observations, 2 actions, the fused step 4 to a graph.
"""

from __future__ import annotations

import argparse
import gzip
import math
import re
import sys
import time
from collections import Counter
from pathlib import Path

import torch

sys.path.insert(0, "benchmarks")


def trainer(compile_graph: bool, cpp_wrapper: bool = True):
    """A trainer whose steps are `FusedVRACERStep`'s, on a full synthetic memory."""
    from bench_vracer_step import synthetic_batch

    from navrl.vracer.fused_step import FusedVRACERStep
    from navrl.vracer.learner import VRACERTrainer
    from navrl.vracer.loss import VRACERLoss
    from navrl.vracer.networks import make_actor_critic
    from navrl.vracer.replay import ReFERReplayBuffer

    memory, episode = 2**16, 400
    ac = make_actor_critic(4, 2, activation="softsign")
    buffer = ReFERReplayBuffer(memory, batch_size=256, max_episode_steps=episode, value_network=ac.value,
                               obs_normalizer=ac.net.normalizer, compile=False)
    buffer.extend(synthetic_batch(math.ceil(memory / episode) + 1, episode, episode, 4, 2, 0))
    loss = VRACERLoss(ac.net, compile=False)
    optimizer = torch.optim.Adam(ac.net.parameters(), lr=1e-4, fused=True)
    tr = VRACERTrainer(buffer, loss, optimizer, warmup_frames=0, fused=False)
    tr._fused = FusedVRACERStep(loss, buffer, optimizer, compile=compile_graph, cpp_wrapper=cpp_wrapper)
    return tr


def rate(args) -> None:
    if args.inductor_flag:
        import torch._inductor.config as inductor_config

        setattr(inductor_config, args.inductor_flag, True)
    tr = trainer(args.mode == "compiled")
    t = time.perf_counter()
    tr.take_steps(128)
    print(f"first 128 steps (compilation included): {time.perf_counter() - t:.1f} s")
    best = 0.0
    for _ in range(args.rounds):
        t = time.perf_counter()
        tr.take_steps(args.steps)
        best = max(best, args.steps / (time.perf_counter() - t))
    print(f"{args.mode}, {torch.get_num_threads()} threads: best of {args.rounds} rounds {best:.0f} steps/s")


def profile(args) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    tr = trainer(True, cpp_wrapper=False)  # Python host code, so that the graph's calls show by name
    tr.take_steps(256)
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        tr.take_steps(512)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25, max_name_column_width=60))


def evaluation(args) -> None:
    from envs.navigation import NavigationEnv
    from navrl.experiment.config import EVAL_SEED
    from navrl.experiment.evaluation import evaluate, evaluation_swimmers
    from navrl.experiment.export import load_policy, task_config

    policy, payload = load_policy(args.policy)
    task = task_config(payload)
    for episodes in (500, 2500):
        for compile_flow in (False, True, False, True):
            env = NavigationEnv(evaluation_swimmers(episodes), sensors=payload["sensors"], config=task,
                                compile_flow=compile_flow)
            times = []
            for _ in range(3):
                t = time.perf_counter()
                result = evaluate(env, policy, episodes, seed=EVAL_SEED)
                times.append(time.perf_counter() - t)
            print(f"{episodes} episodes, compile_flow={compile_flow}: "
                  + " ".join(f"{x:.3f}" for x in times) + f" s; success {result.success_rate:.3f}")


#: (label, a frame that marks it) in the order they are matched: a sample counts for the first label it shows
PARTS = (("warm compilation", "_compile_inner"), ("the graph's C++ entry", "output_code.py"),
         ("the sampler's draws", "DistinctUniformSampler."),
         ("the rest of FusedVRACERStep.steps", "FusedVRACERStep.steps"),
         ("storing batches", "observe"), ("after_batch", "after_batch"), ("the final evaluation", "_finish"))


def pyspy(args) -> None:
    parts, wrapper, total = Counter(), 0, 0
    path = Path(args.raw)
    text = gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()
    for line in text.splitlines():
        match = re.match(r"(.*) (\d+)$", line.strip())
        if not match:
            continue
        frames, n = match.group(1).split(";"), int(match.group(2))
        if len(frames) < 2 or not frames[1].startswith("<module> (train_velocity.py:21)"):
            continue  # another thread than the training loop's
        stack = ";".join(frames)
        total += n
        label = next((name for name, marker in PARTS if marker in stack), "other")
        parts[label] += n
        if label == "the rest of FusedVRACERStep.steps" and "compile_wrapper" in stack:
            wrapper += n
    print(f"main thread: {total} samples")
    for name, n in parts.most_common():
        print(f"{n / total:6.1%}  {name}")
    print(f"{wrapper / total:6.1%}  of which dynamo's and AOT's per-call wrappers")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("rate")
    r.add_argument("--threads", type=int, default=2)
    r.add_argument("--mode", choices=("eager", "compiled"), default="compiled")
    r.add_argument("--inductor-flag", default="", help="an inductor config flag to set True")
    r.add_argument("--rounds", type=int, default=3)
    r.add_argument("--steps", type=int, default=256)
    sub.add_parser("profile")
    e = sub.add_parser("evaluation")
    e.add_argument("policy")
    s = sub.add_parser("pyspy")
    s.add_argument("raw")
    args = p.parse_args()
    if args.what in ("rate", "profile"):
        torch.set_num_threads(getattr(args, "threads", 2))
    {"rate": rate, "profile": profile, "evaluation": evaluation, "pyspy": pyspy}[args.what](args)


if __name__ == "__main__":
    main()
