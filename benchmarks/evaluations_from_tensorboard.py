"""Print a run's periodic evaluations (TensorBoard ``eval/success_rate`` and ``eval/wall_seconds``) as the committed
``*_evaluations.json`` files hold them.

    python benchmarks/evaluations_from_tensorboard.py RUN_DIR "how the run was made"
"""

import glob
import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

run, source = sys.argv[1], sys.argv[2]
events = EventAccumulator(glob.glob(f"{run}/tensorboard/**/events*", recursive=True)[0], size_guidance={"scalars": 0})
events.Reload()
evaluations = [{"episode": s.step, "success_rate": s.value, "wall_seconds": w.value}
               for s, w in zip(events.Scalars("eval/success_rate"), events.Scalars("eval/wall_seconds"), strict=True)]
print(json.dumps({"source": source, "periodic_evaluations": evaluations}, indent=1))
