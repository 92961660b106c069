"""K stacked runs (`navrl.experiment.stacked_runs`) versus the same K runs one after another, on this machine's CPU.

    OMP_NUM_THREADS=1 python benchmarks/bench_multirun.py                       # K = 1, 2, 5, 15
    OMP_NUM_THREADS=1 python benchmarks/bench_multirun.py --ks 1 5 --e2e-episodes 0   # learner only

Every run uses `VRACERConfig()`'s defaults read at run time (B, memory, network, compile, fused Adam), with
`workers=0` (in-process collection: what stacked runs do and what they equal).  Three measurements:

1. learner, the steady state of a long run.  Each memory is warmed with real collected episodes to `N_min`
   (the default warm-up), then `--steps` gradient steps are timed: a single run's `VRACERTrainer.step()` (the
   step `train` runs) versus one `StackedVRACER.step()` over K runs.  "Sequential" throughput of K runs done one
   after another is the single run's rate; reported is gradient steps/s summed over runs and the ratio.
2. end to end, a short budget (`--e2e-episodes` per run): `train(cfg)` for each config one after another versus
   `train_many(configs)`, wall time including start-up, compilation, warm-up collection and the final
   evaluation; transitions/s, episodes/s and gradient steps/s summed over runs.
   With `--processes P` (default: 2 on a machine with 2 cores or more) also the same K runs as P stacks in P
   processes side by side, one torch thread each (how `recipes/reproduce.py` trains the study): the learner rows
   time every process's stack concurrently and sum their rates; the end-to-end rows train with
   `navrl.experiment.schedule.train_in_processes`.
3. variants of the stacked step at the largest K (and, with `--stacked-threads 2`, every K's stacked step with
   two torch threads: stacked runs collect in-process, so the second core is free while they learn): eager versus
   compiled, fused versus foreach Adam, the `torch.func.vmap` network versus hand-written `baddbmm` layers; and
   the single step eager versus compiled.

Timings interleave where it matters and report the best of `--rounds`, so a loaded machine (other jobs on the
two cores) biases the variants alike; the load average is printed with the results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from navrl.experiment.config import VRACERConfig, smarties_2020, task_of
from navrl.experiment.factories import make_collector, make_learner
from navrl.experiment.provenance import provenance
from navrl.experiment.schedule import plan_processes, train_in_processes
from navrl.experiment.single_run import train
from navrl.experiment.stacked_runs import StackedVRACERGroup, train_many
from navrl.vracer.episode_storage import gather_minibatch, update_replayed_slots
from navrl.vracer.learner import VRACERTrainer
from navrl.vracer.loss import vracer_core
from navrl.vracer.refer import vracer_terms
from navrl.vracer.stacked_adam import StackedAdam


def cpu_model() -> str | None:
    """The CPU's model name (Linux: /proc/cpuinfo), None where it is not to be had."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def default_config(args) -> VRACERConfig:
    """`VRACERConfig()`, or with `--smarties-2020` smarties' 2020 defaults for `--sensors` (N = N_min from them)."""
    preset = smarties_2020(args.sensors) if args.smarties_2020 else {}
    return dataclasses.replace(VRACERConfig(), sensors=args.sensors, **preset)


def base_config(args, **overrides) -> VRACERConfig:
    return dataclasses.replace(default_config(args), workers=0, progress=False, eval_every=10**9,
                               checkpoint_every=10**9, **overrides)


# ------------------------------------------------------------------------------------------------ 1. learner
def warm(cfg: VRACERConfig, policy, observe) -> None:
    """Collect with `policy` (the run's own collector and seed) until `observe(batch)` says steps are owed."""
    collector = make_collector(cfg, policy, seed=cfg.seed)
    for data in collector:
        if observe(data):
            break
    collector.shutdown()


def single_learner(cfg: VRACERConfig) -> VRACERTrainer:
    """The learner `train(cfg)` builds (`make_learner`), its memory warmed to N_min."""
    ac, trainer = make_learner(cfg, task_of(cfg))
    warm(cfg, ac.policy, trainer.observe)
    return trainer


def stacked_learner(configs: list[VRACERConfig]) -> StackedVRACERGroup:
    """The learners of `train_many(configs)` (`StackedVRACERGroup`), each run's memory warmed to N_min by its own
    collector in its own RNG stream (collection only, no steps)."""
    group = StackedVRACERGroup(configs, task_of(configs[0]))
    for k, (cfg, member) in enumerate(zip(configs, group.members, strict=True)):
        with group.rng(k):
            warm(cfg, member.policy, member.observe)
    return group


def time_calls(fn, n: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def bench_learner(args, tmp: Path) -> dict:
    out = {}
    single = {}
    for compiled in (True, False):
        cfg = base_config(args, seed=0, compile=compiled)
        single[compiled] = single_learner(cfg)
    stacks = {}
    for k in args.ks:
        cfgs = [base_config(args, seed=s, out_dir=str(tmp / f"learner_k{k}")) for s in range(k)]
        stacks[k] = stacked_learner(cfgs)
    rounds: dict[str, list[float]] = {}
    for _ in range(args.rounds):  # interleaved: load changes bias every variant alike
        for compiled, trainer in single.items():
            rounds.setdefault(f"single_{'compiled' if compiled else 'eager'}", []).append(
                time_calls(trainer.step, args.steps, args.warmup_steps))
        for k, st in stacks.items():
            everyone = list(range(k))
            rounds.setdefault(f"stacked_k{k}", []).append(
                time_calls(lambda st=st, everyone=everyone: st.learner.step(everyone), args.steps, args.warmup_steps))
            if args.stacked_threads:  # stacked runs collect in-process: the learner may use the second core
                threads = torch.get_num_threads()
                torch.set_num_threads(args.stacked_threads)
                rounds.setdefault(f"stacked_k{k}_threads", []).append(time_calls(
                    lambda st=st, everyone=everyone: st.learner.step(everyone), args.steps, args.warmup_steps))
                torch.set_num_threads(threads)
    best = {name: min(v) for name, v in rounds.items()}
    sequential = 1.0 / best["single_compiled"]  # the default single run (compile=True, fused Adam)
    out["single_steps_per_s"] = {"compiled": sequential, "eager": 1.0 / best["single_eager"]}
    out["stacked"] = {}
    for k in args.ks:
        rate = k / best[f"stacked_k{k}"]
        out["stacked"][k] = {"ms_per_stacked_step": 1e3 * best[f"stacked_k{k}"], "gradient_steps_per_s": rate,
                             "sequential_gradient_steps_per_s": sequential, "ratio_vs_sequential": rate / sequential}
        if args.stacked_threads:
            rate_t = k / best[f"stacked_k{k}_threads"]
            out["stacked"][k].update({"threads": args.stacked_threads, "gradient_steps_per_s_threads": rate_t,
                                      "ratio_vs_sequential_threads": rate_t / sequential})
    out["variants"] = bench_variants(args, stacks[max(args.ks)], max(args.ks))
    for st in stacks.values():
        st.close()
    if args.processes > 1:  # after the in-process stacks are gone: each process has a core to itself
        out["processes"] = {k: bench_learner_processes(args, tmp, k, sequential) for k in args.ks if k > 1}
    return out


def _time_share(args, configs: list[VRACERConfig], barrier, results) -> None:
    """In a spawned process: warm one stack of `configs`, wait for the other processes, time its steps.  A share
    of one run trains as `train_many` trains a stack of one: alone, with the single run's (fused) step."""
    torch.set_num_threads(args.threads)
    if len(configs) == 1:
        trainer = single_learner(configs[0])
        step, close = trainer.step, (lambda: None)
    else:
        st = stacked_learner(configs)
        everyone = list(range(len(configs)))
        step, close = (lambda: st.learner.step(everyone)), st.close
    for _ in range(args.warmup_steps + 20):
        step()
    barrier.wait()
    best = min(time_calls(step, args.steps, args.warmup_steps) for _ in range(args.rounds))
    close()
    results.put(len(configs) / best)


def bench_learner_processes(args, tmp: Path, k: int, sequential: float) -> dict:
    """K runs as `args.processes` stacks timed concurrently in as many processes (one torch thread each)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    shares = [list(range(k))[p :: args.processes] for p in range(args.processes)]
    shares = [s for s in shares if s]
    barrier, results = ctx.Barrier(len(shares)), ctx.Queue()
    procs = [ctx.Process(target=_time_share, args=(args, [base_config(args, seed=s, out_dir=str(tmp / f"proc_k{k}_{i}"))
                                                          for s in share], barrier, results))
             for i, share in enumerate(shares)]
    for pr in procs:
        pr.start()
    rates = [results.get() for _ in procs]
    for pr in procs:
        pr.join()
    rate = sum(rates)
    return {"processes": len(shares), "stack_sizes": [len(s) for s in shares], "gradient_steps_per_s": rate,
            "per_process_steps_per_s": rates, "ratio_vs_sequential": rate / sequential}


# ------------------------------------------------------------------------------------------------ 3. variants
def baddbmm_core(batched_net, params, buffers, observation, action, behavior_loc, behavior_scale, retrace_target,
                 beta, c_max, kl_direction, penalty="paper"):
    """The stacked core with the MLP written as `baddbmm` layers (the alternative to `vmap`; same math)."""
    x = (observation - buffers["normalizer.loc"].unsqueeze(1)) / buffers["normalizer.scale"].unsqueeze(1)
    layers = sorted({name.rsplit(".", 1)[0] for name in params if name.startswith("trunk.")}, key=lambda s: int(
        s.split(".")[1]))
    for name in layers:
        x = F.softsign(torch.baddbmm(params[name + ".bias"].unsqueeze(1), x,
                                     params[name + ".weight"].transpose(1, 2)))
    out = torch.baddbmm(params["head.bias"].unsqueeze(1), x, params["head.weight"].transpose(1, 2))
    a = action.shape[-1]
    loc, scale, value = out[..., :a], F.softplus(out[..., a : 2 * a]), out[..., 2 * a :].squeeze(-1)
    t = vracer_terms(value, loc, scale, action, behavior_loc, behavior_scale, retrace_target, beta, c_max,
                     kl_direction, penalty)
    return (t["policy"].mean(-1), t["value"].mean(-1), t["kl"].mean(-1), t["importance_weight"], value.detach(),
            t["importance_weight"].mean(-1), 1.0 - t["near"].mean(-1), t["divergence"].mean(-1),
            t["error"].square().mean(-1), scale.detach().flatten(1).mean(-1))


def bench_variants(args, st: StackedVRACERGroup, k: int) -> dict:
    """Swap pieces of one warmed stacked learner and time each (best of rounds, interleaved)."""
    if args.sensors not in ("velocity", "vorticity", "flow_blind") or VRACERConfig().activation != "softsign":
        return {}
    learner = st.learner
    everyone = list(range(k))
    eager = (vracer_core, gather_minibatch, update_replayed_slots)
    compiled = (learner.loss._compiled, *learner.arena._compiled)
    if compiled[0] is None:  # the defaults say no compile: build the compiled kernels to compare
        compiled = (torch.compile(vracer_core),
                    torch.compile(gather_minibatch, options={"assert_indirect_indexing": False}),
                    torch.compile(update_replayed_slots))
    fused_adam, foreach_adam = learner.optimizer, StackedAdam(learner.stack.parameters(), lr=learner.base_lr,
                                                              fused=False)
    bmm_compiled = torch.compile(baddbmm_core)
    variants = {
        "compiled (default), vmap, fused Adam": (compiled, fused_adam),
        "eager, vmap, fused Adam": (eager, fused_adam),
        "compiled, vmap, foreach Adam": (compiled, foreach_adam),
        "compiled core only (memory kernels eager)": ((compiled[0], eager[1], eager[2]), fused_adam),
        "compiled, baddbmm layers, fused Adam": ((bmm_compiled, compiled[1], compiled[2]), fused_adam),
        "eager, baddbmm layers, fused Adam": ((baddbmm_core, eager[1], eager[2]), fused_adam),
    }

    def use(kernels, optimizer) -> None:  # benchmark-only: swap the loss's core and the arena's kernels
        learner.loss._compiled, learner.arena._compiled = kernels[0], tuple(kernels[1:])
        learner.loss._all_runs_seen = learner._compiled_ready = True
        learner.optimizer = optimizer

    rounds: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        for name, (kernels, optimizer) in variants.items():
            use(kernels, optimizer)
            rounds.setdefault(name, []).append(time_calls(lambda: learner.step(everyone), args.steps,
                                                          args.warmup_steps))
    use(compiled, fused_adam)
    return {name: {"ms_per_stacked_step": 1e3 * min(v), "gradient_steps_per_s": k / min(v)}
            for name, v in rounds.items()}


# ------------------------------------------------------------------------------------------------ 2. end to end
def bench_end_to_end(args, tmp: Path) -> dict:
    out = {}
    for k in args.e2e_ks or args.ks:
        cfgs = lambda root, k=k: [base_config(args, seed=s, episodes=args.e2e_episodes,  # noqa: E731
                                              final_eval_episodes=args.e2e_eval_episodes, out_dir=str(root))
                                  for s in range(k)]
        root = tmp / f"e2e_k{k}"
        t = time.perf_counter()
        singles = [train(c) for c in cfgs(root / "sequential")]
        sequential = time.perf_counter() - t
        t = time.perf_counter()
        stacked = train_many(cfgs(root / "stacked"))
        together = time.perf_counter() - t
        in_processes = None
        if args.processes > 1:
            t = time.perf_counter()
            train_in_processes(plan_processes(cfgs(root / "processes"), args.processes))
            in_processes = time.perf_counter() - t

        def totals(summaries, wall):
            return {"wall_s": wall, "episodes": sum(s["episodes"] for s in summaries),
                    "transitions": sum(s["frames"] for s in summaries),
                    "gradient_steps": sum(s["gradient_steps"] for s in summaries),
                    "episodes_per_s": sum(s["episodes"] for s in summaries) / wall,
                    "transitions_per_s": sum(s["frames"] for s in summaries) / wall,
                    "gradient_steps_per_s": sum(s["gradient_steps"] for s in summaries) / wall}

        seq, stk = totals(singles, sequential), totals(stacked, together)
        out[k] = {"sequential": seq, "stacked": stk, "ratio_wall": sequential / together,
                  "same_results": all(a["evaluation"]["success_rate"] == b["evaluation"]["success_rate"]
                                      and a["episodes"] == b["episodes"]
                                      for a, b in zip(singles, stacked, strict=True)),
                  "stacked_phase_seconds": stacked[0].get("stacked_phase_seconds")}
        if in_processes is not None:
            out[k]["processes"] = {"processes": args.processes, "wall_s": in_processes,
                                   "ratio_wall": sequential / in_processes}
        shutil.rmtree(root, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ks", type=int, nargs="+", default=[1, 2, 5, 15], help="numbers of stacked runs")
    p.add_argument("--sensors", default="velocity")
    p.add_argument("--smarties-2020", action="store_true",
                   help="every run under smarties' 2020 V-RACER defaults (navrl.experiment.config.smarties_2020)")
    p.add_argument("--steps", type=int, default=100, help="timed gradient steps per round (learner)")
    p.add_argument("--warmup-steps", type=int, default=10, help="untimed steps before each round (compiles)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--e2e-episodes", type=int, default=500, help="episodes per run end to end (0: skip)")
    p.add_argument("--e2e-ks", type=int, nargs="+", default=None, help="numbers of stacked runs end to end "
                                                                         "(default: --ks)")
    p.add_argument("--e2e-eval-episodes", type=int, default=100, help="final evaluation episodes per run")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--stacked-threads", type=int, default=0,
                   help="also time the stacked learner step with this many torch threads (0: skip)")
    p.add_argument("--processes", type=int, default=min(2, os.cpu_count() or 1),
                   help="also time the K runs as this many stacks in as many processes (1: skip)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_multirun_"))
    started = time.perf_counter()
    results = {"provenance": provenance(),  # the command, the commit, whether the tree was clean
               "machine": {"cpu": platform.processor() or platform.machine(), "cpu_model": cpu_model(),
                           "aten_cpu_capability": torch.backends.cpu.get_cpu_capability(), "cores": os.cpu_count(),
                           "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                           "load_average_at_start": os.getloadavg()},
               "smarties_2020": args.smarties_2020,
               "defaults": {k: v for k, v in dataclasses.asdict(default_config(args)).items()
                            if k in ("batch_size", "memory_size", "warmup_frames", "hidden", "activation", "compile",
                                     "envs_per_worker", "frames_per_batch")}}
    try:
        results["learner"] = bench_learner(args, tmp)
        if args.e2e_episodes > 0:
            results["end_to_end"] = bench_end_to_end(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    results["machine"]["load_average_at_end"] = os.getloadavg()
    results["wall_s"] = time.perf_counter() - started
    report(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return results


def report(res: dict) -> None:
    m = res["machine"]
    print(f"{m['cpu_model'] or m['cpu']} (ATen {m['aten_cpu_capability']}), torch {m['torch']}, {m['cores']} cores, "
          f"{m['torch_threads']} torch thread(s); load average "
          f"{m['load_average_at_start'][0]:.1f} at start, {m['load_average_at_end'][0]:.1f} at end")
    lr = res["learner"]
    s = lr["single_steps_per_s"]
    print(f"\nlearner steady state (memory at N_min = {res['defaults']['warmup_frames']}, B = "
          f"{res['defaults']['batch_size']}): single run {s['compiled']:.0f} steps/s compiled (default), "
          f"{s['eager']:.0f} eager")
    print(f"{'K':>3} {'ms/stacked step':>16} {'steps/s (sum)':>14} {'sequential':>11} {'ratio':>6}")
    for k, v in lr["stacked"].items():
        threads = (f"   with {v['threads']} threads: {v['gradient_steps_per_s_threads']:.0f} steps/s, "
                   f"{v['ratio_vs_sequential_threads']:.2f}x") if "threads" in v else ""
        print(f"{k:>3} {v['ms_per_stacked_step']:>16.2f} {v['gradient_steps_per_s']:>14.0f} "
              f"{v['sequential_gradient_steps_per_s']:>11.0f} {v['ratio_vs_sequential']:>5.2f}x{threads}")
    for k, v in lr.get("processes", {}).items():
        print(f"{k:>3} runs as {v['processes']} stacks {v['stack_sizes']} in {v['processes']} processes: "
              f"{v['gradient_steps_per_s']:.0f} steps/s (sum), {v['ratio_vs_sequential']:.2f}x sequential")
    if lr.get("variants"):
        print(f"\nstacked step variants at K = {max(int(k) for k in lr['stacked'])}:")
        for name, v in lr["variants"].items():
            print(f"  {name:45s} {v['ms_per_stacked_step']:7.2f} ms  {v['gradient_steps_per_s']:6.0f} steps/s")
    if "end_to_end" in res:
        print("\nend to end (short budget; includes start-up, compile, warm-up collection, final evaluation):")
        print(f"{'K':>3} {'seq wall s':>10} {'stacked wall s':>14} {'ratio':>6} {'transitions/s seq':>18} "
              f"{'stacked':>8} {'episodes/s seq':>15} {'stacked':>8} {'grad steps/s seq':>17} {'stacked':>8} same")
        for k, v in res["end_to_end"].items():
            a, b = v["sequential"], v["stacked"]
            print(f"{k:>3} {a['wall_s']:>10.1f} {b['wall_s']:>14.1f} {v['ratio_wall']:>5.2f}x "
                  f"{a['transitions_per_s']:>18.0f} {b['transitions_per_s']:>8.0f} {a['episodes_per_s']:>15.1f} "
                  f"{b['episodes_per_s']:>8.1f} {a['gradient_steps_per_s']:>17.0f} {b['gradient_steps_per_s']:>8.0f}"
                  f" {v['same_results']}")
            if "processes" in v:
                q = v["processes"]
                print(f"    in {q['processes']} processes: {q['wall_s']:.1f} s wall, {q['ratio_wall']:.2f}x sequential")
        if res["defaults"]["compile"]:
            print("same: equal episode counts and final success rates; with compile=True (the default) stacked and "
                  "single runs agree to floating-point noise, not bit for bit, so False is expected")
    print(f"\nbenchmark wall time {res['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
