"""Scenario files (Table I), validation errors, the regulated-rate rule, config round trip."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import pytest

from messages.errors import UserError
from sim_harness import tomlw
from sim_harness.scenario import load_scenario, scenario_from_dict, suggested_rate

# Table I of the paper: (mainline pcu/h/ln, ramp pcu/h) per 600 s phase
TABLE_I = {"scenario1": [(1600, 500), (1200, 300)], "scenario2": [(1600, 300), (1200, 500)]}


@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_builtin_scenarios_follow_table_i(name):
    sc = load_scenario(name)
    assert [(p.main_pcu_h_ln, p.ramp_pcu_h) for p in sc.phases] == TABLE_I[name]
    assert [p.duration_s for p in sc.phases] == [600.0, 600.0]
    assert sc.vehicle.desired_speed_mps == pytest.approx(73.8 * 0.44704, abs=0.01)
    assert sc.demand.ramp_depart_speed_mps == pytest.approx(33.5 * 0.44704, abs=0.01)
    assert sc.network.ramp_speed_mps == pytest.approx(33.5 * 0.44704, abs=0.01)
    assert sc.vehicle.accel_mps2 == pytest.approx(8.2 * 0.3048, abs=0.001)
    assert sc.vehicle.decel_mps2 == pytest.approx(9.8 * 0.3048, abs=0.001)


def test_suggested_rate_rule():
    # capacity 1800 - mainline flow, not below the meter minimum, not above the ramp demand
    assert suggested_rate(1600, 500, 1800, 240, 900) == 240
    assert suggested_rate(1200, 300, 1800, 240, 900) == 300
    assert suggested_rate(1200, 800, 1800, 240, 900) == 600
    assert suggested_rate(0, 2000, 1800, 240, 900) == 900
    assert suggested_rate(1700, 100, 1800, 240, 900) == 100
    sc = load_scenario("scenario2")
    assert sc.q_suggested(10.0) == 240 and sc.q_suggested(700.0) == 500 and sc.q_suggested(1300.0) == 0


def _base():
    return {"phases": [{"duration_s": 60.0, "main_pcu_h_ln": 1000.0, "ramp_pcu_h": 200.0}]}


@pytest.mark.parametrize("patch,field", [
    ({"phases": []}, "phases"),
    ({"phases": [{"duration_s": -1.0, "main_pcu_h_ln": 1.0, "ramp_pcu_h": 1.0}]}, "phases[0].duration_s"),
    ({"phases": [{"duration_s": 60.0, "main_pcu_h_ln": "lots", "ramp_pcu_h": 1.0}]}, "phases[0].main_pcu_h_ln"),
    ({"phases": [{"duration_s": 60.0, "ramp_pcu_h": 1.0}]}, "phases[0].main_pcu_h_ln"),
    ({"phases": [{"duration_s": 60.0, "main_pcu_h_ln": 1.0, "ramp_pcu_h": 1.0, "trucks": 3}]}, "phases[0].trucks"),
    ({"network": {"main_lanes": 0}}, "network.main_lanes"),
    ({"network": {"lanes": 2}}, "network.lanes"),
    ({"vehicle": {"car_follow_model": "Wiedemann"}}, "vehicle.car_follow_model"),
    ({"zones": {"ramp_buffer": [-100.0, -500.0]}}, "zones.ramp_buffer"),
    ({"zones": {"merging_area": [0.0]}}, "zones.merging_area"),
    # the RSU's merging area is [0, length] (it passed, and the RSU placed the lane end 50 m short)
    ({"zones": {"merging_area": [50.0, 350.0]}}, "zones.merging_area"),
    ({"metering": {"min_rate_veh_h": 0.0}}, "metering.min_rate_veh_h"),
    ({"demand": {"min_headway_s": True}}, "demand.min_headway_s"),
    ({"colour": "red"}, "colour"),
    # accepted once, then refused by the codec (a BSM's J2735 size) or by SUMO (depart > maxSpeed)
    ({"vehicle": {"length_m": 45.0}}, "vehicle.length_m"),
    ({"vehicle": {"width_m": 11.0}}, "vehicle.width_m"),
    ({"vehicle": {"desired_speed_mps": 20.0}}, "demand.main_depart_speed_mps"),
])
def test_malformed_fields_name_the_field(patch, field):
    data = {**_base(), **patch}
    with pytest.raises(UserError) as exc:
        scenario_from_dict(data)
    assert exc.value.field == field
    assert "\n" not in str(exc.value)


def test_bad_files(tmp_path):
    with pytest.raises(UserError) as exc:
        load_scenario("scenario9")
    assert exc.value.field == "--scenario" and "scenario1" in exc.value.expected
    bad = tmp_path / "bad.toml"
    bad.write_text("[[phases]\nduration_s = 1\n")
    with pytest.raises(UserError) as exc:
        load_scenario(str(bad))
    assert "valid TOML" in str(exc.value)
    typo = tmp_path / "typo.toml"
    typo.write_text("[[phases]]\nduration_s = 60.0\nmain_pcu_h_ln = -3.0\nramp_pcu_h = 1.0\n")
    with pytest.raises(UserError) as exc:
        load_scenario(str(typo))
    assert exc.value.field.endswith("phases[0].main_pcu_h_ln")


def test_resolved_config_round_trips_through_tomllib():
    sc = load_scenario("scenario1")
    text = tomlw.dumps({"scenario": sc.to_dict()})
    back = scenario_from_dict(tomllib.loads(text)["scenario"], source=sc.source)
    assert back == sc


def test_duration_truncate_or_scale():
    sc = load_scenario("scenario1")
    assert sc.with_duration(120.0) is sc
    scaled = sc.with_duration(120.0, scale=True)
    assert [p.duration_s for p in scaled.phases] == [60.0, 60.0]
    assert scaled.q_main_ln(59.0) == 1600 and scaled.q_main_ln(61.0) == 1200
    assert replace(scaled, phases=sc.phases) == sc
