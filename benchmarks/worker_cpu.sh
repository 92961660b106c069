#!/bin/bash
# CPU seconds of a default run's processes and threads, 45 s into its first 3,000 episodes (from /proc).
#   bash benchmarks/worker_cpu.sh > results/benchmarks/wall_clock_targets/worker_cpu.log
out=$(mktemp -d)
uptime
python recipes/train_velocity.py --no-progress --episodes 3000 --eval-every 100000 --final-eval-episodes 100 \
    --out-dir "$out" > "$out/log" 2>&1 &
main=$!
sleep 45
for p in $main $(pgrep -P $main); do
    echo "process $p ($([ $p = $main ] && echo trainer || echo "child: the collector worker"))"
    for t in /proc/$p/task/*; do
        awk -v t="$(basename $t)" '{printf "  thread %s: user %.2f s, system %.2f s\n", t, $14/100, $15/100}' $t/stat
    done
done
wait $main
uptime
