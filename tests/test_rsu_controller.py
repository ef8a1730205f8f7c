"""The ramp level in closed loop with an exact double-integrator world written here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from messages.errors import UserError

from rsu.controller import (
    Command,
    ControlConfig,
    Decision,
    GroupFormed,
    GroupReleased,
    InflowHold,
    RampController,
    VehicleDropped,
    VehicleObs,
)
from rsu.errors import ParameterError
from rsu.inflow import IdmParams, idm_accel
from rsu.receding import ConstraintViolation, Unsatisfiable
from rsu.zones import Zones, main_buffer_length, mainline_density, ramp_leader

DT = 0.1
ACC_MIN, ACC_MAX = -2.987, 2.499
L = 5.0


class World:
    """Exact ZOH double integrators; uncommanded vehicles drive the IDM on their own lane."""

    def __init__(self, vehicles: dict[str, tuple[str, float, float]]):
        self.veh = {vid: {"origin": o, "s": s, "v": v, "a": 0.0} for vid, (o, s, v) in vehicles.items()}
        self.idm = IdmParams()

    def obs(self, t: float) -> dict[str, VehicleObs]:
        return {vid: VehicleObs(vid, d["origin"], d["s"], d["v"], d["a"], 0, t, L) for vid, d in self.veh.items()}

    def advance(self, commands: dict[str, Command]) -> None:
        acc = {}
        for vid, d in self.veh.items():
            if vid in commands:
                a = commands[vid].accel
            else:
                ahead = [e for e in self.veh.values() if e["s"] > d["s"] and
                         (e["origin"] == d["origin"] or (e["s"] >= 0 and d["s"] >= 0))]
                if ahead:
                    e = min(ahead, key=lambda e: e["s"])
                    a = idm_accel(d["v"], e["s"] - L - d["s"], d["v"] - e["v"], self.idm)
                else:
                    a = idm_accel(d["v"], None, 0.0, self.idm)
                a = min(max(a, ACC_MIN), ACC_MAX)
            acc[vid] = max(a, -d["v"] / DT)
        for vid, d in self.veh.items():
            a = acc[vid]
            d["s"] += d["v"] * DT + 0.5 * a * DT * DT
            d["v"] += a * DT
            d["a"] = a


def _typical_world():
    return World({
        "m0": ("main", -345.0, 33.0), "m1": ("main", -419.0, 32.5), "m2": ("main", -493.0, 33.2),
        "r0": ("ramp", -205.0, 15.0), "r1": ("ramp", -245.0, 14.8),
    })


def test_closed_loop_merge_respects_every_constraint():
    ctl = RampController(ControlConfig())
    ctl.set_demand(1600 / 3600)
    world = _typical_world()
    events, hist = [], []
    order = None
    v0 = {}
    for k in range(600):
        t = k * DT
        obs = world.obs(t)
        out = ctl.step(t, obs)
        events += out.events
        for e in out.events:
            if isinstance(e, Decision):
                order = e.chosen
                v0 = {vid: obs[vid].v for vid in order}
        for c in out.commands.values():
            assert ACC_MIN - 1e-12 <= c.accel <= ACC_MAX + 1e-12
        if order is not None and any(isinstance(e, GroupReleased) for e in out.events):
            break
        world.advance(out.commands)
        if order is not None:
            hist.append({vid: (d["s"], d["v"]) for vid, d in world.veh.items()})
    formed = [e for e in events if isinstance(e, GroupFormed)]
    assert len(formed) == 1 and formed[0].main == ("m0", "m1", "m2") and formed[0].ramp == ("r0", "r1")
    assert order is not None and sorted(order) == ["m0", "m1", "m2", "r0", "r1"]
    assert any(isinstance(e, GroupReleased) for e in events), "the group never passed the merging area"
    assert not [e for e in events if isinstance(e, (Unsatisfiable, ConstraintViolation))]
    # Gap_min = 2 s x v_i0, bumper to bumper; same-lane pairs always, cross-lane at the merge
    same = [("m0", "m1"), ("m1", "m2"), ("r0", "r1")]
    cross = [(a, b) for a, b in zip(order, order[1:]) if a[0] != b[0]]
    worst = math.inf
    for snap in hist:
        for a, b in same:
            gap = snap[a][0] - snap[b][0] - L
            worst = min(worst, gap - 2.0 * v0[b])
        for a, b in cross:
            if min(snap[a][0], snap[b][0]) >= 0.0:
                worst = min(worst, snap[a][0] - snap[b][0] - L - 2.0 * v0[b])
    assert worst >= -1e-6, f"a Gap_min constraint was violated by {-worst:.3f} m"
    st = ctl.stats()
    assert st["groups"] == 1 and st["unsatisfiable"] == 0 and st["released"] == 1


def test_dropped_vehicle_is_replanned_and_released():
    ctl = RampController(ControlConfig())
    ctl.set_demand(1600 / 3600)
    world = _typical_world()
    events = []
    for k in range(120):
        t = k * DT
        obs = world.obs(t)
        if t >= 3.0:
            obs.pop("m1")  # its agent died
        out = ctl.step(t, obs)
        events += out.events
        assert "m1" not in out.commands or t < 3.0 + 0.5 + 1e-9
        world.advance(out.commands)
    dropped = [e for e in events if isinstance(e, VehicleDropped)]
    assert len(dropped) == 1 and dropped[0].vid == "m1" and dropped[0].group_id == 1
    replans = [e for e in events if isinstance(e, Decision) and e.reason == "replan"]
    assert len(replans) == 1 and "m1" not in replans[0].chosen and len(replans[0].chosen) == 4
    assert ctl.stats()["dropped"] == 1 and ctl.stats()["replans"] == 1


def test_inflow_regulation_holds_the_next_leader_until_t_proper():
    ctl = RampController(ControlConfig())
    q_sug = 1.0 / 30.0  # veh/s: one ramp vehicle per 30 s
    ctl.set_demand(1200 / 3600, q_suggested=q_sug)
    world = World({"r0": ("ramp", -205.0, 15.0), "r1": ("ramp", -330.0, 15.0)})
    formed, holds = [], []
    for k in range(700):
        t = k * DT
        out = ctl.step(t, world.obs(t))
        formed += [(t, e) for e in out.events if isinstance(e, GroupFormed)]
        holds += [e for e in out.events if isinstance(e, InflowHold)]
        world.advance(out.commands)
        if len(formed) == 2:
            break
    assert len(formed) == 2 and formed[0][1].ramp == ("r0",) and formed[1][1].ramp == ("r1",)
    assert holds and holds[0].vid == "r1"
    gap_t = formed[1][0] - formed[0][0]
    assert 30.0 - 0.2 <= gap_t <= 30.0 + 1.5, gap_t  # eq. 9: t_proper = n_ramp / q_suggested
    assert world.veh["r1"]["v"] > 1.0  # slowed, not stopped


@pytest.mark.parametrize("safe_admission", [False, True])
def test_inflow_timing_for_a_queued_ramp_leader(safe_admission):
    # Ramp demand 500 veh/h against q_suggested 240 veh/h: a queue builds behind each held leader,
    # at the IDM's T = 1.6 s, inside Gap_min = 2 s x v; the next leader starts in that queue.
    # Eq. 9: a group forms no earlier than the last one + n_ramp(last) / q_suggested -- the law
    # itself, without safe admission. With it (the default), a leader whose gap is short is not
    # held (README, "Inflow regulation waits for a safe gap"): groups then come early.
    ctl = RampController(ControlConfig(safe_admission=safe_admission))
    q_sug = 240.0 / 3600.0  # veh/s
    ctl.set_demand(1600 / 3600, q_suggested=q_sug)
    world = World({})
    formed: list[tuple[float, int]] = []
    n_in = 0
    for k in range(3000):
        t = k * DT
        if k % 72 == 0:  # one ramp vehicle every 7.2 s, entering at 15 m/s
            world.veh[f"r{n_in:03d}"] = {"origin": "ramp", "s": -400.0, "v": 15.0, "a": 0.0}
            n_in += 1
        out = ctl.step(t, world.obs(t))
        formed += [(t, len(e.ramp)) for e in out.events if isinstance(e, GroupFormed)]
        world.advance(out.commands)
    assert len(formed) >= 4
    early = [t1 - t0 for (t0, n0), (t1, _) in zip(formed, formed[1:]) if t1 - t0 < n0 / q_sug - 0.2]
    if safe_admission:
        assert early, formed  # the documented limitation; if this fails, update README
    else:
        assert not early, formed


def test_malformed_observations_are_counted_not_fatal():
    ctl = RampController()
    bad = {"x": VehicleObs("x", "main", float("nan"), 30.0, 0.0, 0, 0.0),
           "y": VehicleObs("y", "boat", -10.0, 30.0, 0.0, 0, 0.0),  # type: ignore[arg-type]
           "z": "not an observation"}
    out = ctl.step(0.0, bad)  # type: ignore[arg-type]
    assert out.commands == {} and ctl.stats()["rejected_obs"] == 3


@pytest.mark.parametrize("field", ["s", "v", "a", "t", "length"])
@pytest.mark.parametrize("value, ok", [
    (12.5, True), (12, True), (np.float64(12.5), True),
    (float("nan"), False), (float("inf"), False), (-float("inf"), False),
    (True, False), ("12.5", False), (None, False), (complex(1, 0), False),
])
def test_every_number_of_an_observation_must_be_a_finite_real(field, value, ok):
    good = dict(vid="m1", origin="main", s=-300.0, v=20.0, a=0.0, lane=0, t=0.0, length=5.0)
    ctl = RampController()
    ctl.step(0.0, {"m1": VehicleObs(**{**good, field: value})})
    assert ctl.stats()["rejected_obs"] == (0 if ok else 1)


def test_zones_eq4_and_ramp_leader():
    # eq. 4: (q_main / q_sug) n / d_main
    assert main_buffer_length(0.4, 0.1, 2, 0.0125, cap=5000) == pytest.approx(640.0)
    assert main_buffer_length(0.4, 0.1, 2, 0.0125, cap=500) == 500.0
    assert mainline_density([-10, -500, -900, -1500], 1000.0) == pytest.approx(0.003)
    ramp = [("a", -150.0), ("b", -210.0), ("c", -260.0), ("d", 20.0)]
    assert ramp_leader(ramp, set(), None) == "a"  # the leading ramp vehicle (d has merged)
    assert ramp_leader(ramp, {"a"}, -150.0) == "b"  # first behind the last controlled one
    assert ramp_leader(ramp, {"a", "b"}, -210.0) == "c"


def test_config_errors_name_the_field():
    with pytest.raises(ParameterError, match="weights.q_speed_ramp"):
        ControlConfig.from_dict({"weights": {"q_speed_ramp": -0.1}})
    with pytest.raises(ParameterError, match="horizon_s"):
        ControlConfig.from_dict({"horizon_s": 0.01})
    with pytest.raises(ParameterError, match="unknown_key"):
        ControlConfig.from_dict({"unknown_key": 1})
    with pytest.raises(ParameterError, match="zones.trigger_s"):
        ControlConfig.from_dict({"zones": {"trigger_s": 10.0}})
    with pytest.raises(ParameterError, match="dt"):
        ControlConfig.from_dict({"dt": "fast"})
    with pytest.raises(ParameterError, match="policy"):
        ControlConfig.from_dict({"policy": "random"})
    with pytest.raises(ParameterError, match="max_ramp"):
        ControlConfig(max_ramp=0)
    ok = ControlConfig.from_dict({"dt": 0.2, "zones": {"trigger_s": -150.0}, "policy": "fcfs"})
    assert ok.dt == 0.2 and ok.zones == Zones(trigger_s=-150.0) and ok.policy == "fcfs"
    ctl = RampController()
    with pytest.raises(ParameterError, match="q_main_per_lane"):
        ctl.set_demand(-1.0)
    with pytest.raises(ParameterError, match="t"):
        ctl.step(float("inf"), {})
    msg = str(pytest.raises(ParameterError, ControlConfig.from_dict, {"weights": {"r_main": -1}}).value)
    assert "\n" not in msg and "r_main" in msg and "> 0" in msg


def test_rsu_core_times_every_decision_and_counts_those_over_the_period():
    from rsu.process import RsuCore

    core = RsuCore({})
    assert core.compute_stats() == {"n": 0, "p50": None, "p99": None, "max": None, "over_period": 0}
    for k in range(5):
        core.decide(k * core.dt, set())
    st = core.compute_stats()
    assert st["n"] == 5 and 0.0 <= st["p50"] <= st["p99"] <= st["max"]
    # the period is dt = 0.1 s: 50 ms is on time, 150 and 200 ms are late (percentiles by hand)
    core.compute_s = [0.05, 0.15, 0.2]
    assert core.compute_stats() == {"n": 3, "p50": 150.0, "p99": 199.0, "max": 200.0, "over_period": 2}


def test_a_restarted_rsu_numbers_its_commands_above_its_predecessor():
    """Seqs are dense within one boot (the downlink's Gilbert-Elliott chain steps once per seq) and
    start at boot x 2^32: the restarted RSU's first command is newer to the agent than any before."""
    from rsu.process import RsuCore
    from vehicle_agent.core import AgentConfig, AgentCore

    first, second = RsuCore({}), RsuCore({"boot": 1})
    old = [first._command("m1", 0.5, "track", 1, 0.1 * k) for k in range(5)]
    assert [c.seq for c in old] == [0, 1, 2, 3, 4]
    new = second._command("m1", -0.5, "track", 1, 0.5)
    assert new.seq == 2**32
    agent = AgentCore(AgentConfig(vid="m1"))
    assert agent.on_command(old[-1], 0.4) is None
    assert agent.on_command(new, 0.5) is None  # at once: the old command has not even expired
    with pytest.raises(UserError, match="boot"):
        RsuCore({"boot": -1})


def _first_decision(vehicles: dict, ahead_m: float | None) -> tuple[Decision, GroupFormed]:
    """The first group's Decision, in a world with a mainline predecessor ahead_m ahead of r0 (None: none)."""
    ctl = RampController(ControlConfig())
    ctl.set_demand(1600 / 3600)
    world = World(vehicles)
    formed = None
    for k in range(300):
        obs = world.obs(k * DT)
        if ahead_m is not None:  # at constant speed, and no one's IDM leader: the world is the same without it
            obs["p"] = VehicleObs("p", "main", vehicles["r0"][1] + ahead_m + 33.0 * k * DT, 33.0, 0.0, 0, k * DT, L)
        out = ctl.step(k * DT, obs)
        formed = next((e for e in out.events if isinstance(e, GroupFormed)), formed)
        dec = next((e for e in out.events if isinstance(e, Decision)), None)
        if dec is not None:
            return dec, formed
        world.advance(out.commands)
    raise AssertionError("no group formed")


def test_a_predecessor_beyond_the_lead_range_is_not_in_the_scored_plan():
    """III-C: prediction and motion control use the same cost "to get consistent results". The
    tracker leaves a predecessor beyond its lead range (Gap_ref + lead_range_s x v_desired, ~238 m)
    out of the cost, so the merge-order search must too. Oracle: the same world without that vehicle
    gives the same choice and the same predicted trajectories; one within range does change them."""
    veh = {"r0": ("ramp", -205.0, 15.0), "m0": ("main", -420.0, 33.0), "m1": ("main", -495.0, 33.0)}
    alone, _ = _first_decision(veh, None)
    for ahead in (300.0, 600.0, 1500.0):
        dec, formed = _first_decision(veh, ahead)
        assert formed.predecessor == "p"  # still the group's predecessor (a constraint), not in the cost
        assert dec.chosen == alone.chosen and dec.chosen_fuel_ml == alone.chosen_fuel_ml
        for vid in dec.chosen:
            np.testing.assert_array_equal(dec.predicted_s[vid], alone.predicted_s[vid])
    near, formed = _first_decision(veh, 150.0)
    assert formed.predecessor == "p" and near.chosen_fuel_ml != alone.chosen_fuel_ml


def test_the_tracker_takes_the_predecessor_into_its_cost_exactly_when_the_search_scored_it():
    """receding.lead_in_range is applied with the v0 of the group's furthest-downstream member by
    both (III-C: one cost for prediction and control), also when that member is not the first in
    merge order and the two v0 differ (above v_desired, where the gap reference is not floored).
    Oracle: the rule written out, Gap_ref(v0_front) + lead_range_s x v_desired, with
    Gap_ref(v) = (1 + margin) x 2 s x max(v, gap_ref_speed)."""
    from rsu.receding import GroupTracker, Member, Pred

    ctl = RampController()
    tc = ctl._tcfg
    m1 = VehicleObs("m1", "main", -60.0, 35.0, 0.0, 0, 0.0)  # the front, v0 35 m/s
    r1 = VehicleObs("r1", "ramp", -200.0, 15.0, 0.0, 0, 0.0)  # first in merge order, v0 15 m/s
    v0 = {"m1": 35.0, "r1": 15.0}
    sc = tc.search
    assert sc.gap_ref_speed < 35.0 and sc.gap_headway == 2.0
    rng = (1.0 + sc.gap_ref_margin) * 2.0 * 35.0 + tc.lead_range_s * sc.v_desired
    for gap in (rng - 20.0, rng - 1.0, rng + 1.0, rng + 50.0):
        p = VehicleObs("p", "main", m1.s + 5.0 + gap, 30.0, 0.0, 0, 0.0)
        scored = ctl._scored_predecessor(p, [m1, r1], v0) is not None
        tr = GroupTracker(1, [Member("r1", "ramp", 5.0, 15.0), Member("m1", "main", 5.0, 35.0)], tc)
        driven = tr._lead_decision(np.array([r1.s, m1.s]), Pred("p", "main", p.s, p.v, 5.0))
        assert scored == driven == (gap < rng), gap


def test_the_plan_announcement_keeps_the_chosen_order_and_says_which_orders_were_feasible():
    # 70 orders, the chosen one the dearest (order_checks passed over the others): beyond the 64 best
    # by score, it is still announced; feasibility goes out per order; the wire reads back with msgpack
    import msgpack

    from messages.codec import encode
    from messages.schema import CANDIDATES_MAX
    from rsu.controller import Decision
    from rsu.process import plan_message

    n = CANDIDATES_MAX + 6
    orders = tuple((f"m{i}", f"r{i}") for i in range(n))
    fuel = tuple(100.0 + i for i in range(n))
    feasible = tuple(i % 3 != 0 for i in range(n))
    ev = Decision(12.5, 4, "trigger", "optimal", orders, fuel, orders[-1], fuel[-1], 1.0, False, np.zeros(1),
                  {}, {}, fuel, fuel[-1], feasible)
    wire = msgpack.unpackb(encode(plan_message(ev, lambda o: "MR", 20.0, 0.1)))
    cands = wire["candidates"]
    assert len(cands) == CANDIDATES_MAX and wire["n_candidates"] == n
    assert [c["fuel_ml"] for c in cands] == [100.0 + i for i in range(CANDIDATES_MAX - 1)] + [fuel[-1]]
    assert [c["feasible"] for c in cands] == [i % 3 != 0 for i in range(CANDIDATES_MAX - 1)] + [feasible[-1]]
    assert wire["order"] == ["m69", "r69"] and wire["fuel_ml"] == fuel[-1]
