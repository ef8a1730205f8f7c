"""Codec properties (hypothesis). Oracles: the reference `msgpack` library and the ranges as
documented (written out here, not read from the schema)."""

from __future__ import annotations

import math
import threading

import msgpack
import msgspec
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from messages import codec
from messages.codec import CodecError, RejectCounter, decode, decode_as, encode
from messages.schema import (
    Ack,
    AckBatch,
    AccelCommand,
    Action,
    ActionBatch,
    Bsm,
    CandidateScore,
    GroupAnnounce,
    PlanAnnounce,
    Sense,
    SenseBatch,
    Tick,
)

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---- strategies written from the documented ranges ---------------------------------------------

ID_CHARS = st.sampled_from(list("abcdefghijklmnopqrstuvwxyzABCXYZ0123456789_.-:@é"))
ids = st.builds(lambda a, b: a + b, st.sampled_from(list("abcmrv0_:é")), st.text(ID_CHARS, max_size=63))


def fl(lo: float, hi: float, *, exclude_max: bool = False) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, exclude_max=exclude_max)


seq = st.integers(0, 2**63 - 1)
opt_seq = st.integers(-1, 2**63 - 1)
sim_time = fl(0.0, 1e7)
coord = fl(-1e7, 1e7)
path = fl(-1e6, 1e6)
edge = st.text(st.characters(blacklist_categories=("Cc", "Cs")), max_size=128)
speed = fl(0.0, 163.8)
heading = fl(0.0, 360.0, exclude_max=True)
accel = fl(-20.0, 20.0)
origin = st.sampled_from(["main", "ramp"])
sec_mark = st.one_of(st.integers(0, 59999), st.just(65535))

FIELDS = {  # type -> field -> strategy, in wire order
    Bsm: dict(msg_cnt=st.integers(0, 127), temp_id=st.integers(0, 2**32 - 1), sec_mark=sec_mark, vid=ids,
              x=coord, y=coord, s=path, edge=edge, lane=st.integers(0, 255), origin=origin, speed=speed,
              heading=heading, accel=accel, length=fl(0.0, 40.95), width=fl(0.0, 10.23), sim_time=sim_time,
              wall_time=fl(0.0, 1e10), seq=seq),
    Tick: dict(step=seq, sim_time=sim_time, phase=st.sampled_from(["sense", "decide", "act"]),
               expect=st.dictionaries(ids, seq, max_size=20)),
    Ack: dict(step=seq, phase=st.sampled_from(["sense", "decide", "act"]), sender=ids, seq=opt_seq,
              n=st.integers(0, 2**63 - 1)),
}
TAG = {Bsm: "bsm", AccelCommand: "cmd", Tick: "tick", Sense: "sense", Ack: "ack", Action: "action",
       GroupAnnounce: "group", PlanAnnounce: "plan"}


@st.composite
def cmd_fields(draw):  # valid_until >= issued_at
    t0 = draw(sim_time)
    return dict(vid=draw(ids), accel=draw(fl(-10.0, 10.0)), issued_at=t0, valid_until=draw(fl(t0, 1e7)),
                plan_id=draw(seq), seq=draw(seq), mode=draw(st.sampled_from(["track", "hold", "release"])))


@st.composite
def sense_fields(draw):
    gap = draw(st.one_of(st.just(-1.0), fl(0.0, 1e4)))
    return dict(step=draw(seq), sim_time=draw(sim_time), vid=draw(ids), x=draw(coord), y=draw(coord), s=draw(path),
                edge=draw(edge), lane=draw(st.integers(0, 255)), origin=draw(origin), speed=draw(speed),
                accel=draw(accel), heading=draw(heading), length=draw(fl(0.0, 40.95)), width=draw(fl(0.0, 10.23)),
                leader_gap=gap, leader_speed=draw(speed), expect_cmd_seq=draw(opt_seq))


@st.composite
def action_fields(draw):
    mode = draw(st.sampled_from(["commanded", "fallback", "autonomous"]))
    cmd_seq = draw(seq if mode == "commanded" else opt_seq)
    age = draw(st.one_of(st.just(-1.0), fl(0.0, 1e7)))
    return dict(step=draw(seq), vid=draw(ids), accel=draw(accel), mode=mode, cmd_seq=cmd_seq, cmd_age_s=age)


@st.composite
def group_fields(draw):
    vids = draw(st.lists(ids, unique=True, max_size=40))
    k = draw(st.integers(0, len(vids)))
    return dict(group_id=draw(seq), sim_time=draw(sim_time), leader=draw(ids), mainline=vids[:k], ramp=vids[k:],
                l_main=draw(fl(0.0, 1e5)))


@st.composite
def plan_fields(draw):
    order = draw(st.lists(ids, unique=True, max_size=30))
    pats = st.text(st.sampled_from("MR"), min_size=len(order), max_size=len(order))
    cands = draw(st.lists(st.builds(lambda p, f, ok: dict(pattern=p, fuel_ml=f, feasible=ok),
                                    pats, fl(0.0, 1e6), st.booleans()), max_size=10))
    return dict(group_id=draw(seq), sim_time=draw(sim_time), order=order, fuel_ml=draw(fl(0.0, 1e6)),
                n_candidates=draw(st.integers(len(cands), 2**40)), candidates=cands,
                horizon_s=draw(st.floats(1e-3, 3600.0)), dt=draw(st.floats(1e-3, 60.0)))


def _build(cls, fields):
    if cls is PlanAnnounce:
        fields = {**fields, "candidates": [CandidateScore(**c) for c in fields["candidates"]]}
    return cls(**fields)


FIELD_STRATEGIES = {
    **{cls: st.fixed_dictionaries(f) for cls, f in FIELDS.items()},
    AccelCommand: cmd_fields(), Sense: sense_fields(), Action: action_fields(),
    GroupAnnounce: group_fields(), PlanAnnounce: plan_fields(),
}
messages = st.one_of(*[st.tuples(st.just(cls), s) for cls, s in FIELD_STRATEGIES.items()])


# documented wire order of the fields (after t and v)
ORDER = {
    Bsm: "msg_cnt temp_id sec_mark vid x y s edge lane origin speed heading accel length width sim_time wall_time seq",
    AccelCommand: "vid accel issued_at valid_until plan_id seq mode",
    Tick: "step sim_time phase expect",
    Sense: "step sim_time vid x y s edge lane origin speed accel heading length width leader_gap leader_speed expect_cmd_seq",
    Ack: "step phase sender seq n",
    Action: "step vid accel mode cmd_seq cmd_age_s",
    GroupAnnounce: "group_id sim_time leader mainline ramp l_main",
    PlanAnnounce: "group_id sim_time order fuel_ml n_candidates candidates horizon_s dt",
}
ORDER = {cls: o.split() for cls, o in ORDER.items()}


def _wire_dict(cls, fields):
    """What the reference msgpack library must read back: t, v, then the fields in wire order."""
    return {"t": TAG[cls], "v": 1, **{k: fields[k] for k in ORDER[cls] if k in fields}, **fields}


# ---- round trip -----------------------------------------------------------------------------------


@FAST
@given(messages)
def test_round_trip_and_reference_msgpack_agree(item):
    cls, fields = item
    msg = _build(cls, fields)
    data = encode(msg)
    assert decode(data) == msg
    assert decode_as(data, cls) == msg
    ref = msgpack.unpackb(data, raw=False, strict_map_key=True)
    assert ref == _wire_dict(cls, fields)
    assert list(ref) == ["t", "v", *ORDER[cls]]
    # and a payload packed by the reference library decodes to the same message
    assert decode(msgpack.packb(_wire_dict(cls, fields))) == msg


def test_int_for_float_fields_is_stored_as_float_on_the_wire():
    cmd = AccelCommand(vid="a", accel=1, issued_at=2, valid_until=3, plan_id=0, seq=0, mode="track")
    assert type(cmd.accel) is float
    assert msgpack.unpackb(encode(cmd))["issued_at"] == 2.0
    assert isinstance(msgpack.unpackb(encode(cmd))["issued_at"], float)


# ---- rejection: only CodecError, naming the field ---------------------------------------------------


def _expect_codec_error(data: bytes) -> CodecError:
    with pytest.raises(CodecError) as info:
        decode(data)
    return info.value


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_raise_only_codec_error(data):
    try:
        decode(data)
    except CodecError as exc:
        assert exc.reason and exc.field and str(exc)


@FAST
@given(messages, st.data())
def test_mutated_bytes_decode_valid_or_raise_codec_error(item, data):
    raw = bytearray(encode(_build(*item)))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    try:
        msg = decode(bytes(raw))
    except CodecError:
        return
    assert decode(encode(msg)) == msg  # whatever decodes is a valid message


@settings(max_examples=60, deadline=None)
@given(messages)
def test_every_truncation_is_malformed(item):
    data = encode(_build(*item))
    for cut in range(len(data)):
        err = _expect_codec_error(data[:cut])
        assert err.reason == "malformed", (cut, err)


FLOAT_FIELDS = [f for f, s in FIELDS[Bsm].items() if f not in ("msg_cnt", "temp_id", "sec_mark", "vid", "edge", "lane", "origin", "seq")]
INT_FIELDS = ["msg_cnt", "temp_id", "sec_mark", "lane", "seq"]
STR_FIELDS = ["vid", "edge", "origin"]


@FAST
@given(FIELD_STRATEGIES[Bsm], st.sampled_from(FLOAT_FIELDS), st.sampled_from([math.nan, math.inf, -math.inf]))
def test_nonfinite_is_rejected_on_decode_and_construction(fields, name, bad):
    err = _expect_codec_error(msgpack.packb(_wire_dict(Bsm, {**fields, name: bad})))
    assert (err.field, err.reason) == (name, "nonfinite")
    with pytest.raises(CodecError) as info:
        Bsm(**{**fields, name: bad})
    assert (info.value.field, info.value.reason) == (name, "nonfinite")


WRONG = {"float": ["1.5", None, [1.0], {"a": 1}, True, b"\x00"], "int": [1.5, "1", None, True, b"\x01"],
         "str": [1, None, 2.5, ["a"], b"abc"]}


@FAST
@given(FIELD_STRATEGIES[Bsm], st.data())
def test_wrong_types_are_rejected_with_the_field(fields, data):
    kind = data.draw(st.sampled_from(["float", "int", "str"]))
    name = data.draw(st.sampled_from({"float": FLOAT_FIELDS, "int": INT_FIELDS, "str": STR_FIELDS}[kind]))
    bad = data.draw(st.sampled_from(WRONG[kind]))
    err = _expect_codec_error(msgpack.packb(_wire_dict(Bsm, {**fields, name: bad}), use_bin_type=True))
    assert err.field == name
    assert err.reason == "type"
    with pytest.raises(CodecError) as info:
        Bsm(**{**fields, name: bad})
    assert info.value.field == name


# documented range of each numeric BSM field (inclusive unless noted)
BSM_RANGES = {"msg_cnt": (0, 127), "temp_id": (0, 2**32 - 1), "lane": (0, 255), "seq": (0, 2**63 - 1),
              "x": (-1e7, 1e7), "y": (-1e7, 1e7), "s": (-1e6, 1e6), "speed": (0.0, 163.8), "heading": (0.0, 360.0),
              "accel": (-20.0, 20.0), "length": (0.0, 40.95), "width": (0.0, 10.23), "sim_time": (0.0, 1e7),
              "wall_time": (0.0, 1e10)}


@FAST
@given(FIELD_STRATEGIES[Bsm], st.sampled_from(sorted(BSM_RANGES)), st.booleans(), st.floats(1e-9, 1e3))
def test_out_of_range_is_rejected_on_decode_and_construction(fields, name, above, frac):
    lo, hi = BSM_RANGES[name]
    if isinstance(lo, int):
        bad = hi + 1 + int(frac) if above else lo - 1 - int(frac)
    elif name == "heading" and above:
        bad = 360.0 + frac * 0.999  # heading excludes 360
    else:
        bad = hi + max(frac, abs(hi) * 1e-9) if above else lo - max(frac, abs(lo) * 1e-9)
    assume(not (name == "seq" and bad > 2**64 - 1))
    err = _expect_codec_error(msgpack.packb(_wire_dict(Bsm, {**fields, name: bad})))
    assert (err.field, err.reason) == (name, "range")
    with pytest.raises(CodecError) as info:
        Bsm(**{**fields, name: bad})
    assert (info.value.field, info.value.reason) == (name, "range")


def test_heading_360_is_out_of_range_but_just_below_is_fine(bsm_fields):
    assert decode(msgpack.packb(_wire_dict(Bsm, {**bsm_fields, "heading": math.nextafter(360.0, 0)}))).heading < 360
    assert _expect_codec_error(msgpack.packb(_wire_dict(Bsm, {**bsm_fields, "heading": 360.0}))).reason == "range"


@pytest.fixture
def bsm_fields():
    return dict(msg_cnt=1, temp_id=7, sec_mark=100, vid="veh.1", x=1.0, y=2.0, s=-10.0, edge="E0", lane=0,
                origin="main", speed=30.0, heading=90.0, accel=0.5, length=4.5, width=1.8, sim_time=1.0,
                wall_time=1.7e9, seq=3)


@pytest.mark.parametrize(
    "patch, field, reason",
    [
        ({"sec_mark": 60000}, "sec_mark", "range"),
        ({"sec_mark": 65534}, "sec_mark", "range"),
        ({"vid": ""}, "vid", "length"),
        ({"vid": "x" * 65}, "vid", "length"),
        ({"vid": "a/b"}, "vid", "pattern"),
        ({"vid": "a b"}, "vid", "pattern"),
        ({"vid": "@admin"}, "vid", "pattern"),
        ({"vid": "a$"}, "vid", "pattern"),
        ({"edge": "e" * 129}, "edge", "length"),
        ({"edge": "e\n"}, "edge", "pattern"),
        ({"origin": "side"}, "origin", "enum"),
        ({"v": 2}, "v", "version"),
        ({"v": "1"}, "v", "version"),
        ({"t": "spat"}, "t", "unknown_type"),
        ({"t": 3}, "t", "unknown_type"),
        ({"extra": 1}, "extra", "unknown_field"),
    ],
)
def test_bsm_field_errors(bsm_fields, patch, field, reason):
    err = _expect_codec_error(msgpack.packb({**_wire_dict(Bsm, bsm_fields), **patch}))
    assert (err.field, err.reason) == (field, reason)
    assert str(err).startswith(f"{field}: ")


@pytest.mark.parametrize("missing", ["t", "v", "seq", "vid", "speed"])
def test_missing_fields_are_named(bsm_fields, missing):
    d = {k: v for k, v in _wire_dict(Bsm, bsm_fields).items() if k != missing}
    err = _expect_codec_error(msgpack.packb(d))
    assert (err.field, err.reason) == (missing, "missing_field")


def test_lone_surrogates_are_rejected_at_construction(bsm_fields):
    for field, bad in (("edge", "e\ud800"), ("vid", "v\udfff")):
        with pytest.raises(CodecError) as info:
            Bsm(**{**bsm_fields, field: bad})
        assert info.value.field == field
    with pytest.raises(CodecError) as info:
        Tick(step=0, sim_time=0.0, phase="act", expect={"a\ud800": 1})
    assert info.value.field.startswith("expect")


def test_a_future_version_is_reported_before_field_errors(bsm_fields):
    future = {"t": "bsm", "v": 2, "position": {"lat": 1, "lon": 2}}  # different fields in "v2"
    err = _expect_codec_error(msgpack.packb(future))
    assert (err.field, err.reason) == ("v", "version")
    assert "version 2" in err.detail


def test_decode_as_rejects_another_type(bsm_fields):
    data = encode(Bsm(**bsm_fields))
    with pytest.raises(CodecError) as info:
        decode_as(data, AccelCommand)
    assert (info.value.field, info.value.reason) == ("t", "unexpected_type")


def test_cross_field_rules():
    base = dict(vid="a", accel=0.0, issued_at=5.0, valid_until=5.0, plan_id=0, seq=0, mode="track")
    AccelCommand(**base)
    with pytest.raises(CodecError) as info:
        AccelCommand(**{**base, "valid_until": 4.9})
    assert info.value.field == "valid_until"
    err = _expect_codec_error(msgpack.packb({"t": "cmd", "v": 1, **base, "valid_until": 4.9}))
    assert (err.field, err.reason) == ("valid_until", "range")
    with pytest.raises(CodecError, match="leader_gap"):
        Sense(step=0, sim_time=0, vid="a", x=0, y=0, s=0, edge="e", lane=0, origin="main", speed=0, accel=0,
              heading=0, length=4, width=2, leader_gap=-0.5, leader_speed=0, expect_cmd_seq=-1)
    with pytest.raises(CodecError, match="cmd_seq"):
        Action(step=0, vid="a", accel=0, mode="commanded", cmd_seq=-1, cmd_age_s=-1)
    with pytest.raises(CodecError, match="ramp"):
        GroupAnnounce(group_id=0, sim_time=0, leader="a", mainline=["a", "b"], ramp=["b"], l_main=100)
    with pytest.raises(CodecError, match="mainline"):
        GroupAnnounce(group_id=0, sim_time=0, leader="a", mainline=["a", "a"], ramp=[], l_main=100)
    with pytest.raises(CodecError, match="n_candidates"):
        PlanAnnounce(group_id=0, sim_time=0, order=["a"], fuel_ml=1, n_candidates=0,
                     candidates=[CandidateScore(pattern="M", fuel_ml=1, feasible=True)], horizon_s=1, dt=0.1)


def test_nested_errors_carry_the_path():
    plan = {"t": "plan", "v": 1, "group_id": 1, "sim_time": 0.0, "order": ["a", "b"], "fuel_ml": 1.0,
            "n_candidates": 2, "candidates": [{"pattern": "MR", "fuel_ml": 1.0, "feasible": True},
                                              {"pattern": "MR", "fuel_ml": math.nan, "feasible": True}],
            "horizon_s": 10.0, "dt": 0.1}
    err = _expect_codec_error(msgpack.packb(plan))
    assert (err.field, err.reason) == ("candidates[1].fuel_ml", "nonfinite")
    plan["candidates"][1] = {"pattern": "MX", "fuel_ml": 1.0, "feasible": True}
    assert _expect_codec_error(msgpack.packb(plan)).field == "candidates[1].pattern"
    tick = {"t": "tick", "v": 1, "step": 0, "sim_time": 0.0, "phase": "act", "expect": {"a": -3}}
    err = _expect_codec_error(msgpack.packb(tick))
    assert err.field.startswith("expect") and err.reason == "range"


# ---- sizes --------------------------------------------------------------------------------------


def test_oversized_payloads_are_rejected(bsm_fields):
    big = msgpack.packb({**_wire_dict(Bsm, bsm_fields), "edge": "e" * 9000})
    err = _expect_codec_error(big)
    assert (err.field, err.reason) == ("$", "oversize")
    assert _expect_codec_error(b"\x00" * (codec.MAX_PAYLOAD + 1)).reason == "oversize"
    # the size limit is the tag's, and is reported before any field error
    padded = msgpack.packb({"t": "bsm", "v": 1, "pad": "x" * 20_000})
    assert _expect_codec_error(padded).reason == "oversize"
    padded_tick = msgpack.packb({"t": "tick", "v": 1, "pad": "x" * 20_000})
    assert _expect_codec_error(padded_tick).reason in ("unknown_field", "missing_field")  # 20 KB is fine for a tick
    assert codec.payload_limit(Bsm) == 8192 and codec.payload_limit(Tick) == 131072


def test_largest_constructible_messages_fit_their_limits():
    vid = lambda i: f"{i:05d}" + "v" * 59  # 64-character ids
    tick = Tick(step=2**63 - 1, sim_time=1e7, phase="decide", expect={vid(i): 2**63 - 1 for i in range(1024)})
    assert decode(encode(tick)) == tick
    order = [vid(i) for i in range(128)]
    plan = PlanAnnounce(group_id=1, sim_time=1.0, order=order, fuel_ml=1.0, n_candidates=2**62,
                        candidates=[CandidateScore(pattern="MR" * 64, fuel_ml=1e6, feasible=True)] * 64,
                        horizon_s=3600, dt=60)
    assert decode(encode(plan)) == plan
    group = GroupAnnounce(group_id=1, sim_time=1.0, leader=vid(0), mainline=order[:64], ramp=order[64:], l_main=1e5)
    assert decode(encode(group)) == group
    with pytest.raises(CodecError) as info:
        Tick(step=0, sim_time=0, phase="act", expect={vid(i): 0 for i in range(1025)})
    assert info.value.reason == "length"


def test_largest_pool_batches_fit_their_limits():
    big = 2**63 - 1
    vid = lambda i: f"{i:05d}" + "v" * 59  # 64-character ids
    sense = dict(step=big, sim_time=1e7, x=-1e7 + 0.1, y=1e7 - 0.1, s=-1e6 + 0.1, edge="e" * 128, lane=255,
                 origin="ramp", speed=163.7, accel=-19.9, heading=359.9, length=40.9, width=10.2,
                 leader_gap=9999.9, leader_speed=163.7, expect_cmd_seq=big)
    senses = SenseBatch(step=big, sim_time=1e7, worker=vid(0), senses=[Sense(vid=vid(i), **sense) for i in range(1024)])
    acks = AckBatch(step=big, phase="sense", worker=vid(0),
                    acks=[Ack(step=big, phase="sense", sender=vid(i), seq=big, n=big) for i in range(1024)])
    actions = ActionBatch(step=big, worker=vid(0), actions=[
        Action(step=big, vid=vid(i), accel=-19.9, mode="autonomous", cmd_seq=big, cmd_age_s=1e7 - 0.1) for i in range(1024)
    ])
    for batch in (senses, acks, actions):
        data = encode(batch)
        assert codec.payload_limit(type(batch)) * 0.75 < len(data) <= codec.payload_limit(type(batch))
        assert decode(data) == batch
    with pytest.raises(CodecError) as info:
        ActionBatch(step=0, worker="w0", actions=[Action(step=0, vid=vid(i), accel=0.0, mode="autonomous",
                                                         cmd_seq=-1, cmd_age_s=-1.0) for i in range(1025)])
    assert info.value.reason == "length"


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        encode({"t": "bsm"})  # type: ignore[arg-type]


def test_deep_nesting_is_a_codec_error():
    assert _expect_codec_error(b"\x91" * 100_000 + b"\x00").reason in ("malformed", "type")
    assert _expect_codec_error(b"\x91" * 5000 + b"\x00").reason in ("malformed", "type")


def test_non_bytes_input_is_a_codec_error():
    with pytest.raises(CodecError):
        decode("not bytes")  # type: ignore[arg-type]


# ---- reject counter ------------------------------------------------------------------------------


def test_reject_counter_is_thread_safe_and_counts_by_reason():
    rc = RejectCounter()
    payloads = [b"\xc1", msgpack.packb({"t": "bsm", "v": 9}), msgpack.packb([1])]

    def work():
        for _ in range(500):
            for p in payloads:
                try:
                    decode(p)
                except CodecError as exc:
                    rc.add(exc)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert rc.as_dict() == {"malformed": 2000, "type": 2000, "version": 2000}
    assert rc.total == 6000 and rc["version"] == 2000


def test_to_builtins_json_is_plain(bsm_fields):
    # the tap prints messages through msgspec.to_builtins: must be JSON-able and complete
    d = msgspec.to_builtins(Bsm(**bsm_fields))
    assert d == _wire_dict(Bsm, bsm_fields)


# ---- construction-time checks agree with msgspec's decoder ------------------------------------------

PROBES = [0, 1, -1, 2**63, True, False, 0.0, -0.0, 1.5, -1.0, 1e-300, 59999.5, 360.0, 163.8, 1e7, 1e10, -1e7,
          math.nextafter(360.0, 0), math.nan, math.inf, -math.inf, "", "a", "main", "ramp", "track", "sense",
          "commanded", "é", "a*b", "@x", "x" * 65, "\x01", None, [], {}]


@FAST
@given(messages, st.data())
def test_construction_accepts_and_rejects_exactly_what_the_decoder_does(item, data):
    """Oracle: msgspec's own (C) constraint checks while decoding. The compiled construction-time
    fast path must take the same decision on the same field, and store the same value."""
    cls, fields = item
    scalars = [k for k, v in fields.items() if not isinstance(v, (list, dict))]
    name = data.draw(st.sampled_from(scalars))
    probe = data.draw(st.sampled_from(PROBES))
    wire = msgpack.packb(_wire_dict(cls, {**fields, name: probe}), use_bin_type=True)
    try:
        decoded, dec_err = decode(wire), None
    except CodecError as e:
        decoded, dec_err = None, e
    try:
        built, err = _build(cls, {**fields, name: probe}), None
    except CodecError as e:
        built, err = None, e
    if dec_err is None:
        assert err is None, (name, probe, err)
        assert getattr(built, name) == getattr(decoded, name) or probe != probe
        assert type(getattr(built, name)) is type(getattr(decoded, name))
    else:
        assert err is not None and err.field == dec_err.field, (name, probe, dec_err, err)
