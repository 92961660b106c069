#!/usr/bin/env bash
# before and after a change, interleaved, one torch thread, idle machine: the records of
# results/benchmarks/structure_before_after/ (before: a worktree at fa1de77; after: this checkout at the commit after)
#   bash benchmarks/structure_ab.sh BEFORE_WORKTREE [AFTER_WORKTREE (default .)] [OUT (default runs/structure_ab)]
B=$(realpath "${1:?the worktree measured as before, e.g. git worktree add ../before fa1de77}")
A=$(realpath "${2:-.}"); OUT=$(realpath -m "${3:-runs/structure_ab}"); mkdir -p "$OUT"
run() { local side=$1; shift; local d=$B; [ "$side" = after ] && d=$A; (cd $d && OMP_NUM_THREADS=1 PYTHONPATH=$d "$@"); }
{ date; uptime; } > $OUT/load_start.txt
for round in 1 2; do
  for side in before after; do
    run $side python benchmarks/bench_vracer_step.py --threads 1 --rounds 5 > $OUT/step_${side}_$round.txt 2>&1
    uptime >> $OUT/step_${side}_$round.txt
  done
done
for side in before after; do
  run $side python benchmarks/bench_multirun.py --ks 1 7 --e2e-episodes 0 --processes 1 --json $OUT/multirun_$side.json > $OUT/multirun_$side.txt 2>&1
  uptime >> $OUT/multirun_$side.txt
done
{ date; uptime; } > $OUT/load_end.txt
