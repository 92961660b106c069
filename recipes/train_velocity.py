"""Train the velocity swimmer: senses Δx, Δy and the local flow velocity (u, v) — the letter's near-100 % swimmer.

    python recipes/train_velocity.py                    # the letter's set-up: 20,000 episodes
    python recipes/train_velocity.py --episodes 2000 --seed 3
    python recipes/train_velocity.py --resume           # continue a killed run from its last checkpoint
    tensorboard --logdir runs/tensorboard         # watch it

V-RACER's learner (network, ReF-ER memory, loss, Adam: `navrl.experiment.factories.make_vracer_learner`) in the one
training loop of every learner (`navrl.experiment.training.train`: collector, logger, evaluations, checkpoints);
this file only says which swimmer. Every hyper-parameter is a flag (see --help).
"""

import sys

from navrl.experiment.config import VRACERConfig
from navrl.experiment.single_run import main

CONFIG = VRACERConfig(sensors="velocity")

if __name__ == "__main__":
    sys.exit(main(CONFIG, description=__doc__))
