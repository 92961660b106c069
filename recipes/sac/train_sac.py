"""Train a navigation swimmer with TorchRL's SAC: the same env, run layer, evaluations and files as V-RACER.

    python recipes/sac/train_sac.py --sensors velocity --task published           # 20,000 episodes
    python recipes/sac/train_sac.py --sensors flow_blind --episodes 4000 --seed 1
    python recipes/sac/train_sac.py --resume                                       # after a kill
    python recipes/evaluate.py runs/sac_velocity_seed0/policy.pt                  # like any policy
    python recipes/sac/train_sac.py --sensors flow_blind --seeds 0 1 2 3 4        # five seeds, one stacked step

The story: an actor (squashed Gaussian heading) and two Q nets, TorchRL's `SACLoss` with its Polyak target update, a
uniform replay memory, one Adam — built in `sac_factories.py` — and `SACLearner.update` (`sac_learner.py`), which is
the whole algorithm per collected batch: store it, then once the memory holds `init_random_frames` transitions take
`utd_ratio` gradient steps per new transition (sample, loss, backward, finite check, Adam, target update).
`navrl.experiment.training.train` runs the rest (collectors, TensorBoard, periodic evaluation, checkpoints, resume,
fault handling, the exported policy, the summary), exactly as for V-RACER. With ``--seeds`` the runs of those seeds
train in one process as one stack (`StackedSACGroup`: one vmapped `SACLoss` step for all of them, each run its own
memory, collector, files and checkpoint). Hyper-parameters are TorchRL's SAC defaults (`sac_factories.py` says which
and the two changes); every one is a flag (--help).
"""

from __future__ import annotations

import sys

from sac_factories import SACConfig
from sac_learner import SACLearner, StackedSACGroup

from navrl.experiment.training import main

if __name__ == "__main__":
    sys.exit(main(SACConfig(), SACLearner, description=__doc__, stacked=StackedSACGroup))
