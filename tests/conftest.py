"""Hypothesis runs the same examples on every machine, so CI cannot pass or fail by luck.
Search new examples with `pytest --hypothesis-profile=explore`."""

from hypothesis import settings

settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("deterministic")
