"""The default velocity run's wall time to its first periodic evaluation at or above a success rate, over seeds,
with the run-overhead gauge's step rate beside it.

    python benchmarks/bench_time_to_95.py [--seeds 0 1 2 3 4] [--success 0.95] [--record FILE]

Each seed is ``python recipes/train_velocity.py --seed S --stop-at-success 0.95`` (the default run, stopped after
the first periodic evaluation that reaches the rate; its final evaluation cut to 100 episodes, which it runs after
the time measured), one after another in a temporary folder; its time is the run's own ``wall_seconds`` (training
from its start to that evaluation, the evaluation included).  A gauge round (`bench_run_overhead.py --rounds 1`)
before and after gives the machine's step rate that hour and the run's ratio to it: the time to 95 % is the
trajectory's gradient steps over that rate.  Run it on an idle machine: the figures are timings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def gauge() -> dict:
    """One round of the run-overhead gauge (its ratio and the step alone's rate)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "gauge.json"
        subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_run_overhead.py"), "--rounds", "1",
                        "--record", str(out)], cwd=ROOT, check=True, capture_output=True, text=True)
        return json.loads(out.read_text())["arms"][0]["median"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--success", type=float, default=0.95, help="the periodic evaluation's success rate to reach")
    p.add_argument("--no-gauge", action="store_true", help="leave out the gauge rounds before and after")
    p.add_argument("--record", type=Path, default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)
    if not 0 < args.success <= 1:
        p.error(f"--success is a rate in (0, 1], got {args.success}")
    from navrl.experiment.provenance import provenance

    prov = provenance(argv, script=__file__) if argv is not None else provenance()
    load0 = os.getloadavg()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus; load average {load0}", flush=True)
    before = None if args.no_gauge else gauge()
    if before:
        print(f"gauge before: ratio {before['ratio']:.3f}, step alone {before['alone_steps_per_s']:.0f} steps/s",
              flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as out:
        for seed in args.seeds:
            t0 = time.perf_counter()
            cmd = [sys.executable, "recipes/train_velocity.py", "--seed", str(seed), "--stop-at-success",
                   str(args.success), "--no-progress", "--final-eval-episodes", "100", "--out-dir", out]
            done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if done.returncode != 0:
                sys.stderr.write(done.stdout[-3000:] + done.stderr[-3000:])
                raise SystemExit(f"seed {seed} failed (exit {done.returncode})")
            summary = json.loads((Path(out) / f"velocity_seed{seed}" / "summary.json").read_text())
            reached = "success" in str(summary.get("stopped_by", ""))
            row = {"seed": seed, "reached": reached, "wall_seconds": summary["wall_seconds"],
                   "episodes": summary["episodes"], "gradient_steps": summary["gradient_steps"],
                   "gradient_steps_per_second": summary["gradient_steps_per_second"],
                   "stopped_by": summary.get("stopped_by"), "process_seconds": time.perf_counter() - t0,
                   "load_after": os.getloadavg()[0]}
            rows.append(row)
            print(f"seed {seed}: {'reached' if reached else 'did NOT reach'} {args.success:.1%} after "
                  f"{row['wall_seconds'] / 60:.2f} min, {row['episodes']:,} episodes, {row['gradient_steps']:,} "
                  f"gradient steps ({row['gradient_steps_per_second']:.0f}/s); load {row['load_after']:.2f}",
                  flush=True)
    after = None if args.no_gauge else gauge()
    if after:
        print(f"gauge after: ratio {after['ratio']:.3f}, step alone {after['alone_steps_per_s']:.0f} steps/s")
    times = [r["wall_seconds"] for r in rows if r["reached"]]
    median = statistics.median(times) if len(times) == len(rows) else None
    print(f"median time to {args.success:.1%}: " + (f"{median / 60:.2f} min over {len(rows)} seeds" if median
                                                   else "undefined: a seed did not reach it"))
    load1 = os.getloadavg()
    print(f"load average after: {load1}")
    if args.record is not None:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        args.record.write_text(json.dumps({
            "provenance": prov, "machine": {"processor": platform.processor() or platform.machine(),
                                            "cpus": os.cpu_count(), "platform": platform.platform()},
            "load_before": load0, "load_after": load1, "success": args.success, "median_wall_seconds": median,
            "gauge_before": before, "gauge_after": after, "seeds": rows}, indent=1) + "\n")
        print(f"wrote {args.record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
