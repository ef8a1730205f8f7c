"""Same-lane safety layer of the ramp level (rsu/safety.py and its use in rsu/controller.py).

Oracles written here: the one-step ZOH update and the barriers again, solved by bisection;
a double-integrator world with its own notion of "same-lane leader" (a ramp vehicle joins
the merge lane at s >= 0); Gap_min = 2 s x (the speed at the first commanded step), measured
by the test from the command stream, never from the controller's internals.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rsu.controller import (
    ControlConfig,
    Decision,
    GroupFormed,
    RampController,
    SafetyFilterActive,
    VehicleObs,
)
from rsu.merge_order import SearchConfig, Veh, gap_reference, search
from rsu.safety import accel_bound, accel_bound_relative, leader_accel_floor

DT = 0.1
ACC_MIN, ACC_MAX = -2.987, 2.499
B = 2.987  # m/s^2, the barrier's braking
L = 5.0  # m
HEADWAY = 2.0  # s


def _h(gap, vf, vl, g_star):  # the barrier, written again
    return gap - g_star - max(vf * vf - vl * vl, 0.0) / (2.0 * B)


def _h_next(gap, vf, vl, al, u, g_star):  # exact ZOH step of both vehicles, then the barrier
    gap1 = gap + (vl - vf) * DT + 0.5 * (al - u) * DT * DT
    return _h(gap1, vf + u * DT, max(vl + al * DT, 0.0), g_star)


def _required(h, gamma=0.1, v_rec=2.0):
    return h - gamma * h if h >= 0 else h + min(-gamma * h, v_rec * DT)


def _bisect(f, lo, hi, iters=200):
    """Boundary of a monotone predicate f (True at lo side... decided by the caller)."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if f(mid):
            lo = mid
        else:
            hi = mid
    return lo


states = st.tuples(
    st.floats(0.0, 150.0), st.floats(0.0, 35.0), st.floats(0.0, 35.0), st.floats(-3.0, 2.5), st.floats(5.0, 70.0)
)


@settings(max_examples=300, deadline=None)
@given(states)
def test_accel_bound_is_the_largest_admissible_acceleration(x):
    gap, vf, vl, al, g_star = x
    c = _required(_h(gap, vf, vl, g_star))
    u = accel_bound(gap, vf, vl, al, g_star, DT, B, 0.1)
    lo = -vf / DT  # below this the follower would reverse: the model no longer applies
    if u < lo:
        assert _h_next(gap, vf, vl, al, lo, g_star) < c + 1e-9  # nothing admissible: truly so
        return
    ok = lambda a: _h_next(gap, vf, vl, al, a, g_star) >= c  # noqa: E731
    ref = _bisect(ok, lo, 1e4) if ok(lo) else lo
    assert u == pytest.approx(ref, abs=1e-6)


@settings(max_examples=300, deadline=None)
@given(states)
def test_relative_bound_matches_bisection(x):
    gap, vf, vl, al, g_star = x

    def h_rel(g, a, b):
        return g - g_star - max(a - b, 0.0) ** 2 / (2.0 * B)

    al = max(al, -vl / DT)
    c = _required(h_rel(gap, vf, vl))

    def ok(u):
        g1 = gap + (vl - vf) * DT + 0.5 * (al - u) * DT * DT
        return h_rel(g1, vf + u * DT, vl + al * DT) >= c

    u = accel_bound_relative(gap, vf, vl, al, g_star, DT, B, 0.1)
    ref = _bisect(ok, -1e4, 1e4) if ok(-1e4) else -1e4
    assert u == pytest.approx(ref, abs=1e-6)


@settings(max_examples=300, deadline=None)
@given(states)
def test_leader_floor_is_the_least_leader_acceleration_the_follower_survives(x):
    gap, vf, vl, _, g_star = x
    af = max(ACC_MIN, -vf / DT)
    c = _required(_h(gap, vf, vl, g_star))
    floor = leader_accel_floor(gap, vf, vl, af, g_star, DT, B, 0.1)
    ok = lambda a: _h_next(gap, vf, vl, a, af, g_star) >= c  # noqa: E731
    lo = -vl / DT  # the leader stops within the step below this
    if _h_next(gap, vf, vl, lo, af, g_star) >= c - 1e-12:  # (to round-off: both at rest, h = 0 exactly)
        assert floor <= lo + 1e-6
        return
    ref = _bisect(lambda a: not ok(a), lo, 1e4)
    assert floor == pytest.approx(ref, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(ACC_MIN, ACC_MAX), min_size=5, max_size=5), st.floats(20.0, 33.0), st.floats(-2.0, 2.0))
def test_filtered_follower_never_breaks_gap_min_whatever_the_leader_does(profile, v, dv):
    """Invariance: from h >= 0, a follower that wants Acc_max but is filtered keeps G* behind
    a leader driving any acceleration profile within the limits (each held 4 s), down to a stop."""
    g_star = HEADWAY * v + 1.0
    vl, vf = v, max(v + dv, 0.0)
    gap = g_star + max(vf * vf - vl * vl, 0.0) / (2 * B) + 0.01
    worst = math.inf
    for k in range(len(profile) * 40):
        al = max(profile[k // 40], -vl / DT)
        u = min(ACC_MAX, accel_bound(gap, vf, vl, al, g_star, DT, B, 0.1))
        u = max(u, ACC_MIN, -vf / DT)
        gap += (vl - vf) * DT + 0.5 * (al - u) * DT * DT
        vl, vf = vl + al * DT, vf + u * DT
        worst = min(worst, gap - g_star)
    # a stop inside a step covers up to b dt^2 / 8 (~4 mm) more than v^2 / 2b: the margin's job
    assert worst >= -1e-2


# --- closed loop: the ramp level on a double-integrator world -----------------------------------


class World:
    """Exact ZOH double integrators. Lanes: mainline vehicles in the merge lane; a ramp vehicle
    on the ramp while s < 0, in the merge lane from s >= 0. Uncommanded vehicles follow a
    script {vid: [(t_from, accel), ...]} if given, else the IDM (own lane)."""

    def __init__(self, vehicles, script=None):
        self.veh = {vid: {"origin": o, "s": s, "v": v, "a": 0.0} for vid, (o, s, v) in vehicles.items()}
        self.script = script or {}

    def lane(self, d):
        return "merge" if d["origin"] == "main" or d["s"] >= 0.0 else "ramp"

    def leader(self, vid):
        d = self.veh[vid]
        ahead = [(e["s"], k) for k, e in self.veh.items() if k != vid and e["s"] > d["s"] and self.lane(e) == self.lane(d)]
        return min(ahead)[1] if ahead else None

    def obs(self, t):
        return {vid: VehicleObs(vid, d["origin"], d["s"], d["v"], d["a"], 0, t, L) for vid, d in self.veh.items()}

    def advance(self, t, commands):
        acc = {}
        for vid, d in self.veh.items():
            if vid in commands:
                a = commands[vid].accel
            elif vid in self.script:
                a = [a for t0, a in self.script[vid] if t >= t0 - 1e-9][-1]
            else:
                lid = self.leader(vid)
                if lid is None:
                    a = 1.0 - (d["v"] / 33.0) ** 4
                else:
                    e = self.veh[lid]
                    gap = max(e["s"] - L - d["s"], 0.1)
                    s_star = 2.0 + max(0.0, d["v"] * 1.6 + d["v"] * (d["v"] - e["v"]) / (2 * math.sqrt(0.73 * 1.67)))
                    a = 0.73 * (1.0 - (d["v"] / 33.0) ** 4 - (s_star / gap) ** 2)
            acc[vid] = max(min(max(a, ACC_MIN), ACC_MAX), -d["v"] / DT)
        for vid, d in self.veh.items():
            a = acc[vid]
            d["s"] += d["v"] * DT + 0.5 * a * DT * DT
            d["v"] += a * DT
            d["a"] = a


def _run(world, cfg, steps, q_main=1600 / 3600):
    """Closed loop; returns (controller, events, worst Gap_min margin over commanded followers,
    (t, leader, follower) where it occurred)."""
    ctl = RampController(cfg)
    ctl.set_demand(q_main)
    v0: dict[str, float] = {}
    events = []
    worst, where = math.inf, None
    for k in range(steps):
        t = k * DT
        out = ctl.step(t, world.obs(t))
        events += out.events
        for vid in list(v0):
            if vid not in out.commands:
                del v0[vid]
        world.advance(t, out.commands)
        for vid in out.commands:
            if vid not in v0:  # the metric's v_i0: the speed after the first commanded step
                v0[vid] = world.veh[vid]["v"]
                continue
            lid = world.leader(vid)
            if lid is None:
                continue
            gap = world.veh[lid]["s"] - L - world.veh[vid]["s"]
            if gap - HEADWAY * v0[vid] < worst:
                worst, where = gap - HEADWAY * v0[vid], (t, lid, vid)
    return ctl, events, worst, where


def _non_member_leader_world():
    # p, a slow mainline vehicle, runs ahead of the eq. 4 buffer (its end is ~ -300 m here):
    # not a member, and not the group's predecessor either (its ETA to the merge is later than
    # the ramp leader's), so the LQ string does not see it; m0, the group's first mainline
    # member, closes in on it in the merge lane.
    return World(
        {"p": ("main", -200.0, 10.0), "m0": ("main", -370.0, 31.0), "m1": ("main", -444.0, 31.0),
         "r0": ("ramp", -205.0, 15.0), "r1": ("ramp", -245.0, 14.8)},
        script={"p": [(0.0, 0.5)]},
    )


def test_non_member_same_lane_leader_is_respected_in_closed_loop():
    ctl, events, worst, where = _run(_non_member_leader_world(), ControlConfig(), 400)
    formed = [e for e in events if isinstance(e, GroupFormed)]
    assert formed and formed[0].main == ("m0", "m1") and formed[0].predecessor is None
    assert worst >= 0.0, f"Gap_min broken by {-worst:.2f} m at {where}"
    st_ = ctl.stats()
    assert st_["filter_steps"] > 0 and st_["filter_episodes"] >= 1
    assert any(isinstance(e, SafetyFilterActive) and e.vid == "m0" and e.leader == "p" for e in events)


def test_without_the_filter_the_same_scene_breaks_gap_min():
    """The scene is a real test: the LQ string alone lets m0 close in on the braking p."""
    cfg = ControlConfig(safety_filter=False, safe_admission=False)
    _, _, worst, _ = _run(_non_member_leader_world(), cfg, 400)
    assert worst < -10.0


def _merge_start_world():
    # a one-ramp-vehicle group whose mainline member q is far behind, and a non-member p just
    # ahead of r0 in projection: whoever changes lanes at the first metre of the merging area
    # must already have its gap there.
    return World({"p": ("main", -160.0, 22.0), "r0": ("ramp", -199.0, 24.0), "q": ("main", -900.0, 30.0)},
                 script={"p": [(0.0, 0.0)], "q": [(0.0, 0.0)]})


@pytest.mark.parametrize("lookahead,ok", [(3.0, True), (0.0, False)])
def test_the_other_stream_counts_before_the_merging_area(lookahead, ok):
    _, _, worst, where = _run(_merge_start_world(), ControlConfig(cross_lookahead_s=lookahead), 300)
    if ok:
        assert worst >= 0.0, f"Gap_min broken by {-worst:.2f} m at {where}"
    else:  # without the look-ahead the same scene breaks Gap_min at the merge
        assert worst < -10.0


def test_a_ramp_follower_closing_fast_at_formation_is_not_admitted():
    # r2 closes on r1 at 4 m/s with a gap just above Gap_min: lost already (it cannot settle
    # at Gap_min behind r1 even braking at |Acc_min|), so it is left to the next decision.
    w = World({"r0": ("ramp", -199.0, 12.0), "r1": ("ramp", -229.0, 8.0), "r2": ("ramp", -260.0, 12.0),
               "m0": ("main", -345.0, 33.0)})
    ctl = RampController(ControlConfig())
    ctl.set_demand(1600 / 3600)
    out = ctl.step(0.0, w.obs(0.0))
    formed = [e for e in out.events if isinstance(e, GroupFormed)]
    assert formed and formed[0].ramp == ("r0", "r1")
    gap = -229.0 - L - (-260.0)
    assert gap > HEADWAY * 12.0  # not short yet: only the barrier sees that it is lost
    assert "r2" not in out.commands


def test_main_tail_rule_picks_the_cheapest_order_ending_with_a_mainline_vehicle():
    cfg = SearchConfig()
    main = [Veh("m0", "main", -330.0, 33.0), Veh("m1", "main", -404.0, 33.0)]
    ramp = [Veh("r0", "ramp", -200.0, 15.0), Veh("r1", "ramp", -236.0, 15.0)]
    free = search(main, ramp, None, cfg)
    tail = search(main, ramp, None, cfg, main_tail=True)
    assert np.array_equal(free.fuel_ml, tail.fuel_ml)
    ends_m = [i for i, p in enumerate(tail.patterns) if p.endswith("m")]
    assert tail.pattern.endswith("m")
    assert tail.chosen == min(ends_m, key=lambda i: (tail.fuel_ml[i], tail.patterns[i]))
    ctl = RampController(ControlConfig())
    _, _, feasible = ctl._feasible(tail, main, ramp, None, None)  # as announced: a barred order is not feasible
    assert feasible == tuple(p.endswith("m") for p in tail.patterns)
    assert search([], ramp, None, cfg, main_tail=True).allowed is None  # no mainline member: the rule is off


def test_gap_reference_floor_and_config_validation():
    cfg = SearchConfig(gap_ref_speed=30.0)
    assert gap_reference(np.array([15.0, 33.0]), cfg) == pytest.approx([1.1 * 2 * 30.0, 1.1 * 2 * 33.0])
    assert gap_reference(np.array([15.0]), SearchConfig()) == pytest.approx([1.1 * 2 * 15.0])
    from rsu.errors import ParameterError

    for bad in ({"safety_brake": 0.0}, {"safety_rate": 20.0}, {"safety_margin_m": -1.0},
                {"safety_filter": 1}, {"gap_ref_speed": float("nan")}):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            ControlConfig(**bad)


def test_filter_only_lowers_and_keeps_bounds():
    """Every command stays within [Acc_min, Acc_max]; the filter never raises a command
    except by the follower floor, which only cancels tracker braking."""
    ctl, events, worst, _ = _run(_non_member_leader_world(), ControlConfig(), 300)
    for e in events:
        if isinstance(e, SafetyFilterActive):
            assert ACC_MIN - 1e-12 <= e.accel_safe <= ACC_MAX + 1e-12
            assert e.accel_safe < e.accel_nominal or e.leader == "(follower)"
    assert any(isinstance(e, Decision) for e in events)


def test_a_ramp_vehicle_known_to_be_in_the_acceleration_lane_stops_before_its_end():
    """Lane -1 (acceleration lane, when the observation says so): its end at merge_length is a
    standing obstacle. This world never lets r0 change lanes, whatever the plan says; r0 must
    come to rest before the lane end, and not long before it."""

    class NoMerge(World):
        def lane(self, d):
            return "merge" if d["origin"] == "main" else "ramp"

        def obs(self, t):
            o = super().obs(t)
            return {k: (VehicleObs(v.vid, v.origin, v.s, v.v, v.a, -1, t, L) if v.origin == "ramp" and v.s >= 0 else v)
                    for k, v in o.items()}

    w = NoMerge({"m0": ("main", -330.0, 20.0), "r0": ("ramp", -199.0, 12.0)}, script={"m0": [(0.0, 0.0)]})
    cfg = ControlConfig()
    ctl = RampController(cfg)
    ctl.set_demand(1600 / 3600)
    s_max, v_end = -math.inf, None
    for k in range(450):
        t = k * DT
        out = ctl.step(t, w.obs(t))
        w.advance(t, out.commands)
        s_max = max(s_max, w.veh["r0"]["s"])
        v_end = w.veh["r0"]["v"]
    assert s_max <= cfg.zones.merge_length and v_end < 0.05
    assert s_max >= cfg.zones.merge_length - 5.0  # it used the lane, it did not stop early
