"""navrl: learn to steer a fixed-speed swimmer through an unsteady cylinder wake with V-RACER and ReF-ER.

* `navrl.vracer` — the algorithm as TorchRL components (network, ReF-ER memory, loss, learner; stacked runs);
* `navrl.experiment` — navigation experiments: config, factories, a run's lifecycle, single and stacked training,
  evaluation, export, figures, the study;
* `navrl.planning` — the time-optimal (Hamilton-Jacobi) yardstick;
* `navrl.backends` — Ray collectors and sweeps.

The algorithm's pieces are re-exported here: ``from navrl import ReFERReplayBuffer, VRACERLoss``.
"""

from . import vracer as _vracer
from .vracer import *  # noqa: F403 - the algorithm's public names, listed once in navrl.vracer

__version__ = "0.1.0"

__all__ = list(_vracer.__all__)
