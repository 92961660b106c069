"""The published study end to end, timed, with the run-overhead gauge before and after it: one tree per call.

    python benchmarks/bench_study_wall.py --record results/benchmarks/run_overhead/study_<commit>.json
    python benchmarks/bench_study_wall.py --tree ../navrl_before --record results/benchmarks/run_overhead/study_<c>.json
    python benchmarks/bench_study_wall.py --gauge-steps 2000 -- --quick --seeds 1 --swimmers velocity   # rehearsal

A study's wall time is its runs' gradient steps over the machine's speed that hour, and the machine here drifts by a
third within minutes; so the study is not compared with one measured on another day, but each with the gauge
(``bench_run_overhead.py``, one round of the default velocity run against its own step) taken just before and just
after it in the same tree: its step rate says how fast the machine was, its ratio how close a run came to its step.
Two trees (before and after a change) are then two calls, in one sitting or in two.

The study is ``OMP_NUM_THREADS=1 python recipes/reproduce.py --task published`` run in the tree (its own code,
``PYTHONPATH`` set to it) into a temporary folder (nothing under ``results/`` or ``runs/`` is touched), with any
arguments after ``--`` appended.  The record gives the tree's commit and cleanliness, the study's wall seconds (and
its own phase split from its ``summary.json``), its runs' gradient steps (``runs.csv``) and their rate, both gauges,
the load average before and after each part, and the machine.  Run it on an idle machine: the figures are timings
(95 min for the study here, about 5 for each gauge).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GAUGE = ROOT / "benchmarks" / "bench_run_overhead.py"


def gauge(tree: Path, steps: int, record: Path) -> dict:
    """One round of the gauge on `tree` (this checkout's gauge, the tree's code); its record's median."""
    cmd = [sys.executable, str(GAUGE), "--trees", str(tree), "--rounds", "1", "--steps", str(steps), "--record",
           str(record)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout[-3000:] + done.stderr[-3000:])
        raise SystemExit(f"the gauge failed on {tree} (exit {done.returncode})")
    arm = json.loads(record.read_text())["arms"][0]
    print(f"gauge: ratio {arm['median']['ratio']:.3f}, run {arm['median']['run_steps_per_s']:.0f} steps/s, alone "
          f"{arm['median']['alone_steps_per_s']:.0f}", flush=True)
    return {**arm["median"], "load_after": arm["rounds"][0]["load_after"]}


def study(tree: Path, out: Path, extra: list[str]) -> dict:
    """The published study in `tree`, into `out`; wall seconds, gradient steps, the study's own phases."""
    cmd = [sys.executable, "recipes/reproduce.py", "--task", "published", "--out", str(out), "--no-progress", *extra]
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    load = os.getloadavg()
    print(f"study: {' '.join(cmd[1:])} (in {tree}; load {load[0]:.2f})", flush=True)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        sys.stderr.write(done.stdout[-3000:] + done.stderr[-3000:])
        raise SystemExit(f"the study failed in {tree} (exit {done.returncode})")
    rows = list(csv.DictReader(open(out / "runs.csv")))
    steps = sum(int(r["gradient_steps"]) for r in rows)
    phases = json.loads((out / "summary.json").read_text()).get("wall_seconds", {})
    print(f"study: {wall / 60:.1f} min, {len(rows)} runs, {steps:,} gradient steps ({steps / wall:.0f}/s)", flush=True)
    return {"wall_seconds": wall, "runs": len(rows), "gradient_steps": steps, "gradient_steps_per_s": steps / wall,
            "load_before": load, "load_after": os.getloadavg(), "study_wall_seconds": phases,
            "success": {f"{r['swimmer']}_seed{r['seed']}": float(r["success_rate"]) for r in rows}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose study is timed (default: this one)")
    p.add_argument("--gauge-steps", type=int, default=60_000, help="gradient steps of each gauge's window")
    p.add_argument("--record", type=Path, default=None, help="write the figures to this JSON file")
    p.add_argument("study_args", nargs=argparse.REMAINDER, help="after --: more arguments for reproduce.py")
    args = p.parse_args(argv)
    tree = args.tree.resolve()
    if not (tree / "recipes" / "reproduce.py").is_file():
        p.error(f"{tree} is not a navrl checkout (no recipes/reproduce.py)")
    extra = [a for a in args.study_args if a != "--"]
    sys.path.insert(0, str(ROOT))
    from navrl.experiment.provenance import provenance, relative_argv

    load0 = os.getloadavg()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus; load average {load0}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        before = gauge(tree, args.gauge_steps, Path(tmp) / "gauge_before.json")
        timed = study(tree, Path(tmp) / "study", extra)
        after = gauge(tree, args.gauge_steps, Path(tmp) / "gauge_after.json")
    print(f"study {timed['wall_seconds'] / 60:.1f} min at {timed['gradient_steps_per_s']:.0f} steps/s; the step alone "
          f"{before['alone_steps_per_s']:.0f} before and {after['alone_steps_per_s']:.0f} after (ratios "
          f"{before['ratio']:.3f}, {after['ratio']:.3f})")
    if args.record is not None:
        origin = provenance([], root=tree)
        given = argv if argv is not None else sys.argv[1:]
        record = {"command": ["python", *relative_argv([__file__, *given], ROOT)],
                  "tree": {"name": tree.name, "git_commit": origin["git_commit"], "git_clean": origin["git_clean"]},
                  "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                              "platform": platform.platform()},
                  "load_before": load0, "study_arguments": extra, "gauge_steps": args.gauge_steps,
                  "gauge_before": before, "study": timed, "gauge_after": after,
                  "date": time.strftime("%Y-%m-%d %H:%M %Z")}
        args.record.parent.mkdir(parents=True, exist_ok=True)
        args.record.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {args.record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
