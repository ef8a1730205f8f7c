"""Key-expression scheme. Oracle for validity and matching: Zenoh's own KeyExpr."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from messages import keys
from messages.errors import UserError

SITE, VID = "sr91", "ramp.3"


def test_scheme_matches_the_documented_table():
    assert keys.bsm(SITE, VID) == "ecoramp/sr91/v2x/bsm/ramp.3"
    assert keys.cmd(SITE, VID) == "ecoramp/sr91/v2x/cmd/ramp.3"
    assert keys.sense(SITE, VID) == "ecoramp/sr91/sim/sense/ramp.3"
    assert keys.action(SITE, VID) == "ecoramp/sr91/sim/action/ramp.3"
    assert keys.tick(SITE, "decide") == "ecoramp/sr91/clock/tick/decide"
    assert keys.tick(SITE, "act") == "ecoramp/sr91/clock/tick/act"
    assert keys.ack(SITE, "rsu") == "ecoramp/sr91/clock/ack/rsu"
    assert keys.group(SITE) == "ecoramp/sr91/rsu/group"
    assert keys.plan(SITE) == "ecoramp/sr91/rsu/plan"
    assert keys.alive_agent(SITE, VID) == "ecoramp/sr91/alive/agent/ramp.3"
    assert keys.alive_rsu(SITE) == "ecoramp/sr91/alive/rsu"
    assert keys.alive_harness(SITE) == "ecoramp/sr91/alive/harness"


CONCRETE = [keys.bsm, keys.cmd, keys.sense, keys.action, keys.ack, keys.alive_agent]
SITE_ONLY = [keys.group, keys.plan, keys.alive_rsu, keys.alive_harness]
WILDCARDS = {keys.all_bsm: keys.bsm, keys.all_cmd: keys.cmd, keys.all_sense: keys.sense,
             keys.all_action: keys.action, keys.all_ack: keys.ack, keys.all_alive_agents: keys.alive_agent,
             keys.all_tick: lambda site, _vid: keys.tick(site, "act")}


def test_every_key_is_a_canonical_zenoh_key_and_parses_back():
    for fn in CONCRETE:
        k = fn(SITE, VID)
        assert str(zenoh.KeyExpr(k)) == k  # Zenoh accepts it unchanged (canonical)
        info = keys.parse(k)
        assert (info.site, info.id) == (SITE, VID) and getattr(keys, info.kind)(SITE, VID) == k
    for fn in SITE_ONLY:
        k = fn(SITE)
        assert str(zenoh.KeyExpr(k)) == k
        info = keys.parse(k)
        assert (info.site, info.id) == (SITE, None) and getattr(keys, info.kind)(SITE) == k
    for phase in ("sense", "decide", "act"):
        k = keys.tick(SITE, phase)
        assert str(zenoh.KeyExpr(k)) == k and keys.parse(k) == ("tick", SITE, phase)


def test_each_phase_has_its_own_tick_key():
    """The RSU subscribes to decide ticks, agents to act ticks: neither receives the other's."""
    decide, act = zenoh.KeyExpr(keys.tick(SITE, "decide")), zenoh.KeyExpr(keys.tick(SITE, "act"))
    assert not decide.intersects(act)
    every = zenoh.KeyExpr(keys.all_tick(SITE))
    assert every.intersects(decide) and every.intersects(act)
    with pytest.raises(UserError) as info:
        keys.tick(SITE, "later")
    assert info.value.field == "phase"


def test_wildcards_match_exactly_their_kind():
    all_concrete = [fn(SITE, VID) for fn in CONCRETE] + [fn(SITE) for fn in SITE_ONLY] + [keys.tick(SITE, "act")]
    for wild, concrete in WILDCARDS.items():
        w = zenoh.KeyExpr(wild(SITE))
        hits = [k for k in all_concrete if w.intersects(zenoh.KeyExpr(k))]
        assert hits == [concrete(SITE, VID)]
    site_all = zenoh.KeyExpr(keys.site_all(SITE))
    assert all(site_all.intersects(zenoh.KeyExpr(k)) for k in all_concrete)
    assert not site_all.intersects(zenoh.KeyExpr(keys.bsm("other", VID)))
    v2x = zenoh.KeyExpr(keys.all_v2x(SITE))
    assert [k for k in all_concrete if v2x.intersects(zenoh.KeyExpr(k))] == [keys.bsm(SITE, VID), keys.cmd(SITE, VID)]
    alive = zenoh.KeyExpr(keys.all_alive(SITE))
    assert {k for k in all_concrete if alive.intersects(zenoh.KeyExpr(k))} == {
        keys.alive_agent(SITE, VID), keys.alive_rsu(SITE), keys.alive_harness(SITE)}


@pytest.mark.parametrize("bad", ["", "a*", "**", "a/b", "a$b", "a#", "a?b", "@admin", "a b", "a\tb", "x" * 65, 7, None])
def test_bad_ids_raise_a_one_line_user_error(bad):
    with pytest.raises(UserError) as info:
        keys.bsm(SITE, bad)
    assert info.value.field == "vid" and "\n" not in str(info.value)
    with pytest.raises(UserError) as info:
        keys.tick(bad, "act")
    assert info.value.field == "site"


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=70))
def test_any_id_we_accept_is_a_single_zenoh_chunk(ident):
    try:
        k = keys.bsm(SITE, ident)
    except UserError:
        return
    assert str(zenoh.KeyExpr(k)) == k
    assert k.count("/") == 4
    assert keys.parse(k).id == ident


@pytest.mark.parametrize("key", ["ecoramp/sr91/v2x/bsm", "ecoramp/sr91/v2x/bsm/a/b", "ecoramp/sr91/clock/tick/x",
                                 "ecoramp/sr91/clock/tick", "ecoramp/sr91/clock/tick/act/x",
                                 "other/sr91/v2x/bsm/a", "ecoramp/sr91/v2x/bsm/*", "ecoramp/sr91/v2x/spat/a",
                                 "ecoramp/a*/clock/tick", "ecoramp"])
def test_parse_rejects_keys_outside_the_scheme(key):
    with pytest.raises(ValueError):
        keys.parse(key)


def test_payload_types():
    assert keys.payload_type("bsm").__name__ == "Bsm"
    assert keys.payload_type("cmd").__name__ == "AccelCommand"
    assert keys.payload_type("alive_rsu") is None
