"""`ecoramp view RUN_DIR`: open a run's recording in the Rerun viewer.

Every .rrd in RUN_DIR (recording.rrd from the harness, rsu.rrd from the RSU, ...) carries the
same recording id, so the viewer shows them as ONE recording. The viewer's gRPC server is
bound to 127.0.0.1 (`--bind`; Rerun's own default is every interface) and usage analytics are off for the
spawned process (see `sim_harness.recording.rerun_cli_env`). Without a display the command
prints how to open the files elsewhere and exits 0.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

from messages.errors import UserError

BIND_ADDRESS = "127.0.0.1"  # loopback only


def run_files(run_dir: Path) -> list[Path]:
    """The run's .rrd files, sorted by name (harness file first when named recording.rrd)."""
    files = [p for p in run_dir.glob("*.rrd") if p.is_file()]
    return sorted(files, key=lambda p: (p.name != "recording.rrd", p.name))


def viewer_args(files: list[Path], new_viewer: bool = True) -> list[str]:
    """Arguments for the Rerun CLI: a loopback-bound viewer on all files.

    `--new` starts our own viewer on a free port instead of handing the files to a viewer
    that may already listen on 9876 (bound who knows where).
    """
    return ["--bind", BIND_ADDRESS, *(["--new"] if new_viewer else []), *(str(f) for f in files)]


def has_display() -> bool:
    """A native window can be opened: macOS/Windows always, elsewhere X11 or Wayland."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _quoted(args: list[str]) -> str:
    return " ".join(shlex.quote(a) for a in args)


def view(run_dir: Path, print_only: bool = False) -> int:
    from sim_harness.recording import rerun_cli, rerun_cli_env

    if not run_dir.is_dir():
        raise UserError("RUN_DIR", "an existing run directory", str(run_dir))
    files = run_files(run_dir)
    if not files:
        raise UserError("RUN_DIR", "a run directory containing .rrd files (was the run recorded?)", str(run_dir))
    args = viewer_args([f.resolve() for f in files])
    if print_only or not has_display():
        names = _quoted([f.name for f in files])
        if has_display():  # --print-only
            print(f"Viewer not started (--print-only): {len(files)} recording file(s) in {run_dir}. Here:")
            # what `ecoramp view` would start: the bundled CLI (no venv on PATH needed), analytics off (rerun_cli_env)
            print(f"  env -u FORCE_RERUN_ANALYTICS CI=1 {_quoted([*rerun_cli(), *args])}")
            print("Elsewhere: copy them to a machine with a display and rerun-sdk==0.41.*, then run there:")
        else:
            print(f"No display here (DISPLAY/WAYLAND_DISPLAY unset): {len(files)} recording file(s) in {run_dir}.")
            print("Copy them to a machine with a display and rerun-sdk==0.41.*, then run there:")
        print(f"  rerun --bind {BIND_ADDRESS} {names}")
        print("(opt out of Rerun's usage analytics once with: rerun analytics disable)")
        print("Or serve a web viewer from here and tunnel it, e.g. ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876:")
        print(f"  {_quoted(['rerun', '--web-viewer', *viewer_args([f.resolve() for f in files], new_viewer=False)])}")
        return 0
    cmd = [*rerun_cli(), *args]
    try:
        return subprocess.call(cmd, env=rerun_cli_env())
    except OSError as exc:
        raise UserError("viewer", "a runnable Rerun CLI (pip install rerun-sdk)", str(exc)) from exc


def _main(args: argparse.Namespace) -> int:
    return view(Path(args.run_dir), print_only=args.print_only)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="open a run's Rerun recording (all its .rrd files as one recording)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory with recording.rrd (and rsu.rrd, ...)")
    p.add_argument(
        "--print-only", action="store_true", help="print how to open the files instead of starting the viewer"
    )
    p.set_defaults(func=_main)
