"""Entry of a single subcommand run as `python -m PACKAGE.process`, without the full `ecoramp` parser
(which imports the simulator): agents and the RSU start faster and lighter."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable

from messages.errors import UserError


class OneLineParser(argparse.ArgumentParser):
    """argparse with its errors on one line, like the project's own (no usage block before them);
    the subcommands' parsers are of this class too (add_subparsers takes the parent's)."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def standalone(name: str, register: Callable[[argparse._SubParsersAction], None], argv: list[str] | None) -> int:
    parser = OneLineParser(prog="ecoramp")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args([name, *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"ecoramp {name}: error: {exc}", file=sys.stderr)
        return 2


def ignore_terminal_interrupt_if_child() -> None:
    """A child of the harness (`--lifeline`) leaves a terminal's Ctrl-C to the harness, which stops
    it in order. Called at the top of a process module, before its slow imports."""
    if "--lifeline" in sys.argv:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def stop_on_signals(stop: threading.Event, lifeline: bool) -> None:
    """SIGTERM (and SIGINT, unless the process is the harness's child) sets `stop`."""
    for sig in (signal.SIGTERM,) if lifeline else (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
