"""Hypothesis runs the same examples on every machine, so CI cannot pass or fail by luck.
Search new examples with `pytest --hypothesis-profile=explore`.

The trackers' compiled loops (rsu/_kernels.py) are loaded, or compiled into numba's cache after
an edit, once per test process before any test runs: an RSU process a test starts then loads them
from the cache, instead of compiling (~4 s) inside a lockstep phase or a test's time budget."""

from hypothesis import settings

from rsu import _kernels

settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("deterministic")


def pytest_sessionstart(session) -> None:
    _kernels.warm_up()
