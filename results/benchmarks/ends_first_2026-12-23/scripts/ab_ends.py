import argparse, statistics, sys, time, os, types
sys.path.insert(0, "/work/main/benchmarks")
import torch
from bench_vracer_step import make_full_step
import navrl.vracer.fused_step as fs

def by_sort(truncated, ends):
    return torch.sort(torch.logical_not(truncated).to(torch.uint8), stable=True).indices[:ends]

def compiled(glob):
    code = fs.fused_steps_graph.__code__.replace()
    copy = types.FunctionType(code, glob, "fused_steps_graph")
    options = {"assert_indirect_indexing": False, "guard_filter_fn": torch.compiler.keep_tensor_guards_unsafe, "cpp_wrapper": True}
    return torch.compile(copy, dynamic=False, options=options)

def variant(glob, memory):
    torch.manual_seed(0)
    shape = argparse.Namespace(memory=memory, batch=256, episode_steps=400, obs_dim=4, action_dim=2, activation="softsign")
    orig = fs._own_compiled_graph
    fs._own_compiled_graph = lambda cpp_wrapper=True: compiled(glob)
    step = make_full_step(shape, True, True, "fused", fused=True, steps_per_call=128)
    t = time.perf_counter(); step(); print("first", round(time.perf_counter()-t,1), flush=True)
    fs._own_compiled_graph = orig
    return step

torch.set_num_threads(2)
memory = int(sys.argv[1]) if len(sys.argv) > 1 else 2**16
print("load", os.getloadavg(), "memory", memory)
variants = {"cumsum": variant(dict(fs.__dict__), memory), "sort": variant({**fs.__dict__, "ends_first": by_sort}, memory)}
rates = {k: [] for k in variants}
for pair in range(int(os.environ.get("PAIRS", 20))):
    items = list(variants.items()); items = items if pair % 2 == 0 else items[::-1]
    for k, s in items:
        t = time.perf_counter(); s(); rates[k].append(128 / (time.perf_counter() - t))
ratio = [a / b for a, b in zip(rates["cumsum"], rates["sort"])]
for k, r in rates.items(): print(f"{k}: median {statistics.median(r):.0f} steps/s")
print(f"ratio cumsum/sort median {statistics.median(ratio):.3f}, faster in {sum(x>1 for x in ratio)}/{len(ratio)}")
print("load", os.getloadavg())
