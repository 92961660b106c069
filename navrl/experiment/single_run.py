"""Train one navigation swimmer with V-RACER + ReF-ER: `train(cfg)` is the one training loop
(`navrl.experiment.training.train`) with V-RACER's learner (`navrl.experiment.factories.make_vracer_learner`).

What the learner is built from lives in `navrl.experiment.factories` (network, ReF-ER memory, V-RACER loss,
fused Adam), the loop in `navrl.experiment.training`, the run's directory, logger, schedule and outputs in
`navrl.experiment.run`.  Nothing imports this module but the recipes (and the Ray backend, which runs `train` as
a task).
"""

from __future__ import annotations

from . import training
from .config import VRACERConfig
from .factories import make_vracer_learner

__all__ = ["main", "train"]


def train(cfg: VRACERConfig) -> dict:
    """Train one V-RACER swimmer; returns the final evaluation summary (also written to <run>/summary.json).
    Expected faults raise :class:`~navrl.experiment.run.RunStopped` (see `navrl.experiment.training.train`)."""
    return training.train(cfg, make_vracer_learner)


def main(defaults: VRACERConfig, description: str | None = None, argv: list[str] | None = None) -> int:
    """A V-RACER recipe's command line (`navrl.experiment.training.main`)."""
    return training.main(defaults, make_vracer_learner, description=description, argv=argv)
