"""Print how fast runs are training now, from their TensorBoard event files alone: episodes, transitions, the
transitions an episode and the gradient steps a second per run over the last K logged points (their events' wall
times), and the hours of one core the rest of the budget would take at those rates.

    python benchmarks/training_rate_from_tensorboard.py runs/learners_full/tensorboard/sac_flow_blind_seed* [--last 12]

Read while the runs train (a paused or resumed stretch inside the window lowers the rate).
"""

import argparse
from pathlib import Path

from navrl.experiment.export import load_event_accumulator

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("runs", type=Path, nargs="+", help="a run's TensorBoard folder (one per run)")
p.add_argument("--last", type=int, default=12, help="logged points the rates are taken over")
p.add_argument("--episodes", type=int, default=20_000, help="the runs' budget")
args = p.parse_args()
for run in args.runs:
    acc = load_event_accumulator(run)
    if acc is None or "train/frames" not in acc.Tags().get("scalars", []):
        print(f"{run}: no train/frames logged")
        continue
    frames, steps = acc.Scalars("train/frames")[-args.last:], acc.Scalars("train/gradient_steps")[-args.last:]
    per_episode = (frames[-1].value - frames[0].value) / max(frames[-1].step - frames[0].step, 1)
    rate = (steps[-1].value - steps[0].value) / max(steps[-1].wall_time - steps[0].wall_time, 1e-9)
    left = max(args.episodes - frames[-1].step, 0) * per_episode / rate / 3600
    print(f"{run.name}: {frames[-1].step:,} episodes, {frames[-1].value:,.0f} transitions; last {args.last} points: "
          f"{per_episode:.1f} transitions an episode, {rate:.1f} gradient steps/s; "
          f"{left:.0f} h of one core for the rest at this rate")
