#!/bin/bash
# OpenMP's waiting against the default, end to end: 4,000-episode runs of the default recipe, one at a time, from
# the repository root.  Prints: round, variant, gradient steps, gradient steps/s, learn-phase ms a step, wall s.
#   bash benchmarks/omp_wait_ab.sh > results/benchmarks/ends_without_sort/spin_ab.log
for round in 1 2; do
for v in default spin20k passive; do
  rm -rf runs/spin_$v
  case $v in
    default) envs="";;
    spin20k) envs="GOMP_SPINCOUNT=20000";;
    passive) envs="OMP_WAIT_POLICY=PASSIVE";;
  esac
  env $envs python recipes/train_velocity.py --no-progress --episodes 4000 --eval-every 100000 \
    --final-eval-episodes 100 --out-dir runs/spin_$v > /dev/null 2>&1
  python -c "
import json;d=json.load(open('runs/spin_$v/velocity_seed0/summary.json'));print('$round $v', d['gradient_steps'], round(d['gradient_steps_per_second'],1), round(d['phase_seconds']['learn']/d['gradient_steps']*1e3,4), round(d['wall_seconds'],1))"
done; done
