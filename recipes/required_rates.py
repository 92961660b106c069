"""What issue 27's two wall-clock targets ask of the V-RACER step, from the committed runs.

    python recipes/required_rates.py

A run of the default recipe does a fixed number of gradient steps for its 20,000 episodes (one per two
transitions collected), and that number is set by the trajectory: how long seed 0's swimmers keep timing out.
For each trajectory seed 0 has followed (each default run and its ``--stop-at-success 0.95`` rerun follow the
same one), this prints the gradient steps of the 20,000 episodes and of the first >= 95 % evaluation (and when
that evaluation came: in the default run, in the rerun that stopped there), the gradient steps a second each
target needs at the least (steps / 840 s and steps / 300 s: nothing else in the run costing any time, and the
process's start, ~10 s before training's clock, left out), and what was measured: the run's own rate (its wall
is the summary's ``wall_seconds``) and the fastest rates ever measured on this machine, a whole run's and the
compiled graph's alone (no collector, no evaluation; the medians of committed benchmark logs).  The velocity
seeds of the letter study (stacked runs, the same algorithm) give the spread of the total.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAINING = ROOT / "results" / "training"
TARGETS = ROOT / "results" / "benchmarks" / "wall_clock_targets"
TRAJECTORIES = {  # (folder, file tag): the code that made the runs
    (TARGETS / "runs", "_every_row"): "30d7ebb (V(s_T) on every row; 2026-12-20)",
    (TARGETS / "runs", "_sorted_ends"): "fae7b69 (V(s_T) on 16 rows, chosen by a sort)",
    (TRAINING, ""): "1c07ee3 = main (16 rows, chosen by a cumulative sum)",
}
GRAPH_LOGS = [  # benchmark logs of main's fused graph alone at the default 2^16 memory: medians in steps/s
    "results/benchmarks/ends_without_sort/probes_ends.log",
    "results/benchmarks/ends_without_sort/probes_inductor.log",
    "results/benchmarks/refresh_ends_only/bench_fused_ends_65536.log",
    "results/benchmarks/wall_clock_targets/graph_alone_65536.log",
]
#: how those logs name the default graph (not the sort, the every-row graph or another inductor option)
DEFAULT_GRAPH = re.compile(r"^(cumsum \(ends_first\)|default|ends_per_step= 16:)\s+median\s+(\d+) steps/s")
WALL_TARGET_S, TIME_TO_95_TARGET_S = 14 * 60, 5 * 60


def load(folder: Path, name: str) -> dict:
    return json.loads((folder / name).read_text())


def graph_medians() -> list[tuple[float, str]]:
    """Every median rate of the default graph in `GRAPH_LOGS`, with its log."""
    out = []
    for rel in GRAPH_LOGS:
        for line in (ROOT / rel).read_text().splitlines():
            m = DEFAULT_GRAPH.match(line.strip())
            if m:
                out.append((float(m.group(2)), rel))
    return out


def main() -> None:
    fastest_run = 0.0
    rows = []
    for (folder, tag), code in TRAJECTORIES.items():
        full = load(folder, f"velocity_seed0_idle{tag}.json")
        t95 = load(folder, f"velocity_seed0_time_to_95{tag}.json")
        fastest_run = max(fastest_run, full["gradient_steps_per_second"], t95["gradient_steps_per_second"])
        evals = load(folder, f"velocity_seed0_idle{tag}_evaluations.json")["periodic_evaluations"]
        first = next(e for e in evals if e["success_rate"] >= 0.95)  # the default run's first >= 95 % evaluation
        rows.append((code, full, t95, first["wall_seconds"]))
    graph = graph_medians()
    fastest_graph, where = max(graph)
    print(f"fastest measured on this machine: a whole run {fastest_run:,.0f} gradient steps/s; the graph alone "
          f"{fastest_graph:,.0f} (median of a benchmark, {where})\n")
    print(f"{'trajectory (code)':52s} {'steps, 20k ep':>13s} {'need /s':>8s} {'run /s':>7s} {'wall':>7s}   "
          f"{'steps to 95 %':>13s} {'need /s':>8s} {'at':>13s}   at the fastest graph: wall, 95 %")
    for code, full, t95, first_95 in rows:
        need_wall = full["gradient_steps"] / WALL_TARGET_S
        need_95 = t95["gradient_steps"] / TIME_TO_95_TARGET_S
        print(f"{code:52s} {full['gradient_steps']:13,d} {need_wall:8,.0f} {full['gradient_steps_per_second']:7,.0f} "
              f"{full['wall_seconds'] / 60:5.1f} m   {t95['gradient_steps']:13,d} {need_95:8,.0f} "
              f"{first_95 / 60:4.1f}, {t95['wall_seconds'] / 60:4.1f} m   "
              f"{full['gradient_steps'] / fastest_graph / 60:5.1f} m, "
              f"{t95['gradient_steps'] / fastest_graph / 60:4.1f} m")
    study = sorted(json.loads(p.read_text())["gradient_steps"]
                   for p in (ROOT / "results" / "study_letter" / "run_summaries").glob("velocity_seed*.json"))
    print(f"\nthe letter study's velocity seeds, 20,000 episodes: {', '.join(f'{s:,d}' for s in study)} gradient steps "
          f"(need {study[0] / WALL_TARGET_S:,.0f}-{study[-1] / WALL_TARGET_S:,.0f} /s for 14 min)")


if __name__ == "__main__":
    main()
