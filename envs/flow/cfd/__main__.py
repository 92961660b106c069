"""Command line: generate a periodic cylinder-wake dataset.

    python -m envs.flow.cfd --re 400 --diameter-cells 32 --out envs/flow/data/cylinder_re400.h5

An interrupted run resumes from `<out>.ckpt` when started again with the same arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from .generate import CylinderWakeRun, RecordingPlan, expected_seconds
from .solver import CylinderConfig


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m envs.flow.cfd",
        description="Simulate 2-D flow past a cylinder (lattice Boltzmann) until the vortex shedding is periodic, "
        "measure the shedding period from the lift, and store whole periods of u, v, vorticity and pressure.",
    )
    d, r = CylinderConfig(), RecordingPlan()
    p.add_argument("--re", type=float, default=d.re, help="Reynolds number U∞D/ν (default %(default)s)")
    p.add_argument(
        "--diameter-cells", type=int, default=d.diameter_cells, help="lattice cells per diameter (default %(default)s)"
    )
    p.add_argument(
        "--u-lattice",
        type=float,
        default=d.u_lattice,
        help="free-stream speed in lattice units, ≤ 0.1 (default %(default)s)",
    )
    p.add_argument(
        "--domain",
        type=float,
        nargs=3,
        metavar=("X_MIN", "X_MAX", "HALF_HEIGHT"),
        default=(d.x_min, d.x_max, d.half_height),
        help="simulation domain in D (default %(default)s)",
    )
    p.add_argument(
        "--sponge-length", type=float, default=d.sponge_length, help="outlet sponge length in D (default %(default)s)"
    )
    p.add_argument("--out", type=Path, required=True, help="output HDF5 file")
    p.add_argument(
        "--snapshots-per-period",
        type=int,
        default=r.snapshots_per_period,
        help="stored frames per shedding period (default %(default)s)",
    )
    p.add_argument(
        "--periods", type=int, default=r.periods, help="whole shedding periods to store (default %(default)s)"
    )
    p.add_argument(
        "--store-spacing",
        type=float,
        default=r.store_spacing,
        help="grid spacing of the stored fields in D (default %(default)s)",
    )
    p.add_argument(
        "--window",
        type=float,
        nargs=4,
        metavar=("X0", "X1", "Y0", "Y1"),
        default=r.window,
        help="stored window in D (default %(default)s: the navigation area with a 0.5 D margin)",
    )
    p.add_argument(
        "--min-time",
        type=float,
        default=r.min_time,
        help="simulate at least this long before testing periodicity, D/U∞",
    )
    p.add_argument("--max-time", type=float, default=r.max_time, help="give up if not periodic by this time, D/U∞")
    p.add_argument(
        "--tolerance",
        type=float,
        default=r.period_tolerance,
        help="periodic when the last cycles' period and lift peak-to-peak vary by less than this fraction",
    )
    p.add_argument("--check-cycles", type=int, default=r.check_cycles, help="cycles that must agree before recording")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--no-compile", action="store_true", help="run the eager solver (slower; no compiler needed)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    p.add_argument("--checkpoint", type=Path, default=None, help="checkpoint path (default: <out>.ckpt)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint and start afresh")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    x_min, x_max, half_height = args.domain
    try:
        config = CylinderConfig(
            re=args.re,
            diameter_cells=args.diameter_cells,
            u_lattice=args.u_lattice,
            x_min=x_min,
            x_max=x_max,
            half_height=half_height,
            sponge_length=args.sponge_length,
        )
        plan = RecordingPlan(
            snapshots_per_period=args.snapshots_per_period,
            periods=args.periods,
            store_spacing=args.store_spacing,
            window=tuple(args.window),
            min_time=args.min_time,
            max_time=args.max_time,
            check_cycles=args.check_cycles,
            period_tolerance=args.tolerance,
            ptp_tolerance=args.tolerance,
        )
        run = CylinderWakeRun(
            config,
            plan,
            args.out,
            checkpoint=args.checkpoint,
            device=args.device,
            compile=not args.no_compile,
            progress=not args.quiet,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.restart:
        run.checkpoint.unlink(missing_ok=True)
    try:
        resumed = run.try_resume()
    except ValueError as e:
        print(f"error: cannot resume from {run.checkpoint}: {e}", file=sys.stderr)
        return 2
    if resumed:
        print(
            f"resuming from {run.checkpoint} at t = {run.solver.time:.2f} D/U∞ ({run.progress.phase})", file=sys.stderr
        )
    print(
        f"grid {config.nx} x {config.ny}, tau = {config.tau:.4f}, blockage {config.blockage:.2%}; "
        f"~{expected_seconds(config, 100.0) / 60:.0f} min per 100 D/U∞ at 100 MLUPS",
        file=sys.stderr,
    )
    path = run.run()
    summary = run.summary()
    print(json.dumps({"out": str(path), **summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
