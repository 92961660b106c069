"""Shared fixtures."""

import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread: the CI box has two cores shared with other jobs, and the small tensors of these tests
    are overhead-bound, so a second thread only adds contention."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session", autouse=True)
def wake_cache(tmp_path_factory):
    """A wake cache of the session's own (`envs.flow.wakes`), where no wake may be generated: no test reads or
    fills the user's ``~/.cache/navrl/wakes``, and one that would start an hour of CFD fails at once, naming the
    command (`NAVRL_GENERATE_WAKES=0`; the recipes the tests run as subprocesses inherit both)."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("wakes")
        mp.setenv("NAVRL_WAKES", str(path))
        mp.setenv("NAVRL_GENERATE_WAKES", "0")
        yield path
