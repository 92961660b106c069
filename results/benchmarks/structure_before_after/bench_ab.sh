#!/usr/bin/env bash
# before (fa1de77, /work/wt_before) and after (HEAD, /work/main), interleaved, one torch thread, idle machine
B=/work/wt_before; A=/work/main; OUT=/work/bench_ab; mkdir -p $OUT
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
