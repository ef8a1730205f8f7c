"""The one place that touches SUMO's installation: libsumo import, tool paths, constants.

`import libsumo` prints a pyarrow version warning on stdout (libsumo bundles its own
libarrow; the check is cosmetic). `import_libsumo()` imports it once with both Python's
`sys.stdout` and file descriptor 1 redirected, so the warning never reaches the user.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import sys
from pathlib import Path
from types import ModuleType

_LIBSUMO: ModuleType | None = None
STEP_MIN_S = 0.001  # s; SUMO refuses a shorter --step-length ("the minimum step-length is 0.001")
STEP_RULE = f"a step in [{STEP_MIN_S:g}, 1] s, whole ms that divide 1 s (0.05, 0.1, 0.2, 0.5, 1, ...)"


def whole_steps(duration_s: float, step_s: float) -> bool:
    """Whether a duration is a whole number of steps (else the run would end on another time than
    the one it reports)."""
    n = duration_s / step_s
    return abs(n - round(n)) < 1e-6


def step_ok(step_s: float) -> bool:
    """Whether a step length is allowed here: SUMO counts time in whole ms, and the metrics sample
    every second, on a step."""
    if not STEP_MIN_S <= step_s <= 1.0:
        return False
    ms = round(step_s * 1000.0)
    return abs(step_s * 1000.0 - ms) < 1e-6 and 1000 % ms == 0


@contextlib.contextmanager
def _silenced_stdout():
    """Redirect Python-level and fd-level stdout to /dev/null for the block."""
    sys.stdout.flush()
    saved_fd = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved_fd, 1)
        os.close(saved_fd)
        os.close(devnull)


def import_libsumo() -> ModuleType:
    """Import libsumo once, quietly, and return the module."""
    global _LIBSUMO
    if _LIBSUMO is None:
        if "libsumo" in sys.modules:
            _LIBSUMO = sys.modules["libsumo"]
        else:
            with _silenced_stdout():
                import libsumo  # noqa: PLC0415

            _LIBSUMO = libsumo
    return _LIBSUMO


def traci_constants() -> ModuleType:
    """SUMO's TraCI constants (`libsumo.constants` does not exist; use traci's)."""
    from traci import constants  # noqa: PLC0415

    return constants


def sumo_home() -> Path:
    """SUMO_HOME of the eclipse-sumo wheel (or the environment's SUMO_HOME)."""
    try:
        import sumo  # noqa: PLC0415

        return Path(sumo.SUMO_HOME)
    except (ImportError, AttributeError):
        env = os.environ.get("SUMO_HOME")
        if env:
            return Path(env)
        raise RuntimeError("SUMO not found: install eclipse-sumo or set SUMO_HOME") from None


def tool_path(name: str) -> Path:
    """Path of a SUMO binary (netconvert, sumo, ...): the wheel's bin/ first, then PATH."""
    candidate = sumo_home() / "bin" / name
    if candidate.exists():
        return candidate
    found = shutil.which(name)
    if found:
        return Path(found)
    raise RuntimeError(f"SUMO tool {name!r} not found under {sumo_home()} or on PATH")


def sumo_version() -> str:
    """libsumo's version string, e.g. '1.28.0'."""
    return str(getattr(import_libsumo(), "__version__", "unknown"))
