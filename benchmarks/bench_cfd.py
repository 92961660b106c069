"""Lattice-Boltzmann solver throughput (million lattice-node updates per second) on the production grids.

    python benchmarks/bench_cfd.py [--threads 2] [--device cpu] [--steps 300]

Eager and `torch.compile`d steps at 32 and 48 cells per D on the default 30 D x 16 D domain, drag/lift recorded
every step as in a real run, and the wall time that implies for the default dataset's ~95 D/U∞ of simulated time.
"""

from __future__ import annotations

import argparse
import time

import torch

from envs.flow.cfd.solver import CylinderConfig, CylinderFlowSolver


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--cells", type=int, nargs="*", default=[32, 48])
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    print(f"threads={torch.get_num_threads()} device={args.device}")
    print(f"{'cells/D':>8s} {'grid':>11s} {'mode':>9s} {'MLUPS':>8s} {'s per D/U':>10s} {'95 D/U (min)':>13s}")
    for cells in args.cells:
        cfg = CylinderConfig(diameter_cells=cells)
        for compiled in (False, True):
            solver = CylinderFlowSolver(cfg, device=args.device, compile=compiled)
            solver.run(10)  # warm-up (and compilation)
            sync()
            n = args.steps if compiled else max(20, args.steps // 5)
            start = time.perf_counter()
            solver.run(n)
            sync()
            sec = time.perf_counter() - start
            mlups = solver.mlups(sec, n)
            per_unit = sec / n / cfg.dt
            print(
                f"{cells:8d} {cfg.nx:5d}x{cfg.ny:<5d} {'compiled' if compiled else 'eager':>9s} {mlups:8.1f} "
                f"{per_unit:10.2f} {95 * per_unit / 60:13.1f}"
            )


if __name__ == "__main__":
    main()
