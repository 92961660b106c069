"""Print a run's periodic evaluations (TensorBoard ``eval/success_rate`` and ``eval/wall_seconds``) as the committed
``*_evaluations.json`` files hold them.

    python benchmarks/evaluations_from_tensorboard.py RUN_DIR "how the run was made"
"""

import glob
import json
import sys
from pathlib import Path

from navrl.experiment.export import tensorboard_series

run, source = sys.argv[1], sys.argv[2]
events = Path(glob.glob(f"{run}/tensorboard/**/events*", recursive=True)[0]).parent
series = tensorboard_series(events, ("eval/success_rate", "eval/wall_seconds"))
evaluations = [{"episode": step, "success_rate": s, "wall_seconds": w}
               for (step, s), (_, w) in zip(series["eval/success_rate"], series["eval/wall_seconds"], strict=True)]
print(json.dumps({"source": source, "periodic_evaluations": evaluations}, indent=1))
