"""Where the work runs besides this process, on Ray (an optional extra), one module per job:

* `navrl.backends.ray_runtime`: import Ray or say how to install it; start, join and stop a Ray instance;
* `navrl.backends.ray_collectors`: one run's collectors as TorchRL Ray workers (``--backend ray``), with restarts;
* `navrl.backends.ray_sweep`: a sweep, one `train` per Ray task (``recipes/reproduce.py --backend ray``).

Nothing here imports Ray at module level, and this package imports none of them: the core install needs no Ray.
"""
