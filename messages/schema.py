"""Message schemas: msgspec Structs that go on the wire as plain MessagePack maps.

Every message is a map with string keys. Its first two keys are the type tag `t` (e.g. "bsm")
and the schema version `v` (currently 1); the other keys are the fields below, in declaration
order. All fields are required on the wire (a sender always writes every key); unknown keys are
rejected. Floats are IEEE-754 doubles and must be finite; every float field has a physical range,
so NaN and +-inf can never be valid.

Ranges are declared once, as `msgspec.Meta` constraints: msgspec enforces them while decoding,
and `__post_init__` enforces the same constraints (compiled from the same annotations) when a
message is constructed in Python, so an invalid message can neither be built nor received. Integer
values given for float fields are stored as floats so the wire form is canonical.

Units are SI (m, s, m/s, m/s^2, deg for heading). See `messages.j2735` for the J2735 integer units.
"""

from __future__ import annotations

import math
import re
import threading
from typing import Annotated, Any, Callable, ClassVar, Literal, Union

import msgspec
from msgspec import Meta
from msgspec import inspect as mi
from msgspec.structs import force_setattr

from messages import j2735
from messages.errors import CodecError, UserError

SCHEMA_VERSION = 1

# Identifiers end up as key-expression chunks (messages.keys): no Zenoh wildcard/selector characters
# (* $ # ?), no '/', no whitespace or control characters, no leading '@' (verbatim chunk).
ID_MAX_LEN = 64  # characters
ID_PATTERN = r"\A[^\x00-\x20\x7f*$#?/@][^\x00-\x20\x7f*$#?/]*\Z"
ID_TEXT = "1..64 characters, none of * $ # ? / whitespace or control characters, not starting with @"
EDGE_MAX_LEN = 128  # characters, SUMO edge ids (internal edges start with ':')
LANE_MAX = 255  # J2735 LaneID is 0..255
COORD_LIMIT = 1.0e7  # m, |x|, |y| of map coordinates
PATH_LIMIT = 1.0e6  # m, |s| of the 1-D path coordinate
SIM_TIME_MAX = 1.0e7  # s (about 115 days of simulated time)
WALL_TIME_MAX = 1.0e10  # s since the Unix epoch (year 2286)
SEQ_MAX = 2**63 - 1  # int64, portable to C/Rust
COMMAND_ACCEL_LIMIT = 10.0  # m/s^2, |accel| of an AccelCommand
GAP_MAX = 1.0e4  # m, a sensed gap to the leader
LANE_GROUP_MAX = 64  # vehicles per lane in a merging group
ORDER_MAX = 2 * LANE_GROUP_MAX  # vehicles in a merge order
CANDIDATES_MAX = 64  # candidate scores carried by a PlanAnnounce (the best ones)
EXPECT_MAX = 1024  # entries of Tick.expect (one per sender); keeps a full Tick under its 128 KiB limit
FUEL_MAX_ML = 1.0e6  # mL
HORIZON_MAX = 3600.0  # s
DT_MAX = 60.0  # s
CMD_VALIDITY_MAX_S = 60.0  # s; the longest command validity (valid_until - issued_at) a site may use
L_MAIN_MAX = 1.0e5  # m



def check_cmd_validity(field: str, seconds: object) -> float:
    """A command validity or an agent's command timeout: seconds in (0, CMD_VALIDITY_MAX_S]
    (UserError naming `field` otherwise)."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0 < seconds <= CMD_VALIDITY_MAX_S:
        raise UserError(field, f"a number of seconds in (0, {CMD_VALIDITY_MAX_S:g}]", seconds)
    return float(seconds)


EDGE_PATTERN = r"\A[^\x00-\x1f\x7f]*\Z"
PATTERN_PATTERN = r"\A[MR]*\Z"
# What each regex means, for error messages.
PATTERN_TEXT = {ID_PATTERN: f"an id of {ID_TEXT}", EDGE_PATTERN: "no control characters", PATTERN_PATTERN: "only the letters M and R"}

Id = Annotated[str, Meta(min_length=1, max_length=ID_MAX_LEN, pattern=ID_PATTERN)]
# Tick.expect keys are only looked up, never turned into keys: a length check keeps a 300-entry Tick
# decoding ~4x faster than a per-key regex.
SenderKey = Annotated[str, Meta(min_length=1, max_length=ID_MAX_LEN)]
Seq = Annotated[int, Meta(ge=0, le=SEQ_MAX)]
OptSeq = Annotated[int, Meta(ge=-1, le=SEQ_MAX)]  # -1 = none
Step = Annotated[int, Meta(ge=0, le=SEQ_MAX)]
SimTime = Annotated[float, Meta(ge=0.0, le=SIM_TIME_MAX)]
WallTime = Annotated[float, Meta(ge=0.0, le=WALL_TIME_MAX)]
Coord = Annotated[float, Meta(ge=-COORD_LIMIT, le=COORD_LIMIT)]
PathPos = Annotated[float, Meta(ge=-PATH_LIMIT, le=PATH_LIMIT)]
Edge = Annotated[str, Meta(max_length=EDGE_MAX_LEN, pattern=EDGE_PATTERN)]
Lane = Annotated[int, Meta(ge=0, le=LANE_MAX)]
Speed = Annotated[float, Meta(ge=0.0, le=j2735.SPEED_MAX)]
Heading = Annotated[float, Meta(ge=0.0, lt=j2735.HEADING_MAX)]
Accel = Annotated[float, Meta(ge=-j2735.ACCEL_MAX, le=j2735.ACCEL_MAX)]
Length = Annotated[float, Meta(ge=0.0, le=j2735.LENGTH_MAX)]  # 0 = unavailable (J2735)
Width = Annotated[float, Meta(ge=0.0, le=j2735.WIDTH_MAX)]  # 0 = unavailable (J2735)
Origin = Literal["main", "ramp"]
Phase = Literal["sense", "decide", "act"]  # the lockstep phases of a step


# Set by messages.codec around msgspec decoding: msgspec has then enforced every field constraint
# in C already, so only the cross-field rules (`_check`) run in Python.
class _DecodingState(threading.local):
    # Class defaults: a thread that never decoded reads False without a failed attribute lookup
    # (getattr(local, name, default) on a missing name costs ~0.4 us, three times per message).
    active = False
    missing_v = False


_decoding = _DecodingState()


class _Validated(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base: enforces the field constraints on construction, and the cross-field rules `_check` always."""

    _validate: ClassVar[Callable[[Any], None]]  # compiled per class below (`_compile`)

    def __post_init__(self) -> None:
        if not _decoding.active:
            type(self)._validate(self)
        self._check()

    def _check(self) -> None:
        """Cross-field rules; override. Raise `CodecError`."""


def _default_version() -> int:
    # Called by msgspec when `v` is absent: fine when constructing, an error on the wire.
    if _decoding.active:
        _decoding.missing_v = True
    return SCHEMA_VERSION


class _Message(_Validated, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="t"):
    """Base of every top-level message: tag `t`, schema version `v` (required on the wire)."""

    v: Literal[1] = msgspec.field(default_factory=_default_version)

    def __post_init__(self) -> None:
        if _decoding.missing_v:
            _decoding.missing_v = False
            raise CodecError("v", "missing_field", "missing the schema version")
        super().__post_init__()


class Bsm(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="bsm"):
    """Basic Safety Message, modelled on SAE J2735 BSM Part I (BSMcoreData); vehicle -> RSU, 10 Hz.

    msg_cnt: MsgCount 0..127, +1 per BSM, wrapping (`j2735.next_msg_cnt`).
    temp_id: TemporaryID, 4 octets as an unsigned int 0..2^32-1 (`j2735.temp_id`).
    sec_mark: DSecond, ms within the minute of sim_time, 0..59999, or 65535 = unavailable.
    vid: the simulator's vehicle id (key-expression safe, <= 64 chars).
    x, y: SUMO map coordinates (m), |x|,|y| <= 1e7 (stand-in for J2735 lat/long).
    s: 1-D path coordinate used by the control (m): 0 at the merge point, negative upstream.
    edge, lane: SUMO edge id (<= 128 chars) and lane index 0..255.
    origin: "main" or "ramp", the approach the vehicle came from.
    speed: m/s, 0..163.8 (J2735 Speed, 0.02 m/s units).
    heading: deg, [0, 360) clockwise from north (J2735 Heading, 0.0125 deg units).
    accel: longitudinal acceleration, m/s^2, -20..20 (J2735 Acceleration, 0.01 m/s^2 units).
    length, width: m, 0..40.95 and 0..10.23 (J2735 VehicleSize, cm; 0 = unavailable).
    sim_time: sender's simulation time (s); wall_time: sender's clock at send (s since epoch).
    seq: per-sender sequence number, +1 per BSM, >= 0 (drives the seeded impairment draws).
    """

    msg_cnt: Annotated[int, Meta(ge=0, le=j2735.MSG_CNT_MOD - 1)]
    temp_id: Annotated[int, Meta(ge=0, le=j2735.TEMP_ID_MAX)]
    sec_mark: Annotated[int, Meta(ge=0, le=j2735.SEC_MARK_UNAVAILABLE)]
    vid: Id
    x: Coord
    y: Coord
    s: PathPos
    edge: Edge
    lane: Lane
    origin: Origin
    speed: Speed
    heading: Heading
    accel: Accel
    length: Length
    width: Width
    sim_time: SimTime
    wall_time: WallTime
    seq: Seq

    def _check(self) -> None:
        if j2735.SEC_MARK_MAX < self.sec_mark < j2735.SEC_MARK_UNAVAILABLE:
            raise CodecError("sec_mark", "range", f"expected 0..59999 or 65535 (unavailable), got {self.sec_mark}")


class AccelCommand(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="cmd"):
    """Acceleration command, RSU -> one vehicle.

    vid: target vehicle; accel: m/s^2 in [-10, 10]; issued_at, valid_until: sim s,
    valid_until >= issued_at (a vehicle ignores the command after valid_until and falls back);
    plan_id: the group/plan this command belongs to (>= 0); seq: +1 per command sent to this
    vehicle (the downlink impairment draws are keyed by (vid, seq));
    mode: "track" (LQ tracking), "hold" (inflow regulation hold-back) or "release" (drive
    autonomously from now on).
    """

    vid: Id
    accel: Annotated[float, Meta(ge=-COMMAND_ACCEL_LIMIT, le=COMMAND_ACCEL_LIMIT)]
    issued_at: SimTime
    valid_until: SimTime
    plan_id: Seq
    seq: Seq
    mode: Literal["track", "hold", "release"]

    def _check(self) -> None:
        if self.valid_until < self.issued_at:
            raise CodecError(
                "valid_until", "range", f"expected >= issued_at ({self.issued_at}), got {self.valid_until}"
            )


class Tick(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="tick"):
    """Lockstep clock, one publish per phase of a step on that phase's key: harness -> RSU on
    `clock/tick/decide`; the RSU answers with Tick(act, its command seqs) on `clock/tick/act`, to the
    agents and the harness (the harness sends it only while the RSU is down or silent).

    expect: sender id (1..64 chars) -> the seq the receiver must have physically received from that
    sender before it acts in this phase (lets lockstep wait for in-flight messages). <= 1024 entries.
    """

    step: Step
    sim_time: SimTime
    phase: Phase
    expect: Annotated[dict[SenderKey, Seq], Meta(max_length=EXPECT_MAX)]


class Sense(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="sense"):
    """Onboard sensing of one vehicle, harness -> its agent (not impaired: it is the car's own sensors).

    Fields as in `Bsm`; leader_gap: bumper-to-bumper gap to the leader (m), -1 = no leader in
    range; leader_speed: m/s (0 when there is no leader); expect_cmd_seq: the command seq the agent
    must have received before acting, -1 = none.
    """

    step: Step
    sim_time: SimTime
    vid: Id
    x: Coord
    y: Coord
    s: PathPos
    edge: Edge
    lane: Lane
    origin: Origin
    speed: Speed
    accel: Accel
    heading: Heading
    length: Length
    width: Width
    leader_gap: Annotated[float, Meta(ge=-1.0, le=GAP_MAX)]
    leader_speed: Speed
    expect_cmd_seq: OptSeq

    def _check(self) -> None:
        if -1.0 < self.leader_gap < 0.0:
            raise CodecError("leader_gap", "range", f"expected -1 (no leader) or >= 0 m, got {self.leader_gap}")


class Ack(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="ack"):
    """Phase done, any process -> harness: sender finished `phase` of `step`.

    seq: the sender's last published seq (-1 = none yet); n: messages it published in this phase.
    """

    step: Step
    phase: Phase
    sender: Id
    seq: OptSeq
    n: Annotated[int, Meta(ge=0, le=SEQ_MAX)]


class Action(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="action"):
    """What an agent applies this step, agent -> harness.

    accel: m/s^2 (J2735 range, -20..20); mode: "commanded" (following a valid command),
    "fallback" (command missing or stale: safe car-following) or "autonomous" (released or outside
    the control zone); cmd_seq: seq of the command followed (-1 = none, required >= 0 when
    commanded); cmd_age_s: sim time since that command was issued (-1 = no command).
    """

    step: Step
    vid: Id
    accel: Accel
    mode: Literal["commanded", "fallback", "autonomous"]
    cmd_seq: OptSeq
    cmd_age_s: Annotated[float, Meta(ge=-1.0, le=SIM_TIME_MAX)]

    def _check(self) -> None:
        if -1.0 < self.cmd_age_s < 0.0:
            raise CodecError("cmd_age_s", "range", f"expected -1 (no command) or >= 0 s, got {self.cmd_age_s}")
        if self.mode == "commanded" and self.cmd_seq < 0:
            raise CodecError("cmd_seq", "invalid", "expected the followed command's seq (>= 0) when mode is 'commanded'")


BATCH_MAX = 1024  # agents in one pool worker's batch


class _Batch(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of the pool batches (pooled placement): one message per worker and step
    instead of one per agent. Only the simulator's plumbing is batched; each agent still publishes
    its own BSMs and receives its own commands on its own keys. The items (field `_items`) are
    unique by `_item_id` and all of the batch's step."""

    _items: ClassVar[str]
    _item_id: ClassVar[str] = "vid"

    def _check(self) -> None:
        items = getattr(self, self._items)
        _unique(self._items, [getattr(x, self._item_id) for x in items])
        for i, x in enumerate(items):
            if x.step != self.step:  # type: ignore[attr-defined]
                raise CodecError(f"{self._items}[{i}].step", "invalid",
                                 f"expected {self.step} (the batch's step), got {x.step}")  # type: ignore[attr-defined]


class SenseBatch(_Batch, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="senses"):
    """Pooled placement: the Sense of every agent one pool worker hosts, harness -> that worker.
    worker: the pool worker's id; senses: <= 1024, vids unique, every one of this step."""

    _items = "senses"
    step: Step
    sim_time: SimTime
    worker: Id
    senses: Annotated[list[Sense], Meta(max_length=BATCH_MAX)]


class AckBatch(_Batch, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="acks"):
    """Lockstep, pooled placement: the sense-phase `Ack` of every agent of one worker's batch,
    pool worker -> harness.
    acks: <= 1024, senders unique, every one of this step and phase."""

    _items, _item_id = "acks", "sender"
    step: Step
    phase: Phase
    worker: Id
    acks: Annotated[list[Ack], Meta(max_length=BATCH_MAX)]

    def _check(self) -> None:
        super()._check()
        for i, a in enumerate(self.acks):
            if a.phase != self.phase:
                raise CodecError(f"acks[{i}].phase", "invalid", f"expected {self.phase!r} (the batch's phase), got {a.phase!r}")


class ActionBatch(_Batch, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="actions"):
    """Pooled placement: the `Action` of every agent of one worker's batch, pool worker ->
    harness.
    actions: <= 1024, vids unique, every one of this step."""

    _items = "actions"
    step: Step
    worker: Id
    actions: Annotated[list[Action], Meta(max_length=BATCH_MAX)]


class GroupAnnounce(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="group"):
    """A merging group formed by the RSU, RSU -> all.

    mainline, ramp: vehicle ids per lane in lane order (front first), <= 64 each, disjoint;
    leader: the ramp leader's id; l_main: mainline control-zone length (m).
    """

    group_id: Seq
    sim_time: SimTime
    leader: Id
    mainline: Annotated[list[Id], Meta(max_length=LANE_GROUP_MAX)]
    ramp: Annotated[list[Id], Meta(max_length=LANE_GROUP_MAX)]
    l_main: Annotated[float, Meta(ge=0.0, le=L_MAIN_MAX)]

    def _check(self) -> None:
        _unique("mainline", self.mainline)
        _unique("ramp", self.ramp)
        both = set(self.mainline) & set(self.ramp)
        if both:
            raise CodecError("ramp", "invalid", f"a vehicle is in both lanes: {sorted(both)[0]!r}")


class CandidateScore(_Validated, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One scored merge order. Order is kept inside each lane, so an interleaving pattern of
    'M' (next mainline vehicle) and 'R' (next ramp vehicle) with the group's lane lists fixes it.

    fuel_ml: group fuel over the horizon (mL, eq. 8 integrated); feasible: the order may be chosen
    (false: barred by the main-tail rule, or its predicted plan broke Gap_min when `order_checks`
    tried it; orders not tried count as feasible).
    """

    pattern: Annotated[str, Meta(max_length=ORDER_MAX, pattern=PATTERN_PATTERN)]
    fuel_ml: Annotated[float, Meta(ge=0.0, le=FUEL_MAX_ML)]
    feasible: bool


class PlanAnnounce(_Message, frozen=True, kw_only=True, forbid_unknown_fields=True, tag="plan"):
    """The merge order chosen for a group, RSU -> all.

    order: vehicle ids in merge order (<= 128, unique); fuel_ml: its score (mL);
    n_candidates: how many orders were scored (>= len(candidates)); candidates: the best ones
    (<= 64), each pattern as long as `order`; horizon_s, dt: the LQ tracker's horizon and step (s).
    """

    group_id: Seq
    sim_time: SimTime
    order: Annotated[list[Id], Meta(max_length=ORDER_MAX)]
    fuel_ml: Annotated[float, Meta(ge=0.0, le=FUEL_MAX_ML)]
    n_candidates: Annotated[int, Meta(ge=0, le=SEQ_MAX)]
    candidates: Annotated[list[CandidateScore], Meta(max_length=CANDIDATES_MAX)]
    horizon_s: Annotated[float, Meta(gt=0.0, le=HORIZON_MAX)]
    dt: Annotated[float, Meta(gt=0.0, le=DT_MAX)]

    def _check(self) -> None:
        _unique("order", self.order)
        if len(self.candidates) > self.n_candidates:
            raise CodecError(
                "n_candidates", "range", f"expected >= len(candidates) ({len(self.candidates)}), got {self.n_candidates}"
            )
        for i, c in enumerate(self.candidates):
            if len(c.pattern) != len(self.order):
                raise CodecError(
                    f"candidates[{i}].pattern", "length", f"expected {len(self.order)} letters (len(order)), got {len(c.pattern)}"
                )


def _unique(name: str, ids: list[str]) -> None:
    if len(set(ids)) != len(ids):
        seen: set[str] = set()
        dup = next(i for i in ids if i in seen or seen.add(i))  # type: ignore[func-returns-value]
        raise CodecError(name, "invalid", f"duplicate vehicle id {dup!r}")


MESSAGE_TYPES: tuple[type[_Message], ...] = (
    Bsm, AccelCommand, Tick, Sense, Ack, Action, SenseBatch, AckBatch, ActionBatch, GroupAnnounce, PlanAnnounce
)
Message = Union[Bsm, AccelCommand, Tick, Sense, Ack, Action, SenseBatch, AckBatch, ActionBatch, GroupAnnounce, PlanAnnounce]
TAGS: dict[str, type[_Message]] = {cls.__struct_config__.tag: cls for cls in MESSAGE_TYPES}  # type: ignore[misc]


def tag_of(cls_or_msg: type | object) -> str:
    """The wire type tag (`t`) of a message class or instance."""
    cls = cls_or_msg if isinstance(cls_or_msg, type) else type(cls_or_msg)
    return cls.__struct_config__.tag  # type: ignore[attr-defined,no-any-return]


# ---- construction-time validation, compiled from the msgspec annotations -------------------------

Check = Callable[[str, Any], Any]  # (field path, value) -> value to store (floats canonicalised)


def _bounds(t: Any, value: float, path: str) -> None:
    if t.ge is not None and not value >= t.ge:
        raise CodecError(path, "range", f"expected >= {t.ge}, got {value!r}")
    if t.gt is not None and not value > t.gt:
        raise CodecError(path, "range", f"expected > {t.gt}, got {value!r}")
    if t.le is not None and not value <= t.le:
        raise CodecError(path, "range", f"expected <= {t.le}, got {value!r}")
    if t.lt is not None and not value < t.lt:
        raise CodecError(path, "range", f"expected < {t.lt}, got {value!r}")


def _length(t: Any, n: int, path: str, what: str) -> None:
    if t.min_length is not None and n < t.min_length:
        raise CodecError(path, "length", f"expected a {what} of length >= {t.min_length}, got {n}")
    if t.max_length is not None and n > t.max_length:
        raise CodecError(path, "length", f"expected a {what} of length <= {t.max_length}, got {n}")


def _checker(t: Any) -> Check:
    if isinstance(t, mi.IntType):

        def check_int(path: str, v: Any) -> Any:
            if type(v) is not int:
                raise CodecError(path, "type", f"expected int, got {type(v).__name__}")
            _bounds(t, v, path)
            return v

        return check_int
    if isinstance(t, mi.FloatType):

        def check_float(path: str, v: Any) -> Any:
            if type(v) is not float:
                if type(v) is not int:
                    raise CodecError(path, "type", f"expected float, got {type(v).__name__}")
                v = float(v)
            if not math.isfinite(v):
                raise CodecError(path, "nonfinite", f"expected a finite number, got {v!r}")
            _bounds(t, v, path)
            return v

        return check_float
    if isinstance(t, mi.StrType):
        rx = re.compile(t.pattern) if t.pattern else None

        def check_str(path: str, v: Any) -> Any:
            if type(v) is not str:
                raise CodecError(path, "type", f"expected str, got {type(v).__name__}")
            if not v.isascii():  # decoded strings are valid UTF-8; constructed ones may hold surrogates
                try:
                    v.encode("utf-8")
                except UnicodeEncodeError:
                    raise CodecError(path, "pattern", f"expected valid Unicode (no lone surrogates), got {v!r}") from None
            _length(t, len(v), path, "str")
            if rx is not None and rx.search(v) is None:
                raise CodecError(path, "pattern", f"expected {PATTERN_TEXT[t.pattern]}, got {v!r}")
            return v

        return check_str
    if isinstance(t, mi.BoolType):

        def check_bool(path: str, v: Any) -> Any:
            if type(v) is not bool:
                raise CodecError(path, "type", f"expected bool, got {type(v).__name__}")
            return v

        return check_bool
    if isinstance(t, mi.LiteralType):
        allowed = t.values

        def check_literal(path: str, v: Any) -> Any:
            if not any(type(v) is type(a) and v == a for a in allowed):
                raise CodecError(path, "enum", f"expected one of {list(allowed)}, got {v!r}")
            return v

        return check_literal
    if isinstance(t, mi.ListType):
        item = _checker(t.item_type)

        def check_list(path: str, v: Any) -> Any:
            if type(v) is not list:
                raise CodecError(path, "type", f"expected list, got {type(v).__name__}")
            _length(t, len(v), path, "list")
            for i, x in enumerate(v):
                item(f"{path}[{i}]", x)
            return v

        return check_list
    if isinstance(t, mi.DictType):
        key, val = _checker(t.key_type), _checker(t.value_type)

        def check_dict(path: str, v: Any) -> Any:
            if type(v) is not dict:
                raise CodecError(path, "type", f"expected dict, got {type(v).__name__}")
            _length(t, len(v), path, "map")
            for k, x in v.items():
                key(f"{path}.<key>", k)
                val(f"{path}[{k!r}]", x)
            return v

        return check_dict
    if isinstance(t, mi.StructType):
        cls = t.cls

        def check_struct(path: str, v: Any) -> Any:
            if type(v) is not cls:
                raise CodecError(path, "type", f"expected {cls.__name__}, got {type(v).__name__}")
            return v  # validated by its own __post_init__

        return check_struct
    raise TypeError(f"no validator for {t!r}")  # a schema bug, found at import


def _fast_test(t: Any, env: dict[str, Any], name: str) -> str | None:
    """A Python expression over `v` that is true only for a value the full checker would accept
    unchanged (a value it rejects or canonicalises fails it), or None when there is no cheap one."""
    def bounds() -> list[str]:
        out = []
        for attr, op in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            if getattr(t, attr) is not None:
                env[f"{attr}_{name}"] = getattr(t, attr)
                out.append(f"v {op} {attr}_{name}")
        return out

    def length() -> list[str]:
        out = []
        if t.min_length is not None:
            out.append(f"len(v) >= {int(t.min_length)}")
        if t.max_length is not None:
            out.append(f"len(v) <= {int(t.max_length)}")
        return out

    if isinstance(t, mi.IntType):
        return " and ".join(["type(v) is int", *bounds()])
    if isinstance(t, mi.FloatType):
        b = bounds()
        finite = [] if (t.ge is not None or t.gt is not None) and (t.le is not None or t.lt is not None) else ["isfinite(v)"]
        return " and ".join(["type(v) is float", *finite, *b])  # NaN fails every comparison
    if isinstance(t, mi.StrType):
        parts = ["type(v) is str", "v.isascii()", *length()]
        if t.pattern:
            env[f"rx_{name}"] = re.compile(t.pattern).search
            parts.append(f"rx_{name}(v) is not None")
        return " and ".join(parts)
    if isinstance(t, mi.BoolType):
        return "type(v) is bool"
    if isinstance(t, mi.LiteralType) and len({type(a) for a in t.values}) == 1:
        env[f"type_{name}"], env[f"allowed_{name}"] = type(t.values[0]), frozenset(t.values)
        return f"type(v) is type_{name} and v in allowed_{name}"
    return None


def _compile(cls: type) -> Callable[[Any], None]:
    """One generated function per message class: each field's cheap test inline, and the full
    checker (which raises the precise error, or canonicalises an int given for a float) only when
    that test fails or the field has none. Same result as running every checker, about twice as fast."""
    env: dict[str, Any] = {"isfinite": math.isfinite}
    lines = ["def validate(obj):"]
    for f in mi.type_info(cls).fields:  # type: ignore[union-attr]
        check = _checker(f.type)
        name = f.name

        def slow(obj: Any, name: str = name, check: Check = check) -> None:
            v = getattr(obj, name)
            out = check(name, v)
            if out is not v:
                force_setattr(obj, name, out)

        env[f"slow_{name}"] = slow
        test = _fast_test(f.type, env, name)
        if test is None:
            lines.append(f"    slow_{name}(obj)")
        else:
            lines += [f"    v = obj.{name}", f"    if not ({test}):", f"        slow_{name}(obj)"]
    lines.append("    return None")
    exec("\n".join(lines), env)  # noqa: S102 - source built above from the schema only
    cls._validate = env["validate"]  # type: ignore[attr-defined]
    return env["validate"]  # type: ignore[no-any-return]


for _cls in (*MESSAGE_TYPES, CandidateScore):
    _compile(_cls)
