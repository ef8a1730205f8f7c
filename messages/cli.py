"""Entry of a single subcommand run as `python -m PACKAGE.process`, without the full `ecoramp` parser
(which imports the simulator): agents and the RSU start faster and lighter."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from typing import NoReturn

from messages.errors import UserError


class OneLineParser(argparse.ArgumentParser):
    """argparse with its errors on one line, like the project's own (no usage block before them);
    the subcommands' parsers are of this class too (add_subparsers takes the parent's)."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


SESSION_FLAGS = {"connect": "--connect", "listen": "--listen", "zenoh_config": "--zenoh-config"}


def standalone(name: str, register: Callable[[argparse._SubParsersAction], None], argv: list[str] | None) -> int:
    parser = OneLineParser(prog="ecoramp")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args([name, *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"ecoramp {name}: error: {as_flags(exc)}", file=sys.stderr)
        return 2


def as_flags(exc: UserError) -> UserError:
    """A session set-up error (messages.session names its inputs) named as the flag the user typed."""
    head, dot, rest = exc.field.partition(".")
    if head not in SESSION_FLAGS:
        return exc
    return UserError(SESSION_FLAGS[head] + dot + rest, exc.expected, exc.got)


def process_main(main: Callable[[], int]) -> NoReturn:
    """Run a Zenoh process's main and end it with exit_process, a crash included (its traceback,
    exit 1; a Ctrl-C, 130). argparse's exits (usage, --help) come before any session and end as usual."""
    try:
        code = main()
    except SystemExit:
        raise
    except KeyboardInterrupt:  # (before its signal handlers are in place)
        code = 130
    except BaseException:
        traceback.print_exc()
        code = 1
    exit_process(code)


def exit_process(code: int) -> NoReturn:
    """End a Zenoh process (agent, RSU) once its sessions are closed and its files written, without
    the interpreter's teardown. Zenoh's Rust threads may still take the GIL while the interpreter
    finalizes; CPython ends such a thread with a forced unwind, which aborts when it crosses Rust
    frames (SIGABRT, "FATAL: exception not rethrown": once in CI, a pool worker that had already
    written its stats). The recording writer ends the same way (sim_harness.run_recording)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (the harness, an ssh channel gone) or a closed file
            pass
    os._exit(code)


def stdout_to_devnull() -> None:
    """Once stdout's reader has gone (a closed pipe): later writes, and the final flush, go nowhere
    instead of raising BrokenPipeError again."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def ignore_terminal_interrupt_if_child() -> None:
    """A child of the harness (`--lifeline`) leaves a terminal's Ctrl-C to the harness, which stops
    it in order. Called at the top of a process module, before its slow imports."""
    if "--lifeline" in sys.argv:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def stop_on_signals(stop: threading.Event, lifeline: bool) -> None:
    """SIGTERM (and SIGINT, unless the process is the harness's child) sets `stop`."""
    for sig in (signal.SIGTERM,) if lifeline else (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
