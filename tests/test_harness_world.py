"""World: exact actuation (ballistic = ZOH double integrator), clamping, safety modes,
collision detection, the controlled merge, states vs libsumo's own getters, truth columns."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pyarrow.parquet as pq
import pytest

from sim_harness.demand import Demand
from sim_harness.scenario import Phase, load_scenario
from sim_harness.world import World


def _scenario(lanes=1):
    sc = load_scenario("scenario1")
    return replace(sc, phases=(Phase(120.0, 0.0, 0.0),), network=replace(sc.network, main_lanes=lanes))


def _demand(spec):
    """spec: list of (vid, depart_s, lane)."""
    ids = tuple(v for v, _, _ in spec)
    return Demand(ids, np.array([t for _, t, _ in spec]), np.array([0 if v[0] == "m" else 1 for v in ids], np.int8),
                  np.array([ln for _, _, ln in spec], np.int8))


def test_exact_control_is_the_zoh_double_integrator_and_clamps(tmp_path):
    sc = _scenario()
    with World(sc, 1, 0.1, tmp_path, demand=_demand([("m000000", 0.0, 0)])) as w:
        w.step()
        assert w.vehicle_ids() == ["m000000"]
        s, v = float(w.frame.s[0]), float(w.frame.speed[0])
        plan = [-2.0] * 40 + [1.0] * 30 + [5.0] * 100 + [-10.0] * 200
        for a_cmd in plan:
            applied = w.set_accel("m000000", a_cmd, exact=True)
            w.step()
            # independent oracle: p' = p + v dt + a dt^2 / 2 with the clamped a
            a = min(max(a_cmd, -sc.vehicle.decel_mps2), sc.vehicle.accel_mps2)
            v_new = min(max(v + a * 0.1, 0.0), sc.vehicle.desired_speed_mps)
            a_eff = (v_new - v) / 0.1
            assert applied == pytest.approx(a_eff, abs=1e-9)
            s_exp = s + (v + v_new) / 2 * 0.1
            assert float(w.frame.s[0]) == pytest.approx(s_exp, abs=1e-6)
            assert float(w.frame.speed[0]) == pytest.approx(v_new, abs=1e-9)
            assert float(w.frame.accel[0]) == pytest.approx(a_eff, abs=1e-6)
            s, v = s_exp, v_new
        assert v == 0.0  # braking clamps at standstill, never reverses


def test_exact_mode_can_collide_and_the_collision_is_counted(tmp_path):
    from sim_harness.metrics import Metrics

    sc = _scenario()
    dem = _demand([("m000000", 0.0, 0), ("m000001", 3.0, 0)])
    with World(sc, 1, 0.1, tmp_path, demand=dem, write_trajectories=False) as w:
        m = Metrics(sc, w.network, w.demand, w.dt)
        seen = []
        for _ in range(400):
            if "m000000" in w.frame.ids:  # leader slows to 15 m/s and holds it
                v0 = float(w.frame.speed[w.frame.row("m000000")])
                w.set_accel("m000000", -1.0 if v0 > 15.0 else 0.0, exact=True)
            if "m000001" in w.frame.ids:
                w.set_accel("m000001", 2.5, exact=True)
            ev = w.step()
            m.update(w.frame, ev)
            seen += ev.collisions
        assert {"m000000", "m000001"} <= set(seen)
        assert m.summary()["safety"]["collisions"] == 1
    assert "collision with vehicle" in (tmp_path / "sumo-warnings.log").read_text()


def test_soft_mode_keeps_sumo_safety(tmp_path):
    sc = _scenario()
    dem = _demand([("m000000", 0.0, 0), ("m000001", 3.0, 0)])
    with World(sc, 1, 0.1, tmp_path, demand=dem, write_trajectories=False) as w:
        for _ in range(400):
            if "m000000" in w.frame.ids:  # leader slows to 15 m/s and holds it
                v0 = float(w.frame.speed[w.frame.row("m000000")])
                w.set_accel("m000000", -1.0 if v0 > 15.0 else 0.0, exact=True)
            if "m000001" in w.frame.ids:
                w.set_accel("m000001", 2.5, exact=False)
            ev = w.step()
            assert not ev.collisions
        st = w.states()["m000001"]
        assert st.leader_id == "m000000" and st.leader_gap >= 0.0


def test_controlled_ramp_vehicle_merges_into_the_gap(tmp_path):
    """The controller places the ramp car in a 6 s gap at s = 0 at mainline speed; SUMO's
    lane-change model must then move it onto the through lane within the acceleration lane."""
    sc = _scenario(lanes=1)
    dem = _demand([("m000000", 0.0, 0), ("m000001", 6.0, 0), ("r000000", 30.0, 0)])
    lane_changed_at = None
    with World(sc, 1, 0.1, tmp_path, demand=dem) as w:
        w.declare_columns(mode="str", cmd_accel="float")
        for _ in range(1000):
            f = w.frame
            if "r000000" in f.ids and "m000000" in f.ids:
                i, j = f.row("r000000"), f.row("m000000")
                target = f.s[j] - 3.0 * 32.99  # middle of the gap behind m000000
                a = 0.4 * (target - f.s[i]) + 1.5 * (32.99 - f.speed[i])
                w.set_accel("r000000", a, exact=True)
                w.annotate("r000000", mode="commanded", cmd_accel=float(a))
            ev = w.step()
            assert not ev.collisions
            f = w.frame
            if "r000000" in f.ids:
                st = w.states()["r000000"]
                if st.edge == "main_acc" and st.lane == 1 and lane_changed_at is None:
                    lane_changed_at = st.s
            elif lane_changed_at is not None:
                break
    assert lane_changed_at is not None and 0.0 <= lane_changed_at < sc.network.accel_lane_m
    t = pq.read_table(tmp_path / "trajectories.parquet").to_pydict()
    rows = [k for k, v in enumerate(t["vid"]) if v == "r000000"]
    modes = {t["mode"][k] for k in rows}
    assert modes == {"commanded", ""} or modes == {"commanded"}
    assert "main_down" in {t["edge"][k] for k in rows}


def _tight_merge(tmp_path, gate: bool):
    """A ramp car at 33 m/s reaches the merge point in the middle of a 2.4 s gap between two
    mainline cars at 33 m/s (~37 m each side: more than Gap_min = 2 s x its 15 m/s at control
    start, less than SUMO's secure gap of tau = 1.75 s x 33 m/s; departures timed so). Returns
    (s where it reached the through lane and whether it was then between the two cars, or None;
    the neighbours seen from the acceleration lane)."""
    sc = _scenario(lanes=1)
    dem = _demand([("m000000", 0.0, 0), ("m000001", 2.4, 0), ("r000000", 32.6, 0)])
    merged, seen = None, set()
    with World(sc, 1, 0.1, tmp_path, demand=dem, write_trajectories=False) as w:
        for _ in range(1000):
            f = w.frame
            if "r000000" in f.ids:
                w.set_accel("r000000", 1.5 * (32.99 - f.speed[f.row("r000000")]), exact=True)
                st = w.states()["r000000"]
                if st.edge == "main_acc" and st.lane == 0 and st.s > 5.0:
                    seen.add(w.left_neighbours("r000000"))
                    if gate:
                        w.merge_left("r000000")
            ev = w.step()
            assert not ev.collisions
            if "r000000" not in w.frame.ids:
                if merged is not None:
                    break
                continue
            sts = w.states()
            st = sts["r000000"]
            if merged is None and (st.edge, st.lane) in (("main_acc", 1), ("main_down", 0)):
                assert {"m000000", "m000001"} <= set(sts)  # both still on the road at the merge
                between = "m000001" in sts and sts["m000000"].s > st.s > sts["m000001"].s
                merged = (st.s, between)
    return merged, seen


def test_merge_left_executes_a_merge_sumo_s_lane_changer_refuses(tmp_path):
    # SUMO's own lane changer does not take the gap: the car merges behind both (the premise)
    merged, seen = _tight_merge(tmp_path / "sumo", gate=False)
    assert ("m000000", "m000001") in seen
    assert merged is not None and not merged[1]
    # merge_left: into the gap at once, between the two neighbours, without a collision
    merged, seen = _tight_merge(tmp_path / "gate", gate=True)
    assert seen == {("m000000", "m000001")}
    assert merged is not None and merged[1] and merged[0] < 15.0  # one step after the first call


def test_states_agree_with_libsumo_getters(tmp_path):
    sc = load_scenario("scenario1")
    with World(sc, 2, 0.1, tmp_path, duration_s=60.0, write_trajectories=False) as w:
        for _ in range(450):
            w.step()
        ls = w._ls
        states = w.states()
        assert list(states) == sorted(ls.vehicle.getIDList())
        for vid, st in states.items():
            x, y = ls.vehicle.getPosition(vid)
            assert (st.x, st.y) == pytest.approx((x, y))
            assert st.speed == pytest.approx(ls.vehicle.getSpeed(vid))
            assert st.edge == ls.vehicle.getRoadID(vid) and st.lane == ls.vehicle.getLaneIndex(vid)
            assert st.s == pytest.approx(w.network.path_coordinate(st.edge, ls.vehicle.getLanePosition(vid)))
            assert st.heading == pytest.approx(np.radians(ls.vehicle.getAngle(vid)))
            lid, d = ls.vehicle.getLeader(vid, 200.0) or ("", -1.0)
            if lid:
                assert st.leader_id == lid and st.leader_gap == pytest.approx(d + sc.vehicle.min_gap_m)
                assert st.leader_speed == pytest.approx(ls.vehicle.getSpeed(lid))
            else:
                assert st.leader_id is None and st.leader_gap == -1.0


def test_one_world_per_process(tmp_path):
    sc = _scenario()
    with World(sc, 1, 0.1, tmp_path / "a", demand=_demand([("m000000", 0.0, 0)]), write_trajectories=False):
        with pytest.raises(RuntimeError):
            World(sc, 1, 0.1, tmp_path / "b")


def test_libsumo_pyarrow_warning_stays_off_stdout():
    code = "from sim_harness.sumo import import_libsumo; import_libsumo(); print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout == "ok\n"
