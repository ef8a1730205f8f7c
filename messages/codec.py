"""MessagePack codec: `encode(msg) -> bytes`, `decode(data) -> Message`, `decode_as(data, cls)`.

Decoding validates types, ranges, finiteness, string lengths, list sizes and the payload size;
anything else raises `CodecError` (and only `CodecError`) naming the field and the reason. A
foreign or future schema version, or an unknown type tag, is reported as such (`version`,
`unknown_type`) before any field error, since a different version may have different fields.

Payload limits (bytes, checked on encode and decode): 8 KiB per message, except GroupAnnounce
16 KiB, PlanAnnounce 32 KiB, Tick 128 KiB (its `expect` map has one entry per sender), and the
pool batches of up to 1024 agents: SenseBatch 512 KiB, ActionBatch 192 KiB, AckBatch 160 KiB.
"""

from __future__ import annotations

import math
import re
import threading
from collections import Counter
from typing import Any, TypeVar

import msgspec

from messages.errors import CodecError
from messages.schema import (
    MESSAGE_TYPES,
    PATTERN_TEXT,
    SCHEMA_VERSION,
    TAGS,
    AccelCommand,
    AckBatch,
    ActionBatch,
    Bsm,
    GroupAnnounce,
    Message,
    PlanAnnounce,
    SenseBatch,
    Tick,
    _decoding,
    tag_of,
)

__all__ = ["CodecError", "RejectCounter", "decode", "decode_as", "encode", "payload_limit", "MAX_PAYLOAD"]

KIB = 1024  # bytes
DEFAULT_LIMIT = 8 * KIB  # bytes
PAYLOAD_LIMITS: dict[type, int] = {
    GroupAnnounce: 16 * KIB, PlanAnnounce: 32 * KIB, Tick: 128 * KIB,
    SenseBatch: 512 * KIB, ActionBatch: 192 * KIB, AckBatch: 160 * KIB,
}
MAX_PAYLOAD = max(PAYLOAD_LIMITS.values())  # bytes; anything larger is rejected before parsing

_LIMIT = {cls: PAYLOAD_LIMITS.get(cls, DEFAULT_LIMIT) for cls in MESSAGE_TYPES}
_LIMIT_BY_TAG = {tag_of(cls): n for cls, n in _LIMIT.items()}

_ENCODER = msgspec.msgpack.Encoder()
_DECODER = msgspec.msgpack.Decoder(Message)
_DECODERS = {cls: msgspec.msgpack.Decoder(cls) for cls in MESSAGE_TYPES}


class _Envelope(msgspec.Struct):
    """Just the tag and version; other keys are skipped."""

    t: Any = None
    v: Any = None


_ENVELOPE = msgspec.msgpack.Decoder(_Envelope)

M = TypeVar("M")


def payload_limit(cls: type) -> int:
    """The payload size limit (bytes) of a message class."""
    return _LIMIT[cls]


def encode(msg: Message) -> bytes:
    """Serialise a message to MessagePack (a map: `t`, `v`, then the fields in declaration order)."""
    limit = _LIMIT.get(type(msg))
    if limit is None:
        raise TypeError(f"not a message: {type(msg).__name__}")
    try:
        data = _ENCODER.encode(msg)
    except (UnicodeEncodeError, OverflowError) as exc:  # only reachable by bypassing construction checks
        raise CodecError("$", "invalid", f"cannot encode {tag_of(msg)}: {exc}") from None
    if len(data) > limit:
        raise CodecError("$", "oversize", f"encoded {tag_of(msg)} is {len(data)} bytes, limit {limit}")
    return data


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Parse and validate one message of any type (dispatch on the tag `t`)."""
    return _decode(data, _DECODER, None)  # type: ignore[no-any-return]


def decode_as(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Parse and validate one message that must be of type `cls` (else `unexpected_type`)."""
    dec = _DECODERS.get(cls)  # type: ignore[call-overload]
    if dec is None:
        raise TypeError(f"not a message type: {cls!r}")
    return _decode(data, dec, cls)  # type: ignore[no-any-return]


def _decode(data: Any, dec: msgspec.msgpack.Decoder, expected: type | None) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("$", "type", f"expected bytes, got {type(data).__name__}")
    n = len(data)
    if n > MAX_PAYLOAD:
        raise CodecError("$", "oversize", f"payload is {n} bytes, limit {MAX_PAYLOAD}")
    if n > DEFAULT_LIMIT:  # only big payloads pay for a look at the tag first
        _check_size(data, n)
    _decoding.active = True
    try:
        msg = dec.decode(data)
    except CodecError:  # a cross-field rule, raised by __post_init__ outside msgspec's wrapping
        raise
    except (msgspec.DecodeError, ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise _translate(exc, data, expected) from None
    finally:
        _decoding.active = False
        _decoding.missing_v = False
    limit = _LIMIT[type(msg)]
    if n > limit:
        raise CodecError("$", "oversize", f"{tag_of(msg)} payload is {n} bytes, limit {limit}")
    return msg


def _check_size(data: Any, n: int) -> None:
    try:
        env = _ENVELOPE.decode(data)
    except (msgspec.DecodeError, RecursionError):
        return  # malformed: the full decode reports it
    limit = _LIMIT_BY_TAG.get(env.t) if isinstance(env.t, str) else None
    if limit is not None and n > limit:
        raise CodecError("$", "oversize", f"{env.t} payload is {n} bytes, limit {limit}")


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_NAMED = re.compile(r"field `(?P<name>[^`]*)`")


def _join(prefix: str, name: str) -> str:
    prefix = prefix.lstrip(".")
    if not prefix:
        return name
    if not name or name == "$":
        return prefix
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


_UNPARSEABLE = object()


def _raw(data: Any) -> Any:
    try:
        return msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, RecursionError, ValueError):
        return _UNPARSEABLE


def _lookup(raw: Any, path: str) -> Any:
    """The raw value at a msgspec path like `.candidates[3].fuel_ml`; None when absent."""
    cur = raw
    for key, idx in re.findall(r"\.([^.\[]+)|\[(\d+)\]", path):
        try:
            cur = cur[key] if key else cur[int(idx)]
        except (KeyError, IndexError, TypeError):
            return None
    return cur


def _translate(exc: BaseException, data: Any, expected: type | None) -> CodecError:
    """Map a msgspec error to a CodecError with a field path and a reason code."""
    text = str(exc)
    if isinstance(exc, RecursionError):
        return CodecError("$", "malformed", "nesting too deep")
    if not isinstance(exc, msgspec.ValidationError):
        return CodecError("$", "malformed", f"not valid MessagePack: {text}")
    raw = _raw(data)
    if raw is _UNPARSEABLE:
        return CodecError("$", "malformed", "not a parseable MessagePack value (nested too deep?)")
    if not isinstance(raw, dict):
        got = "array" if isinstance(raw, list) else type(raw).__name__
        return CodecError("$", "type", f"expected a map with keys t, v and the fields, got {got}")
    if "t" not in raw:
        return CodecError("t", "missing_field", "missing the message type tag")
    tag = raw["t"]
    if not isinstance(tag, str) or tag not in TAGS:
        return CodecError("t", "unknown_type", f"unknown message type {tag!r}; known: {', '.join(TAGS)}")
    if "v" not in raw:
        return CodecError("v", "missing_field", "missing the schema version")
    ver = raw["v"]
    if type(ver) is not int or ver != SCHEMA_VERSION:
        return CodecError("v", "version", f"unsupported schema version {ver!r}; this build reads version {SCHEMA_VERSION}")
    if expected is not None and TAGS[tag] is not expected:
        return CodecError("t", "unexpected_type", f"expected a {tag_of(expected)!r} message, got {tag!r}")
    m = _AT.match(text)
    msg, path = (m.group("msg"), m.group("path") or "") if m else (text, "")
    cause = exc.__cause__
    if isinstance(cause, CodecError):  # raised by a nested struct's cross-field rule
        return CodecError(_join(path, cause.field), cause.reason, cause.detail)
    field = _join(path, "") or "$"
    if msg.startswith("Object missing required field"):
        named = _NAMED.search(msg)
        return CodecError(_join(path, named.group("name") if named else "?"), "missing_field", "missing required field")
    if msg.startswith("Object contains unknown field"):
        named = _NAMED.search(msg)
        return CodecError(_join(path, named.group("name") if named else "?"), "unknown_field", "unknown field")
    value = _lookup(raw, path)
    if isinstance(value, float) and not math.isfinite(value):
        return CodecError(field, "nonfinite", f"expected a finite number, got {value!r}")
    if " of length " in msg:
        return CodecError(field, "length", _lower(msg))
    if " matching regex " in msg:
        rx = msg.split(" matching regex ", 1)[1]
        what = next((text for p, text in PATTERN_TEXT.items() if repr(p) == rx), f"a str matching {rx}")
        return CodecError(field, "pattern", f"expected {what}, got {value!r}")
    if re.search(r"`\s*(>=|<=|>|<)", msg) or "out of range" in msg:
        return CodecError(field, "range", f"{_lower(msg)}, got {value!r}")
    if msg.startswith("Expected"):
        return CodecError(field, "type", _lower(msg))
    if msg.startswith("Invalid enum value") or msg.startswith("Invalid value"):
        return CodecError(field, "enum", _lower(msg))
    return CodecError(field, "invalid", _lower(msg))


def _lower(msg: str) -> str:
    msg = msg.replace("`", "")
    return msg[:1].lower() + msg[1:]


class RejectCounter:
    """Thread-safe count of rejected payloads by reason code (e.g. {"range": 3, "version": 1})."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str | CodecError) -> None:
        """Count one rejection (a reason code or the CodecError itself)."""
        key = reason.reason if isinstance(reason, CodecError) else str(reason)
        with self._lock:
            self._counts[key] += 1

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts[reason]

    def as_dict(self) -> dict[str, int]:
        """Counts by reason, sorted by reason."""
        with self._lock:
            return dict(sorted(self._counts.items()))


def stream_meta(msg: Any) -> tuple[str, int, float, float | None]:
    """(stream id, seq, sent sim time, deadline sim time or None) of an impairable message.

    Uplink BSMs are keyed by the sender's vid; downlink commands by the target vid (each vehicle
    has its own radio link), with the command's valid_until as its deadline.
    """
    if type(msg) is Bsm:
        return msg.vid, msg.seq, msg.sim_time, None
    if type(msg) is AccelCommand:
        return msg.vid, msg.seq, msg.issued_at, msg.valid_until
    raise TypeError(f"{type(msg).__name__} is not an impairable (V2X) message")
