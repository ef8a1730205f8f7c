"""The study's statistics and critical-value logic on known data (no simulation).

Oracles: textbook Student-t values, scipy.stats' own one-sample t test interval, and synthetic
runs whose critical values are known by construction.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst
from scipy import stats

from sim_harness.study import aggregate, build_rows, critical_values, mean_ci, parse_study, plan


def test_mean_ci_textbook():
    # x = 1..5: mean 3, s = sqrt(2.5), t_{0.975, 4} = 2.7764 (any t table): half = 2.7764 * 1.5811 / sqrt(5)
    m, lo, hi, n = mean_ci([1, 2, 3, 4, 5])
    assert n == 5 and m == 3.0
    assert hi - m == pytest.approx(2.7764 * math.sqrt(2.5) / math.sqrt(5), abs=1e-3)
    assert m - lo == pytest.approx(hi - m)


def test_mean_ci_matches_scipy_ttest_interval():
    x = [61.2, 58.4, 63.9, 60.1, 59.7, 62.5, 57.8]
    ci = stats.ttest_1samp(x, 0.0).confidence_interval(0.95)
    m, lo, hi, n = mean_ci(x)
    assert (lo, hi) == pytest.approx((ci.low, ci.high), rel=1e-12)
    assert m == pytest.approx(np.mean(x))
    ci90 = stats.ttest_1samp(x, 0.0).confidence_interval(0.90)
    assert mean_ci(x, 0.90)[1:3] == pytest.approx((ci90.low, ci90.high), rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(hst.lists(hst.floats(-1e6, 1e6, allow_nan=False), min_size=2, max_size=30))
def test_mean_ci_property_vs_scipy(x):
    m, lo, hi, n = mean_ci(x)
    a = np.asarray(x)
    sem = stats.sem(a)
    if sem == 0:
        assert lo == hi == pytest.approx(m)
        return
    want = stats.t.interval(0.95, len(a) - 1, loc=a.mean(), scale=sem)
    assert (lo, hi) == pytest.approx(want, rel=1e-9, abs=1e-9)


def test_mean_ci_edges():
    m, lo, hi, n = mean_ci([4.0])
    assert (m, n) == (4.0, 1) and math.isnan(lo) and math.isnan(hi)
    m, lo, hi, n = mean_ci([None, float("nan"), 2.0, 4.0])
    assert n == 2 and m == 3.0 and hi - m == pytest.approx(stats.t.ppf(0.975, 1) * math.sqrt(2) / math.sqrt(2))
    assert mean_ci([])[3] == 0 and math.isnan(mean_ci([])[0])
    assert mean_ci([5, 5, 5])[1:3] == (5.0, 5.0)


# ----------------------------------------------------------------------------- synthetic study

STUDY = """
[study]
name = "syn"
scenario = "scenario1"
duration_s = 30
seeds = [1, 2]
strategies = ["optimal_control", "no_control"]
[sweep]
latency_ms = [0, 100, 200]
fallback = [true, false]
"""

# (latency, fallback, seed) -> (mobility, mpg, gap_violations_controlled, collisions); ideal runs: 60 mph and
# 30 mpg (seed 1), 50 mph and 25 mpg (seed 2). The rule: Gap_min or a collision in ANY seed; MEAN mobility or
# mpg across seeds more than 5 % below the mean of the same seeds' ideal runs (here 55 mph, 27.5 mpg).
IDEAL = {1: (60.0, 30.0), 2: (50.0, 25.0)}
DESIGN = {
    (100.0, True, 1): (56.5, 30.0, 0, 0), (100.0, True, 2): (50.0, 25.0, 0, 0),  # seed 1 -5.8 %, mean -3.2 %: no
    (200.0, True, 1): (57.5, 29.0, 0, 0), (200.0, True, 2): (46.5, 23.0, 0, 0),  # mean -5.5 % mobility, -5.5 % mpg
    (100.0, False, 1): (60.0, 30.0, 0, 0), (100.0, False, 2): (50.0, 25.0, 1, 0),  # Gap_min at 100 (seed 2)
    (200.0, False, 1): (59.0, 30.0, 2, 1), (200.0, False, 2): (50.0, 25.0, 0, 0),  # collision at 200
}


def _summary(mob, mpg, gvc, col, *, v2x=True):
    s = {"metrics": {g: {"mobility_mph": mob, "fuel_mpg": mpg, "vmt_mi": 10.0, "vht_h": 10.0 / mob}
                     for g in ("overall", "mainline", "ramp")},
         "safety": {"collisions": col, "gap_violations": gvc, "gap_violations_controlled": gvc, "min_gap_m": 3.0,
                    "min_time_headway_s": 1.2, "ttc_events": 0},
         "run": {"partial": False, "wall_s": 1.0}}
    if v2x:
        s["v2x"] = {"bsm_sent": 200, "bsm_delivered": 150, "cmd_sent": 40, "cmd_delivered": 30, "cmd_late": 2,
                    "cmd_age_p50_ms": 10.0, "cmd_age_p99_ms": 20.0, "aoi_p50_ms": 5.0, "aoi_p99_ms": 9.0}
        s["control"] = {"commanded_steps": 60, "fallback_steps": 30, "autonomous_steps": 10,
                        "compute_ms": {"n": 100, "p50": 1.0, "p99": 40.0, "max": 150.0, "over_period": 3}}
    return s


def _make(tmp_path, ideal_gap=0, text=STUDY):
    """The synthetic study's plan and rows; ideal_gap: Gap_min violations of seed 2's ideal runs."""
    p = tmp_path / "syn.toml"
    p.write_text(text)
    st = parse_study(text, p)
    runs = plan(st)
    out = tmp_path / "out"
    status = {}
    for r in runs:
        d = out / "runs" / r.label
        d.mkdir(parents=True)
        if r.strategy == "no_control":
            s = _summary(70.0 + r.seed, 31.0, 0, 0, v2x=False)
        elif r.ideal:
            s = _summary(*IDEAL[r.seed], ideal_gap if r.seed == 2 else 0, 0)
        else:
            s = _summary(*DESIGN[(r.options["uplink_latency_ms"], r.options["fallback"], r.seed)])
        (d / "summary.json").write_text(json.dumps(s))
        status[r.key] = ("ok", "")
    return st, runs, build_rows(st, runs, status, out)


@pytest.fixture
def synthetic(tmp_path):
    return _make(tmp_path)


def test_rows_metrics_and_flags(synthetic):
    st, runs, rows = synthetic
    oc = [r for r in rows if r["strategy"] == "optimal_control"]
    assert len(oc) == 12 and len([r for r in rows if r["strategy"] == "no_control"]) == 2
    for r in oc:
        assert r["bsm_delivered_ratio"] == 0.75 and r["cmd_delivered_ratio"] == 0.75
        assert r["fallback_share"] == 0.3
        assert r["rsu_compute_p99_ms"] == 40.0 and r["rsu_over_period"] == 3
        ideal = IDEAL[r["seed"]][0]
        assert r["mobility_vs_ideal_pct"] == pytest.approx(100 * (r["mobility_mph"] - ideal) / ideal)
    nc = [r for r in rows if r["strategy"] == "no_control"]
    assert all(r["cmd_age_p50_ms"] is None and r["fallback_share"] is None and r["uplink_latency_ms"] is None
               and r["rsu_over_period"] is None for r in nc)
    one = next(r for r in oc if r["latency_ms"] == 100 and r["fallback"] and r["seed"] == 1)  # this run alone
    assert one["crit_mobility"] and not one["crit_fuel"] and one["crit_any"]


def test_critical_values_known_by_construction(synthetic):
    st, runs, rows = synthetic
    crit = {c["fallback"]: c for c in critical_values(st, runs, rows)}
    assert set(crit) == {True, False}
    on, off = crit[True], crit[False]
    assert on["axis"] == "latency_ms" and on["tested"] == "0, 100, 200"
    # brute force from the design table: the first latency whose seed mean is > 5 % below the ideal runs' mean
    for i, met in ((0, "mobility"), (1, "fuel")):
        ref = np.mean([IDEAL[sd][i] for sd in (1, 2)])
        bad = [lat for lat in (100.0, 200.0) if np.mean([DESIGN[(lat, True, sd)][i] for sd in (1, 2)]) < 0.95 * ref]
        assert on[f"first_{met}"] == bad[0] == 200.0
    # 100 ms: seed 1 alone is 5.8 % worse, but the mean is not: not critical there
    assert on["critical"] == 200 and on["first_mobility"] == 200 and on["first_fuel"] == 200
    assert on["first_gap"] is None and on["first_collision"] is None
    assert on["trigger"] == "mean mobility -5.5 % vs ideal (2 seeds); mean fuel -5.5 % vs ideal (2 seeds)"
    assert off["critical"] == 100 and off["first_gap"] == 100 and off["first_collision"] == 200
    assert off["first_gap_excess"] == 100 and off["first_mobility"] is None
    assert off["trigger"] == "Gap_min violated (1/2 seeds)"


def test_critical_not_reached_and_failed_seed_dropped(synthetic, tmp_path):
    st, runs, _ = synthetic
    # seed 2's run at 200 ms with fallback on failed: the means are over seed 1 alone (-4.2 % mobility, -3.3 % mpg)
    bad = {r.key for r in runs if r.strategy == "optimal_control" and not r.ideal and r.seed == 2
           and r.options["uplink_latency_ms"] == 200.0 and r.options["fallback"]}
    status = {r.key: ("failed", "boom") if r.key in bad else ("ok", "") for r in runs}
    rows = build_rows(st, runs, status, tmp_path / "out")
    on = next(c for c in critical_values(st, runs, rows) if c["fallback"])
    assert on["critical"] is None and on["unfinished_runs"] == 1 and on["trigger"] == ""
    from sim_harness.study import _crit_text

    assert _crit_text(on) == "not reached within the sweep (tested up to 200 ms; 1 run(s) of this series failed or not run)"


def test_a_series_whose_runs_all_failed_is_not_called_tested(synthetic, tmp_path):
    """Every run of the fallback-on series failed: it has no tested value, and the text says why
    rather than "not reached within the sweep"."""
    st, runs, _ = synthetic
    bad = {r.key for r in runs if r.strategy == "optimal_control" and r.options["fallback"]}
    status = {r.key: ("failed", "boom") if r.key in bad else ("ok", "") for r in runs}
    rows = build_rows(st, runs, status, tmp_path / "out")
    on = next(c for c in critical_values(st, runs, rows) if c["fallback"])
    n = sum(1 for r in runs if r.key in bad and not r.ideal)
    assert on["tested"] == "" and on["tested_max"] is None and on["critical"] is None
    from sim_harness.study import _crit_text

    assert _crit_text(on).startswith("not tested: no run of this series finished (")
    off = next(c for c in critical_values(st, runs, rows) if not c["fallback"])
    assert off["tested"] == "0, 100, 200" and n > 0


def test_aggregate_matches_scipy_per_configuration(synthetic):
    st, runs, rows = synthetic
    aggs = aggregate(rows)
    assert len(aggs) == 1 + 6  # no_control, and 3 latencies x 2 fallback settings
    for a in aggs:
        members = [r for r in rows if r["strategy"] == a["strategy"] and r["uplink_latency_ms"] == a["uplink_latency_ms"]
                   and r["fallback"] == a["fallback"]]
        x = np.array([r["mobility_mph"] for r in members])
        assert a["n_seeds"] == len(members) == 2
        assert a["mobility_mph_mean"] == pytest.approx(x.mean())
        if np.ptp(x) > 0:
            lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
            assert (a["mobility_mph_ci_low"], a["mobility_mph_ci_high"]) == pytest.approx((lo, hi))
    nc = next(a for a in aggs if a["strategy"] == "no_control")
    assert nc["mobility_mph_mean"] == 71.5 and nc["config"] == "(no radio link)"
    assert nc["cmd_age_p50_ms_n"] == 0 and nc["cmd_age_p50_ms_mean"] is None


def test_failed_ideal_leaves_relative_criteria_unknown(synthetic, tmp_path):
    st, runs, _ = synthetic
    out = tmp_path / "out"
    status = {r.key: ("failed", "boom") if r.ideal else ("ok", "") for r in runs}
    rows = build_rows(st, runs, status, out)
    for r in rows:
        if r["strategy"] == "optimal_control" and not r["ideal"]:
            assert r["mobility_vs_ideal_pct"] is None and r["crit_mobility"] is None
            assert r["crit_gap"] is not None
    assert all(r["status"] == "failed" and r["error"] == "boom" for r in rows if r["ideal"])


def test_mixed_code_versions_are_reported(synthetic):
    from sim_harness.study import _mixed_code, code_fingerprint

    st, runs, rows = synthetic
    same = [{**r, "code": code_fingerprint()} for r in rows]
    assert _mixed_code(same) == []
    mixed = [{**r, "code": "0ld" if i % 2 else code_fingerprint()} for i, r in enumerate(rows)]
    (line,) = _mixed_code(mixed)
    assert "different code versions" in line and "7 with 0ld" in line and f"current: {code_fingerprint()}" in line


def test_critical_at_the_ideal_point_and_beyond_it(tmp_path):
    # seed 2's ideal runs already violate Gap_min once: the issue's rule trips at 0 ms for both settings
    st, runs, rows = _make(tmp_path, ideal_gap=1)
    crit = {c["fallback"]: c for c in critical_values(st, runs, rows)}
    from sim_harness.study import _crit_text

    for c in crit.values():
        assert c["critical"] == 0 and c["trigger"] == "Gap_min violated (1/2 seeds) -- already with ideal communication"
    # beyond the ideal run: fallback on -> the mean mobility/mpg rule at 200 ms; fallback off -> at 100 ms seed 2
    # has 1 violation like its ideal run (no excess), at 200 ms seed 1 has 2 violations and a collision (excess)
    on, off = crit[True], crit[False]
    assert on["critical_vs_ideal"] == 200 and on["trigger_vs_ideal"].startswith("mean mobility -5.5 % vs ideal")
    assert off["critical_vs_ideal"] == 200 and off["first_gap_excess"] == 200 and off["first_collision_excess"] == 200
    assert off["trigger_vs_ideal"] == "more Gap_min violations than ideal (1/2 seeds); more collisions than ideal (1/2 seeds)"
    assert _crit_text(off).startswith("**0 ms** (Gap_min violated (1/2 seeds) -- already with ideal communication); "
                                      "beyond what the ideal run already shows: **200 ms** (more Gap_min")


def test_a_one_point_sweep_is_compared_with_the_ideal_runs(tmp_path):
    # latency_ms = [200] alone: nothing to plot along, but its critical value is still stated
    st, runs, rows = _make(tmp_path, text=STUDY.replace("latency_ms = [0, 100, 200]", "latency_ms = [200]"))
    assert st.grids[0].axes == [] and st.grids[0].critical_axes == ["latency_ms"]
    crit = {c["fallback"]: c for c in critical_values(st, runs, rows)}
    assert set(crit) == {True, False}
    assert crit[True]["tested"] == "200" and crit[True]["critical"] == 200
    assert crit[True]["trigger"].startswith("mean mobility -5.5 % vs ideal (2 seeds)")
    assert crit[False]["critical"] == 200 and crit[False]["first_collision"] == 200
    # a one-point sweep at the ideal value itself states nothing
    (tmp_path / "zero").mkdir()
    st0, runs0, rows0 = _make(tmp_path / "zero", text=STUDY.replace("latency_ms = [0, 100, 200]", "latency_ms = [0]"))
    assert st0.grids[0].critical_axes == [] and critical_values(st0, runs0, rows0) == []
