"""The user-facing error types.

Anything a user can get wrong (a config field, a CLI argument, a study file) raises
`UserError` with a one-line message that names the field and what was expected. The CLI
prints it as `ecoramp: error: <message>` and exits 2; it never prints a traceback for it.
A run that cannot go on because a process it started failed (the RSU or an agent did not come
up, a pool worker exited) raises `RunFailure`: one line that says where to look, exit 1.
"""


class UserError(ValueError):
    """A bad input, described in one line: which field, what was expected, what was given."""

    def __init__(self, field: str, expected: str, got: object = None):
        self.field = field
        self.expected = expected
        self.got = got
        msg = f"{field}: expected {expected}"
        if got is not None:
            msg += f", got {got!r}"
        super().__init__(msg)


SEED_MAX = 2**31 - 1  # the largest run seed (SUMO takes a signed 32-bit one)


def is_seed(seed: object) -> bool:
    """Whether `seed` is a run seed: an integer 0 .. SEED_MAX."""
    return isinstance(seed, int) and not isinstance(seed, bool) and 0 <= seed <= SEED_MAX


def check_seed(field: str, seed: object) -> int:
    """A run seed: an integer 0 .. SEED_MAX (UserError naming `field` otherwise)."""
    if not is_seed(seed):
        raise UserError(field, f"an integer 0 .. {SEED_MAX}", seed)
    return seed


def writable_dir(path, field: str = "--out") -> None:
    """Create directory `path` if need be and prove it writable (UserError naming `field` otherwise)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".ecoramp-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UserError(field, "a directory that can be created and written", f"{path}: {exc.strerror}") from None


def read_utf8(path, field: str, what: str) -> str:
    """The text of a configuration file; a file that is not UTF-8 is a UserError naming `field`."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(field, f"a UTF-8 text file ({what})", f"byte {exc.object[exc.start]:#04x} at offset {exc.start}") from None


class RunFailure(RuntimeError):
    """A process of the run failed; the message names it and its log."""


class CodecError(ValueError):
    """A message that is not valid on the wire: raised on decode, on encode and on construction.

    `field` is the failing field as a path (`speed`, `candidates[3].fuel_ml`, `$` for the whole
    payload); `reason` is a short stable code used to count rejections (`malformed`, `oversize`,
    `version`, `unknown_type`, `unexpected_type`, `missing_field`, `unknown_field`, `type`,
    `range`, `nonfinite`, `length`, `pattern`, `enum`, `invalid`); `detail` says why in words.
    """

    def __init__(self, field: str, reason: str, detail: str):
        self.field = field
        self.reason = reason
        self.detail = detail
        super().__init__(f"{field}: {detail} [{reason}]")
