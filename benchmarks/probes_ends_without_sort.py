"""The one-off measurements behind docs/benchmarks.md's "The ends without a sort, and what else was tried"
(2026-12-23, eleventh session).

Run from the repository root (``PYTHONPATH`` set to the tree measured); each prints what the docs quote:

    python benchmarks/probes_ends_without_sort.py ends        # ends_first against the sort
    python benchmarks/probes_ends_without_sort.py same        # ... bit for bit, 384 steps
    python benchmarks/probes_ends_without_sort.py inductor '{"cpp.min_chunk_size": 65536}' '{"cpp.threads": 1}'
    python benchmarks/probes_ends_without_sort.py inductor \
        '{"max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN"}'
    python benchmarks/probes_ends_without_sort.py kernels     # torch.profiler, kernel level
    python benchmarks/probes_ends_without_sort.py run --sort -- --no-progress --episodes 2001 --eval-every 2000 \
        --final-eval-episodes 100
    python benchmarks/probes_ends_without_sort.py run --time-graph -- --no-progress --episodes 6000 \
        --eval-every 100000 ...
    python benchmarks/probes_ends_without_sort.py pyspy results/benchmarks/ends_without_sort/pyspy_5000ep_main.txt.gz

Records: results/benchmarks/ends_without_sort/ (its README says the machine, the load and the commit measured).

`ends`, `same`, `inductor` and `kernels` step V-RACER trainers on a full synthetic 2^16-step memory of 400-step
episodes (``benchmarks/bench_vracer_step.make_full_step``), B = 256, 4 observations, 2 actions, 128 fused steps a
burst, four to a graph, two threads; variants take turns in bursts (who leads alternates), and the figure is the
median of the per-pair ratios.  `run` is ``recipes/train_velocity.py`` with the graph's ends chosen by the old sort
(``--sort``) or with the graph's calls timed (``--time-graph``: seconds in the compiled graph against the rest of
`FusedVRACERStep.steps`, printed at exit).  `pyspy` splits the samples of a ``py-spy record --format raw`` file
that fall in `FusedVRACERStep.steps` by what it called.
"""

from __future__ import annotations

import argparse
import ast
import atexit
import collections
import gzip
import re
import runpy
import statistics
import sys
import time
import types
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_vracer_step import make_full_step  # noqa: E402

import navrl.vracer.fused_step as fs  # noqa: E402


def by_sort(truncated: torch.Tensor, ends: int) -> torch.Tensor:
    """How the graph chose its rows before `fs.ends_first` (a stable sort of the flags)."""
    return torch.sort(torch.logical_not(truncated).to(torch.uint8), stable=True).indices[:ends]


def graph(options: dict, ends_first=None):
    """`fs.fused_steps_graph` compiled as `fs._own_compiled_graph` does, plus inductor `options`, and with
    `ends_first` in place of the module's own if given."""
    scope = dict(fs.__dict__) if ends_first is None else {**fs.__dict__, "ends_first": ends_first}
    copy = types.FunctionType(fs.fused_steps_graph.__code__.replace(), scope, "fused_steps_graph")
    base = {"assert_indirect_indexing": False, "guard_filter_fn": torch.compiler.keep_tensor_guards_unsafe,
            "cpp_wrapper": True}
    return torch.compile(copy, dynamic=False, options={**base, **options})


def trainer(options: dict | None = None, ends_first=None, steps: int = 128, memory: int = 2**16):
    """A burst of ``steps`` fused steps (and its trainer) with the graph of `graph`, on a ``memory``-slot memory."""
    torch.manual_seed(0)
    shape = argparse.Namespace(memory=memory, batch=256, episode_steps=400, obs_dim=4, action_dim=2,
                               activation="softsign")
    own = fs._own_compiled_graph
    fs._own_compiled_graph = lambda cpp_wrapper=True: graph(options or {}, ends_first)
    try:
        burst = make_full_step(shape, True, True, "fused", fused=True, steps_per_call=steps)
        t = time.perf_counter()
        burst()  # compiles (or loads from the cache) here
        print(f"{options or ''}{' sort' if ends_first else ''}: first {steps} steps {time.perf_counter() - t:.1f} s",
              flush=True)
    finally:
        fs._own_compiled_graph = own
    return burst, burst.trainer


def alternate(bursts: dict, pairs: int, steps: int = 128) -> None:
    """Time ``bursts`` in turns, ``pairs`` rounds; medians and per-pair ratios to the first."""
    rates = {name: [] for name in bursts}
    for pair in range(pairs):
        for name, burst in (list(bursts.items()) if pair % 2 == 0 else list(bursts.items())[::-1]):
            t = time.perf_counter()
            burst()
            rates[name].append(steps / (time.perf_counter() - t))
    first = next(iter(rates))
    for name, r in rates.items():
        ratio = [a / b for a, b in zip(r, rates[first], strict=True)]
        print(f"{name:60s} median {statistics.median(r):6.0f} steps/s; per-pair ratio to {first}: median "
              f"{statistics.median(ratio):.3f}, faster in {sum(x > 1 for x in ratio)}/{len(ratio)}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    sub.add_parser("ends").add_argument("--pairs", type=int, default=20)
    sub.add_parser("same")
    q = sub.add_parser("inductor")
    q.add_argument("options", nargs="+", help="inductor options as Python dicts")
    q.add_argument("--pairs", type=int, default=16)
    sub.add_parser("kernels")
    sub.add_parser("pyspy").add_argument("raw", help="a py-spy raw file (.txt or .txt.gz)")
    r = sub.add_parser("run")
    r.add_argument("--sort", action="store_true")
    r.add_argument("--time-graph", action="store_true")
    r.add_argument("args", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    print(f"torch {torch.__version__}, 2 threads, load average {' '.join(open('/proc/loadavg').read().split()[:3])}")
    if args.what == "ends":
        alternate({"cumsum (ends_first)": trainer()[0], "sort": trainer(ends_first=by_sort)[0]}, args.pairs)
    elif args.what == "same":
        (a, ta), (b, tb) = trainer(), trainer(ends_first=by_sort)
        for i in range(3):
            a(), b()
            pa, pb = list(ta.loss.actor_critic.parameters()), list(tb.loss.actor_critic.parameters())
            print(f"after {(i + 1) * 128} steps: parameters equal bit for bit "
                  f"{all(torch.equal(x, y) for x, y in zip(pa, pb, strict=True))}, largest difference "
                  f"{max(float((x - y).abs().max()) for x, y in zip(pa, pb, strict=True)):.3g}")
    elif args.what == "inductor":
        bursts = {"default": trainer()[0]}
        for text in args.options:
            bursts[text] = trainer(ast.literal_eval(text))[0]
        alternate(bursts, args.pairs)
    elif args.what == "kernels":
        from torch.profiler import ProfilerActivity, profile

        burst = trainer({"cpp.enable_kernel_profile": True, "cpp.descriptive_names": "original_aten"})[0]
        for _ in range(3):
            burst()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(2):
                burst()
        shares, calls = collections.Counter(), collections.Counter()
        for e in prof.key_averages():
            name = ("inductor kernels" if e.key.startswith("graph_0") else
                    "matrix products" if "mm_out" in e.key else e.key)
            shares[name] += e.self_cpu_time_total
            calls[name] += e.count
        total = sum(shares.values())
        print("256 steps under torch.profiler, self CPU time:")
        for name, us in shares.most_common(25):
            print(f"{us / 1e3:8.1f} ms {us / total:6.1%} {calls[name]:6d} calls  {name[:80]}")
    elif args.what == "pyspy":
        pyspy(args.raw)
    else:
        run(args)


def pyspy(raw: str) -> None:
    """Shares of the samples inside `FusedVRACERStep.steps`, by the function it called (its call line)."""
    text = (gzip.open(raw, "rt") if raw.endswith(".gz") else open(raw)).read()
    callees, inside = collections.Counter(), 0
    for line in text.splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        at = next((i for i, f in enumerate(frames) if f.startswith("FusedVRACERStep.steps ")), None)
        if at is None:
            continue
        inside += int(count)
        callee = frames[at + 1] if at + 1 < len(frames) else "(its own lines)"
        callees[re.sub(r" \(.*", "", callee)] += int(count)
    print(f"{inside} samples in FusedVRACERStep.steps, by callee:")
    for name, n in callees.most_common(8):
        print(f"{n / inside:6.1%}  {name}")


def run(args) -> None:
    if args.sort:  # from this file imported as a module: dynamo resolves its globals there, not in __main__
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from probes_ends_without_sort import by_sort as sort_rows

        fs.ends_first = sort_rows
    if args.time_graph:
        seconds, calls = collections.Counter(), collections.Counter()
        own_graph, own_steps = fs.FusedVRACERStep._graph, fs.FusedVRACERStep.steps

        def timed_graph(self, ends):
            compiled = own_graph(self, ends)

            def call(*a, **k):
                t = time.perf_counter()
                out = compiled(*a, **k)
                seconds["graph"] += time.perf_counter() - t
                calls["graph"] += 1
                return out
            return call

        def timed_steps(self, k, *a):
            t = time.perf_counter()
            out = own_steps(self, k, *a)
            seconds["steps"] += time.perf_counter() - t
            calls["steps"] += k
            return out

        fs.FusedVRACERStep._graph, fs.FusedVRACERStep.steps = timed_graph, timed_steps

        @atexit.register
        def report():
            rest = seconds["steps"] - seconds["graph"]
            print(f"{calls['steps']} gradient steps in {calls['graph']} graph calls: {seconds['graph']:.1f} s in "
                  f"the graph ({seconds['graph'] / max(calls['steps'], 1) * 1e3:.3f} ms a step), {rest:.1f} s in the "
                  f"rest of FusedVRACERStep.steps ({rest / max(calls['steps'], 1) * 1e3:.3f} ms a step)")
    rest = args.args[1:] if args.args[:1] == ["--"] else args.args
    sys.argv = [str(ROOT / "recipes/train_velocity.py"), *rest]
    runpy.run_path(sys.argv[0], run_name="__main__")


if __name__ == "__main__":
    main()
