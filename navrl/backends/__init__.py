"""Where the work runs besides this process, on Ray (an optional extra), one module per job:

* `navrl.backends.ray_runtime`: import Ray or say how to install it; start, join and stop a Ray instance;
* `navrl.backends.ray_collectors`: one run's collectors as TorchRL Ray workers (``--backend ray``), with restarts.

A sweep of whole runs on Ray is a study: `navrl.studies.ray_sweep`.  This package imports nothing from
`navrl.experiment` (the run core uses it, not the other way round).

Nothing here imports Ray at module level, and this package imports none of them: the core install needs no Ray.
"""
