"""Metrics against SUMO's own tripinfo and against the truth file read back with pyarrow."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pyarrow.parquet as pq
import pytest
from gap_min_oracle import gap_min_masks

from rsu import fuel as fuel_mod
from sim_harness.runner import run_scenario
from sim_harness.scenario import load_scenario


@pytest.fixture(scope="module")
def run120(tmp_path_factory):
    out = tmp_path_factory.mktemp("m120")
    summary = run_scenario(load_scenario("scenario1"), "no_control", 3, out, duration_s=120.0, progress=False)
    return out, summary


def test_completed_trips_match_tripinfo(run120):
    out, summary = run120
    own = {}
    with open(out / "vehicles.csv") as fh:
        header = fh.readline().strip().split(",")
        for line in fh:
            row = dict(zip(header, line.strip().split(",")))
            own[row["vid"]] = row
    trips = [t for t in ET.parse(out / "tripinfo.xml").getroot().iter("tripinfo") if float(t.get("arrival")) >= 0]
    assert len(trips) > 20
    d_sumo = d_own = t_sumo = t_own = 0.0
    for t in trips:
        row = own[t.get("id")]
        assert row["completed"] == "1"
        assert float(row["distance_m"]) == pytest.approx(float(t.get("routeLength")), abs=0.05)
        assert float(row["time_s"]) == pytest.approx(float(t.get("duration")), abs=1e-6)
        d_sumo += float(t.get("routeLength"))
        t_sumo += float(t.get("duration"))
        d_own += float(row["distance_m"])
        t_own += float(row["time_s"])
        # SUMO's fuel second opinion: our per-step sum vs its emissions device (mg)
        em = t.find("emissions")
        assert float(row["fuel_sumo_mg"]) == pytest.approx(float(em.get("fuel_abs")), rel=0.02)
    cc = summary["cross_check"]
    assert cc["completed_trips"] == len(trips)
    assert cc["vmt_mi_project"] == pytest.approx(d_sumo / 1609.344, rel=1e-6)
    assert cc["vht_h_project"] == pytest.approx(t_sumo / 3600.0, rel=1e-6)


def test_totals_match_the_truth_file(run120):
    """VMT/VHT/fuel of every vehicle, recomputed from trajectories.parquet (all vehicles,
    including those still in the network at the end); VHT also against SUMO's own durations, the
    trips still on the road at the end included (a step short each, before)."""
    out, summary = run120
    t = pq.read_table(out / "trajectories.parquet")
    vid = np.asarray(t.column("vid").to_pylist())
    s = t.column("s").to_numpy()
    v = t.column("speed").to_numpy()
    a = t.column("accel").to_numpy()
    arrived = {tr.get("id") for tr in ET.parse(out / "tripinfo.xml").getroot().iter("tripinfo") if float(tr.get("arrival")) >= 0}
    s_end = 300.0 + 700.0
    dist = time = fuel = 0.0
    dt = 0.1
    for name in np.unique(vid):
        k = np.flatnonzero(vid == name)
        d = s[k[-1]] - s[k[0]]
        tm = k.size * dt  # a step per row: the first one is its insertion step
        f = float(np.sum(fuel_mod.fuel_rate(v[k[1:]], a[k[1:]]))) * dt
        if name in arrived:  # the step in which it left: rest of the route at its last rate
            d += s_end - s[k[-1]]
            f += float(fuel_mod.fuel_rate(v[k[-1]], a[k[-1]])) * dt
        dist += d
        time += tm
        fuel += f
    m = summary["metrics"]["overall"]
    assert m["vmt_mi"] == pytest.approx(dist / 1609.344, rel=1e-9)
    assert m["vht_h"] == pytest.approx(time / 3600.0, rel=1e-9)
    trips = list(ET.parse(out / "tripinfo.xml").getroot().iter("tripinfo"))
    assert len(trips) == np.unique(vid).size > len(arrived)  # unfinished trips are in it too
    assert m["vht_h"] == pytest.approx(sum(float(tr.get("duration")) for tr in trips) / 3600.0, rel=1e-9)
    assert m["fuel_gal"] == pytest.approx(fuel / 3785.411784, rel=1e-9)
    assert m["mobility_mph"] == pytest.approx(m["vmt_mi"] / m["vht_h"])
    assert m["fuel_mpg"] == pytest.approx(m["vmt_mi"] / m["fuel_gal"])
    for key in ("vmt_mi", "vht_h", "fuel_gal", "vehicles"):
        assert summary["metrics"]["mainline"][key] + summary["metrics"]["ramp"][key] == pytest.approx(m[key])


def test_min_gap_from_truth(run120):
    """min gap recomputed from positions: same lane, consecutive vehicles, bumper to bumper."""
    out, summary = run120
    t = pq.read_table(out / "trajectories.parquet", columns=["step", "edge", "lane", "s"]).to_pydict()
    by = {}
    for st, e, ln, s in zip(t["step"], t["edge"], t["lane"], t["s"]):
        by.setdefault((st, e, ln), []).append(s)
    gmin = min((b - a - 5.0 for ss in by.values() for a, b in zip(sorted(ss), sorted(ss)[1:])), default=np.inf)
    # SUMO's leader search also looks across lane/edge boundaries, so its minimum can only be lower
    assert summary["safety"]["min_gap_m"] <= gmin + 1e-6
    assert summary["safety"]["min_gap_m"] >= 0.0
    assert summary["safety"]["collisions"] == 0


def _ramp_crossings(out) -> np.ndarray:
    """First time each ramp vehicle is at s >= 0, read back from the truth file."""
    t = pq.read_table(out / "trajectories.parquet", columns=["t", "vid", "origin", "s"]).to_pandas()
    r = t[(t.origin == "ramp") & (t.s >= 0.0)]
    return r.groupby("vid").t.min().to_numpy()


def test_inflow_by_phase_counts_merges_and_the_meter_keeps_its_rate(tmp_path):
    # ramp_metering releases one car per green at q_suggested: the achieved inflow must follow it
    sc = load_scenario("scenario1")
    s = run_scenario(sc, "ramp_metering", 2, tmp_path, progress=False)
    rows = s["ramp"]["inflow_by_phase"]
    assert [(r["t0"], r["t1"]) for r in rows] == [(0.0, 600.0), (600.0, 1200.0)]
    cross = _ramp_crossings(tmp_path)
    for r, ph in zip(rows, sc.phases, strict=True):
        n = np.count_nonzero((cross >= r["t0"]) & (cross < r["t1"]))
        assert r["achieved_veh_h"] == pytest.approx(n * 3600.0 / 600.0)
        assert r["q_suggested_veh_h"] == pytest.approx(sc.q_suggested(r["t0"] + 300.0))
        assert r["ramp_demand_veh_h"] == ph.ramp_pcu_h
        # travel from the meter to the merge shifts a phase's count by at most a vehicle or two
        assert abs(n - r["q_suggested_veh_h"] * 600.0 / 3600.0) <= 2


def _controlled_gap_oracle(t, modes: tuple[str, ...], k: float):
    """(seconds below Gap_min under control, inherited episodes, violation mask) from the truth file."""
    viol, began = gap_min_masks(t, modes, k)
    return round(float(viol.sum()) * 0.1, 6), int((viol & began).sum()), viol


@pytest.mark.parametrize("seed, link", [
    (2, {f"{ln}_{k}": v for ln in ("uplink", "downlink") for k, v in (("loss", "bernoulli"), ("loss_rate", 0.3))}),
    # every command arrives stale: fallback all along (slow: ~45 s, the RSU re-solves as its plan is never followed)
    pytest.param(1, {"downlink_latency_ms": 400.0}, marks=pytest.mark.slow),
], ids=["lossy-flickering", "stale-all-along"])
def test_gap_min_under_control_keeps_v_i0_through_fallback_steps(tmp_path, seed, link):
    """Control (and v_i0, Section II-A) runs from the first commanded or fallback step until release:
    a fallback step for want of a fresh command is inside it. Oracle: the rule recomputed from the
    truth file with pandas; the old rule (commanded steps only) must give something else here."""
    sc = load_scenario("scenario1").with_duration(120.0, scale=True)
    s = run_scenario(sc, "optimal_control_inproc", seed, tmp_path, options=link, progress=False)
    t = pq.read_table(tmp_path / "trajectories.parquet",
                      columns=["step", "vid", "speed", "leader_gap", "mode"]).to_pandas().sort_values(["vid", "step"])
    k = sc.safety.gap_min_headway_s
    secs, inherited, viol = _controlled_gap_oracle(t, ("commanded", "fallback"), k)
    sf = s["safety"]
    assert round(sf["gap_violation_controlled_s"], 6) == secs and sf["gap_inherited_controlled"] == inherited
    old_secs, old_inherited, *_ = _controlled_gap_oracle(t, ("commanded",), k)
    assert (old_secs, old_inherited) != (secs, inherited)  # the run tells the two rules apart
    if "downlink_latency_ms" in link:
        assert secs > 0 and (viol & t["mode"].eq("fallback")).any() and not t["mode"].eq("commanded").any()
    else:  # flickers between commanded and fallback
        assert (t["mode"].eq("commanded") & t.groupby("vid")["mode"].shift(1).eq("fallback")).sum() > 20
