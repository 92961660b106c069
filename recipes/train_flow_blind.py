"""Train the flow-blind swimmer: senses only its position relative to the target, Δx, Δy (the letter: nearly 40 %).

    python recipes/train_flow_blind.py                    # the letter's set-up: 20,000 episodes
    python recipes/train_flow_blind.py --episodes 2000 --seed 3
    python recipes/train_flow_blind.py --resume           # continue a killed run from its last checkpoint
    tensorboard --logdir runs/tensorboard         # watch it

The whole story (env, policy, collector, ReF-ER memory, V-RACER loss, optimiser, logger, loop) is
`navrl.experiment.single_run.train`; this file only says which swimmer. Every hyper-parameter is a flag (see --help).
"""

import sys

from navrl.experiment.config import VRACERConfig
from navrl.experiment.single_run import main

CONFIG = VRACERConfig(sensors="flow_blind")

if __name__ == "__main__":
    sys.exit(main(CONFIG, description=__doc__))
