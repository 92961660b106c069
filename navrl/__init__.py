"""navrl: learn to steer a fixed-speed swimmer through an unsteady cylinder wake with V-RACER and ReF-ER.

* `navrl.vracer` — the algorithm as TorchRL components (network, ReF-ER memory, loss, learner; stacked runs);
* `navrl.experiment` — navigation experiments: config, factories, a run's lifecycle, single and stacked training,
  evaluation, export, figures, the study;
* `navrl.planning` — the time-optimal (Hamilton-Jacobi) yardstick;
* `navrl.backends` — Ray collectors and sweeps.

The algorithm's pieces are re-exported here: ``from navrl import ReFERReplayBuffer, VRACERLoss``, lazily (PEP
562): importing a subpackage (the run layer ``navrl.experiment.run``, the planner, what SAC and PPO runs use) does
not import V-RACER; the first of these names asked of ``navrl`` itself does.
"""

from __future__ import annotations

import importlib
import importlib.util

__version__ = "0.1.0"


def __getattr__(name: str):
    """The algorithm's public names (listed once, in `navrl.vracer`), imported on first use."""
    if name.startswith("__") and name != "__all__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if importlib.util.find_spec(f"{__name__}.{name}") is not None:  # ``navrl.experiment`` before its import
        return importlib.import_module(f"{__name__}.{name}")
    from . import vracer

    if name == "__all__":
        return list(vracer.__all__)
    if name in vracer.__all__:
        return getattr(vracer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    from . import vracer

    return sorted({*globals(), *vracer.__all__})
