"""The Ray runtime of a recipe: import Ray (an optional extra) or say how to install it, and start and stop it.

Shared by the collector backend (`navrl.backends.ray_collectors`), the sweep runner (`navrl.studies.ray_sweep`)
and `benchmarks/bench_ray.py`.  Ray itself is imported only inside these functions, so the core install imports
this module (and `navrl.experiment`) without it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

__all__ = ["LOCAL_OBJECT_STORE_BYTES", "RAY_INSTALL_HINT", "RayRuntime", "ray_runtime", "require_ray"]

RAY_INSTALL_HINT = "pip install -e .[ray]"
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2  # batches are a few hundred kB; Ray's default is 30 % of RAM


def require_ray() -> ModuleType:
    """Import Ray or fail with the command that installs it (Ray is an optional extra of navrl)."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            f"--backend ray (and run_on_ray) need Ray, which is an optional extra of navrl. Install it with:\n"
            f"    {RAY_INSTALL_HINT}\n(or: pip install 'ray[default]>=2.61,<2.62'). The default --backend local "
            f"needs nothing more."
        ) from err
    return ray


class RayRuntime:
    """A handle on Ray for one recipe: connect to ``address``, reuse this process's Ray, or start a local instance.

    Why a class and not ``ray.init`` inline: whoever starts Ray must stop it (a recipe run without ``--ray-address``
    leaves no Ray processes behind), and nobody else may (a test or sweep that initialised Ray keeps it across
    runs; a restart of the collectors must not take Ray down with it).
    """

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None) -> None:
        self.address = address or None
        self.num_cpus = num_cpus
        self.owned = False

    def start(self) -> RayRuntime:
        ray = require_ray()
        if ray.is_initialized():  # the caller's Ray (a sweep task, a test, a notebook): use it, never stop it
            return self
        if self.address is None:
            # address="local": a fresh instance even when RAY_ADDRESS points elsewhere; no dashboard (it costs a
            # core's worth of start-up on a laptop; `ray start --head` gives one); a small object store.
            ray.init(address="local", num_cpus=self.num_cpus, include_dashboard=False,
                     object_store_memory=LOCAL_OBJECT_STORE_BYTES)
        else:
            ray.init(address=self.address)
        self.owned = True
        return self

    def stop(self) -> None:
        if self.owned:
            import ray

            ray.shutdown()
            self.owned = False


@contextmanager
def ray_runtime(address: str | None = None, *, num_cpus: int | None = None) -> Iterator[RayRuntime]:
    """``with ray_runtime(...)``: :class:`RayRuntime` started on entry and stopped (if started here) on exit."""
    runtime = RayRuntime(address, num_cpus=num_cpus).start()
    try:
        yield runtime
    finally:
        runtime.stop()
