"""The fused graph under torch.profiler with inductor's kernel profile, kernel by kernel, at a given memory size.

    python benchmarks/kernels_fused_graph.py [MEMORY]  # default 65536

Records: results/benchmarks/wall_clock_targets/kernels_*.log (its README: machine, load, commit).

The trainer is `benchmarks/probes_ends_without_sort.py`'s `trainer` (`bench_vracer_step.make_full_step`: a
full synthetic memory of 400-step episodes, B = 256, four steps a graph, two threads), with ``MEMORY`` slots;
256 steps are profiled after 512 of warm-up, and the 45 largest self times are printed with their calls and time
a call.
"""

import sys
from pathlib import Path

from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
import probes_ends_without_sort as probes  # noqa: E402

memory = int(sys.argv[1]) if len(sys.argv) > 1 else 2**16
burst = probes.trainer({"cpp.enable_kernel_profile": True, "cpp.descriptive_names": "original_aten"},
                       memory=memory)[0]
for _ in range(3):
    burst()
with profile(activities=[ProfilerActivity.CPU]) as prof:
    for _ in range(2):
        burst()
events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
total = sum(e.self_cpu_time_total for e in events)
print(f"memory {memory}: total self {total / 1e3:.1f} ms for 256 steps")
for e in events[:45]:
    print(f"{e.self_cpu_time_total / 1e3:8.2f} ms {e.self_cpu_time_total / total:6.1%} {e.count:6d}  "
          f"{e.self_cpu_time_total / e.count:8.1f} us/call  {e.key[:110]}")
