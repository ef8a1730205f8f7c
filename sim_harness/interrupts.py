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
    old: dict[int, object] = {}
    held = True

    def handler(signum, frame):
        if held:
            got.append(signum)
        else:  # (the block has ended, but a signal came before this handler was replaced)
            _forward(old[signum], signum, frame)

    try:
        for s in HELD:
            h = signal.getsignal(s)
            if h is signal.SIG_IGN or h is None:  # (None: a handler not set from Python: left alone)
                continue
            old[s] = h
            signal.signal(s, handler)
        yield
    finally:
        held = False  # a handler that raises while they are put back leaves `handler`, which forwards
        for s, h in old.items():
            signal.signal(s, h)
        for s in dict.fromkeys(got):
            signal.raise_signal(s)


def _forward(h, signum: int, frame) -> None:
    if h is signal.SIG_DFL:
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)
    else:
        h(signum, frame)
