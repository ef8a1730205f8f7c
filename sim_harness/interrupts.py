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
    """Within the block, SIGINT and SIGTERM are only noted; as it ends (an exception too), the
    previous handlers are put back and the noted signals raised again in arrival order, each once,
    until a handler raises. An ignored signal stays ignored (a child started meanwhile inherits
    that). Only the main thread has signal handlers; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    old: list[tuple[int, object]] = []
    try:
        for s in HELD:
            h = signal.getsignal(s)
            if h is signal.SIG_IGN or h is None:  # (None: a handler not set from Python: left alone)
                continue
            old.append((s, h))
            signal.signal(s, lambda signum, _frame: got.append(signum))
        yield
    finally:
        _restore(old)  # a signal now runs its own handler: one raised while restoring goes on from here
        for s in dict.fromkeys(got):
            signal.raise_signal(s)


def _restore(old: list[tuple[int, object]]) -> None:
    """Put the handlers back, every one even if a signal's handler raises on the way."""
    if old:
        try:
            signal.signal(*old[0])
        finally:
            _restore(old[1:])
