#!/bin/bash
# A first run on a machine, as a newcomer sees it: an empty inductor cache, the progress bar on, 1,000 episodes
# (the fused step's graph compiles once the memory holds its 8,192 warm-up frames, at ~470 episodes).
#   bash benchmarks/cold_first_run.sh > results/benchmarks/wall_clock_targets/cold_first_run.log
out=$(mktemp -d)
uptime
/usr/bin/time -f "wall %e s" env TORCHINDUCTOR_CACHE_DIR="$out/inductor" python recipes/train_velocity.py --progress \
    --episodes 1000 --eval-every 500 --final-eval-episodes 100 --out-dir "$out" 2>&1 | tr '\r' '\n' | awk 'NF' | uniq
uptime
