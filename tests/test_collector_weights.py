"""The local multi-process collectors' weight sync (`navrl.experiment.factories.make_collector`): after
`update_policy_weights_()` the workers act with the trainer's weights from the next batch they start, which is
what lets an idle machine's runs repeat each other (docs/training.md)."""

from __future__ import annotations

import pytest
import torch

from navrl.experiment.config import VRACERConfig
from navrl.experiment.factories import make_collector, make_network


@pytest.mark.parametrize("sync", [False, True], ids=["async_collector", "sync_collector"])
def test_the_next_batch_a_worker_starts_after_an_update_is_collected_with_the_new_weights(sync):
    cfg = VRACERConfig(sensors="velocity", workers=1, envs_per_worker=8, frames_per_batch=64, sync_collector=sync,
                       max_restarts=0)
    ac = make_network(cfg)
    collector = make_collector(cfg, ac.policy, seed=0)
    try:
        batches = iter(collector)
        next(batches)  # the asynchronous collector's worker now starts the next batch, with the first weights
        scheme = collector._collector._weight_sync_schemes["policy"]
        assert scheme.atomic and scheme.sync, "the trainer waits until the worker has the new weights"
        heading = 0.25  # every action's mean this value: the network zeroed, the head's mean bias set
        with torch.no_grad():
            for p in ac.net.parameters():
                p.zero_()
            ac.net.head.bias[0] = heading
        for _ in range(2):  # twice: the second send first collects the first one's acknowledgement
            collector.update_policy_weights_()
        fresh = None  # how many batches came before the first one collected wholly with the new weights
        for late in range(4):
            data = next(batches)
            if torch.allclose(data["loc"], torch.full_like(data["loc"], heading)):
                fresh = late
                break
        assert fresh is not None, f"the workers never acted with the new weights: loc {data['loc'][:4].flatten()}"
        # the synchronous collector starts a batch when it is asked for one; the asynchronous one started the
        # batch it hands out next before the update (it may have been finished with the old weights)
        assert (fresh == 0) if sync else (fresh <= 1), fresh
    finally:
        collector.shutdown()
