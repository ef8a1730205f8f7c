"""`ecoramp` console command.

Each subcommand lives in the package that owns it and exposes `register(subparsers)`,
which adds its parser and sets `func` (called with the parsed args; returns an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from messages.cli import OneLineParser, as_flags, process_main, stdout_to_devnull

# subcommand -> module that owns it (Fig. 2: wire, ramp level, vehicle level, world)
SUBCOMMANDS = {
    "bus": "messages.tap",
    "run": "sim_harness.run_cmd",
    "rsu": "rsu.process",
    "agent": "vehicle_agent.process",
    "study": "sim_harness.study",
    "report": "sim_harness.report",
    "view": "sim_harness.view",
}


ZENOH_COMMANDS = ("agent", "rsu", "bus")  # subcommands that are a Zenoh process and nothing else


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="ecoramp",
        description=(
            "Hierarchical eco-ramp merging (Zhao et al.) as a distributed V2X system: "
            "an RSU and one agent per CAV over Eclipse Zenoh, SUMO as the world, Rerun recordings."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in SUBCOMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # a subcommand not built yet
            if exc.name and module.startswith(exc.name):
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from messages.errors import RunFailure, UserError

    args = None
    try:
        parser = build_parser()  # (imports every subcommand's package: a Ctrl-C may come now too)
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except UserError as exc:
        if getattr(args, "command", None) in ZENOH_COMMANDS:
            exc = as_flags(exc)
        print(f"ecoramp: error: {exc}", file=sys.stderr)
        return 2
    except RunFailure as exc:
        print(f"ecoramp: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ecoramp: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The console script. Output into a closed pipe ends it quietly (exit 141, as SIGPIPE would).
    `agent`, `rsu` and `bus` are Zenoh processes only: they end without the interpreter's teardown,
    as `python -m vehicle_agent.process` / `rsu.process` do (messages.cli.process_main)."""
    if sys.argv[1:2] and sys.argv[1] in ZENOH_COMMANDS:
        process_main(_main_piped)
    sys.exit(_main_piped())


def _main_piped() -> int:
    """`main()`, with output into a closed pipe as SIGPIPE's exit code (141), not a BrokenPipeError."""
    try:
        try:
            return main()
        finally:
            sys.stdout.flush()  # here, where a closed pipe is caught (not in the interpreter's teardown)
    except BrokenPipeError:  # stdout's reader left (`ecoramp study S --dry-run | head`): not an error of ours
        stdout_to_devnull()
        return 128 + signal.SIGPIPE


if __name__ == "__main__":
    entry()
