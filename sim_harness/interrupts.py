"""Ctrl-C and SIGTERM held back while the harness starts a child and takes note of it.

The harness's handlers raise at any bytecode. Raised inside `subprocess.Popen` after its fork, the
exception leaves a running child the harness never learnt of: it cannot stop or wait for it, and
the child outlives the run (a study's run worker, in its own session, for a whole run).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

HELD = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def signals_held() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM are only noted; as it ends, the previous handlers are
    put back and each noted signal is raised again, once, so they act as if it came just then.
    Only the main thread has signal handlers; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    old = {s: signal.signal(s, lambda signum, _frame: got.append(signum)) for s in HELD}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)  # (None: a handler not set from Python)
    for s in dict.fromkeys(got):
        signal.raise_signal(s)
