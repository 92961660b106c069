"""What the load checks cost: `FlowField.load` of the shipped Re = 400 wake with and without them, interleaved.

    python benchmarks/bench_flow_load.py [--repeats 15] [--channels u v omega]

"Without" replaces the checks that read the data or the coordinate axes (`_check_axis`, `_check_velocity`) with
no-ops for that call; the attribute checks (a few floats) stay. Prints the median and best wall time of each, the
median difference, and the check of the velocities alone (`velocity_consistency`) timed on its own. Run it on an
idle machine and say the load average (it prints it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from contextlib import contextmanager

import h5py
import numpy as np

import envs.flow.field as field
from envs.flow.field import FlowField, default_dataset_path, velocity_consistency


@contextmanager
def checks_off():
    axis, velocity = field._check_axis, field._check_velocity
    field._check_axis = lambda *a, **k: None
    field._check_velocity = lambda *a, **k: None
    try:
        yield
    finally:
        field._check_axis, field._check_velocity = axis, velocity


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--channels", nargs="+", default=["u", "v", "omega"])
    args = p.parse_args()
    FlowField.load(channels=args.channels)  # warm the page cache and the imports
    on, off = [], []
    for _ in range(args.repeats):
        for times, ctx in ((on, None), (off, checks_off)):
            start = time.perf_counter()
            if ctx is None:
                FlowField.load(channels=args.channels)
            else:
                with ctx():
                    FlowField.load(channels=args.channels)
            times.append(time.perf_counter() - start)
    with h5py.File(default_dataset_path()) as h5:
        u, v = (np.asarray(h5[n][...], dtype=np.float32) for n in ("u", "v"))
        a = dict(h5.attrs)
        x, y = h5["x"][...], h5["y"][...]
    alone = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        velocity_consistency(u, v, x, y, float(a["dx"]), float(a["dy"]), float(a["u_inf"]))
        alone.append(time.perf_counter() - start)
    print(f"FlowField.load(channels={args.channels}) of {default_dataset_path().name}, {args.repeats} interleaved "
          f"repeats, load average {os.getloadavg()[0]:.2f}")
    print(f"  with the checks    median {1e3 * statistics.median(on):7.1f} ms  best {1e3 * min(on):7.1f} ms")
    print(f"  without the checks median {1e3 * statistics.median(off):7.1f} ms  best {1e3 * min(off):7.1f} ms")
    print(f"  the checks add     {1e3 * (statistics.median(on) - statistics.median(off)):7.1f} ms (median), "
          f"{100 * (statistics.median(on) / statistics.median(off) - 1):.0f} %")
    print(f"  velocity_consistency alone: median {1e3 * statistics.median(alone):.1f} ms")


if __name__ == "__main__":
    main()
