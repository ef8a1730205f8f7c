"""`ecoramp study` end to end: real runs (SUMO + RSU + pooled agents over a real Zenoh router).

A tiny study (no_control + optimal_control at 0 and 200 ms one-way latency, 1 seed, 30 s) is
interrupted with SIGINT right after its first run finishes, then resumed. Checked: the first
run is not redone (journal and mtime), every output file exists, and results.parquet / .csv
agree with each run's own summary.json (read here directly, the oracle).
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[1]
TINY = """
[study]
name = "tiny"
scenario = "scenario1"
duration_s = 30
scale_phases = true
seeds = [1]
strategies = ["no_control", "optimal_control"]
workers = 1
[options]
placement = "pooled"
workers = 1
[sweep]
latency_ms = [0, 200]
"""


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim_harness.cli", "study", *args]


def _journal(out: Path) -> list[dict]:
    p = out / "journal.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    study = tmp / "tiny.toml"
    study.write_text(TINY)
    out = tmp / "out"
    p = subprocess.Popen(_cmd(str(study), "--out", str(out), "--no-progress"), cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(e["event"] == "ok" for e in _journal(out)):
        assert p.poll() is None, p.communicate()
        time.sleep(0.1)
    first = next(e for e in _journal(out) if e["event"] == "ok")
    p.send_signal(signal.SIGINT)
    _, err1 = p.communicate(timeout=60)
    rc1 = p.returncode
    first_dir = out / "runs" / first["run"]
    mtime = os.stat(first_dir / "summary.json").st_mtime_ns
    after_interrupt = pq.read_table(out / "results.parquet").to_pylist()
    r2 = subprocess.run(_cmd(str(study), "--out", str(out), "--resume", "--no-progress"), cwd=ROOT,
                        capture_output=True, text=True, timeout=240)
    return {"out": out, "rc1": rc1, "err1": err1, "first": first, "mtime": mtime, "r2": r2,
            "after_interrupt": after_interrupt}


def test_interrupt_then_resume_does_not_redo_the_first_run(resumed):
    out, first = resumed["out"], resumed["first"]
    assert resumed["rc1"] == 130, resumed["err1"]
    assert "--resume" in resumed["err1"]
    st = {r["key"]: r["status"] for r in resumed["after_interrupt"]}
    assert st[first["key"]] == "ok" and sorted(st.values()) == ["ok", "pending", "pending"]
    assert resumed["r2"].returncode == 0, resumed["r2"].stderr
    j = _journal(out)
    starts = [e["key"] for e in j if e["event"] == "start"]
    assert starts.count(first["key"]) == 1
    assert any(e["event"] == "skipped" and e["key"] == first["key"] for e in j)
    assert os.stat(out / "runs" / first["run"] / "summary.json").st_mtime_ns == resumed["mtime"]
    ok = [e["key"] for e in j if e["event"] == "ok"]
    assert sorted(ok) == sorted(set(ok)) and len(ok) == 3
    assert all(e["rc"] == 0 for e in j if e["event"] == "ok"), j  # every worker exited cleanly


def test_every_output_file(resumed):
    out = resumed["out"]
    for name in ("study.toml", "study.json", "journal.jsonl", "results.parquet", "results.csv", "aggregate.parquet",
                 "aggregate.csv", "critical.parquet", "critical.csv", "report.md"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    pngs = sorted((out / "plots").glob("*.png"))
    names = {p.name for p in pngs}
    for met in ("mobility_mph", "fuel_mpg", "gap_violations_controlled", "collisions", "min_time_headway_s",
                "cmd_age_p50_ms", "cmd_age_p99_ms", "aoi_p99_ms", "bsm_delivered_ratio", "cmd_delivered_ratio",
                "fallback_share"):
        assert f"scenario1__sweep__{met}__vs_latency_ms.png" in names
    import matplotlib.image as mpimg

    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 300
    report = (out / "report.md").read_text()
    assert "**Critical latency with fallback** (scenario1, optimal_control, sweep `sweep` along latency_ms)" in report
    assert "3 finished, 0 failed" in report
    assert "![scenario1__sweep__overview__vs_latency_ms](plots/scenario1__sweep__overview__vs_latency_ms.png)" in report


def test_report_aggregate_table_has_each_value_under_its_header(resumed):
    """Each cell of report.md's Aggregate table sits under its own header, with the mean that
    aggregate.csv has for that metric (the headers once missed two metrics and shifted the rest)."""
    out = resumed["out"]
    with open(out / "aggregate.csv", newline="") as fh:
        agg = {(r["scenario"], r["strategy"], r["config"]): r for r in csv.DictReader(fh)}
    lines = (out / "report.md").read_text().split("## Aggregate", 1)[1].splitlines()
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines if ln.startswith("| ")]
    head, body = rows[0], rows[1:]
    assert body and all(len(r) == len(head) for r in body), (head, body)
    percent = {"fallback share": "fallback_share", "BSM delivered": "bsm_delivered_ratio",
               "cmd delivered": "cmd_delivered_ratio"}
    plain = {"mobility mph": "mobility_mph", "mpg": "fuel_mpg", "min headway s": "min_time_headway_s",
             "Gap_min s (zones)": "gap_violation_s", "Gap_min s (ctrl)": "gap_violation_controlled_s",
             "collisions": "collisions", "cmd age p99 ms": "cmd_age_p99_ms"}
    assert set(percent) | set(plain) <= set(head)
    for r in body:
        cell = dict(zip(head, r))
        a = agg[(cell["scenario"], cell["strategy"], cell["configuration"])]
        for h, met in {**percent, **plain}.items():
            want = a[f"{met}_mean"]
            if want == "":
                assert cell[h] == "n/a", (h, cell[h])
                continue
            got = float(cell[h].split()[0]) / (100.0 if h in percent else 1.0)
            assert got == pytest.approx(float(want), abs=0.051 if h in percent or "ms" in h else 0.0051), (h, cell[h], want)


def test_results_agree_with_each_runs_summary(resumed):
    out = resumed["out"]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    with open(out / "results.csv", newline="") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(rows) == len(csv_rows) == 3
    assert [r["key"] for r in rows] == [r["key"] for r in csv_rows]
    for row, crow in zip(rows, csv_rows):
        assert row["status"] == "ok"
        s = json.loads((out / row["run_dir"] / "summary.json").read_text())
        assert s["run"]["partial"] is False and s["run"]["strategy"] == row["strategy"]
        m = s["metrics"]["overall"]
        assert row["mobility_mph"] == m["mobility_mph"] and row["fuel_mpg"] == m["fuel_mpg"]
        assert float(crow["mobility_mph"]) == pytest.approx(m["mobility_mph"], rel=1e-12)
        assert row["collisions"] == s["safety"]["collisions"]
        assert row["gap_violations_controlled"] == s["safety"]["gap_violations_controlled"]
        assert row["min_time_headway_s"] == s["safety"]["min_time_headway_s"]
        if row["strategy"] == "no_control":
            assert row["cmd_age_p50_ms"] is None and crow["cmd_age_p50_ms"] == ""
            continue
        v, c = s["v2x"], s["control"]
        assert row["bsm_delivered_ratio"] == pytest.approx(v["bsm_delivered"] / v["bsm_sent"])
        assert row["cmd_delivered_ratio"] == pytest.approx(v["cmd_delivered"] / v["cmd_sent"])
        steps = c["commanded_steps"] + c["fallback_steps"] + c["autonomous_steps"]
        assert row["fallback_share"] == pytest.approx(c["fallback_steps"] / steps)
        assert (row["cmd_age_p99_ms"], row["aoi_p50_ms"]) == (v["cmd_age_p99_ms"], v["aoi_p50_ms"])
        assert (row["rsu_compute_p99_ms"], row["rsu_over_period"]) == (c["compute_ms"]["p99"], c["compute_ms"]["over_period"])
        # the impairment reached the run: 200 ms one-way -> every applied command is >= 200 ms old
        lat = v["impairment"]["downlink"]["latency_s"] * 1000.0
        assert lat == row["latency_ms"]
        assert row["cmd_age_p50_ms"] >= lat - 1e-6 and row["aoi_p50_ms"] >= v["impairment"]["uplink"]["latency_s"] * 1000 - 1e-6
        if lat == 0:
            assert row["ideal"] and row["mobility_vs_ideal_pct"] == 0.0
        else:
            ideal = next(r for r in rows if r["key"] == row["ideal_key"])
            want = 100 * (m["mobility_mph"] - ideal["mobility_mph"]) / ideal["mobility_mph"]
            assert row["mobility_vs_ideal_pct"] == pytest.approx(want)
    codes = {r["code"] for r in rows}  # the source fingerprint each run was launched with
    assert len(codes) == 1 and re.fullmatch(r"[0-9a-f]{12}", codes.pop())
    agg = pq.read_table(out / "aggregate.parquet").to_pylist()
    assert len(agg) == 3 and all(a["n_seeds"] == 1 and a["mobility_mph_ci_low"] is None for a in agg)


def test_critical_latency_agrees_with_the_summaries(resumed):
    # oracle: the rule applied to each run's own summary.json (1 seed: the mean is the run)
    out = resumed["out"]
    by_lat = {}
    for d in (out / "runs").iterdir():
        s = json.loads((d / "summary.json").read_text())
        if s["run"]["strategy"] == "optimal_control":
            by_lat[s["v2x"]["impairment"]["downlink"]["latency_s"] * 1000.0] = s
    ideal = by_lat[0.0]["metrics"]["overall"]

    def trips(s):
        m, sf = s["metrics"]["overall"], s["safety"]
        return (sf["gap_violations_controlled"] > 0 or sf["collisions"] > 0
                or m["mobility_mph"] < 0.95 * ideal["mobility_mph"] or m["fuel_mpg"] < 0.95 * ideal["fuel_mpg"])

    want = next((lat for lat in sorted(by_lat) if trips(by_lat[lat])), None)
    (c,) = pq.read_table(out / "critical.parquet").to_pylist()
    assert (c["axis"], c["tested"], c["fallback"]) == ("latency_ms", "0, 200", True)
    assert c["critical"] == want
    report = (out / "report.md").read_text()
    line = next(ln for ln in report.splitlines() if ln.startswith("- **Critical latency with fallback**"))
    assert ("not reached within the sweep" in line) == (want is None)


def test_a_crashed_run_is_recorded_and_the_rest_go_on(tmp_path):
    # optimal_control's pool worker exits at once: a real failure inside the run (a bad option value, such as
    # a missing Zenoh config file, is rejected before any run starts)
    study = tmp_path / "crash.toml"
    dead_worker = f"{sys.executable} -c pass"
    study.write_text(TINY.replace("[options]", f'[options]\npool_cmd = "{dead_worker}"')
                     .replace("latency_ms = [0, 200]", "latency_ms = [0]").replace("duration_s = 30", "duration_s = 5"))
    out = tmp_path / "out"
    r = subprocess.run(_cmd(str(study), "--out", str(out), "--no-progress"), cwd=ROOT, capture_output=True, text=True,
                       timeout=180)
    assert r.returncode == 1, r.stderr
    rows = {x["strategy"]: x for x in pq.read_table(out / "results.parquet").to_pylist()}
    assert rows["no_control"]["status"] == "ok" and rows["no_control"]["mobility_mph"] > 0
    assert rows["optimal_control"]["status"] == "failed"
    assert "agents.log" in rows["optimal_control"]["error"]  # RunFailure: a pool worker / agent exited
    fj = json.loads((out / rows["optimal_control"]["run_dir"] / "failed.json").read_text())
    assert "agents.log" in fj["error"] and "Traceback" in fj["traceback"]
    report = (out / "report.md").read_text()
    assert "## Failed runs" in report and "1 failed" in report
    assert "failed: RunFailure: " in r.stderr


def test_a_run_over_its_timeout_is_stopped_cleanly_and_recorded(tmp_path):
    study = tmp_path / "slow.toml"
    # (15 s: the run must have begun stepping, after SUMO, the router, the RSU and the first agents start;
    # on a slow, shared 2-core machine that took more than 5 s)
    study.write_text(TINY.replace("workers = 1\n[options]", "workers = 1\nrun_timeout_s = 15\n[options]", 1)
                     .replace('strategies = ["no_control", "optimal_control"]', 'strategies = ["optimal_control"]')
                     .replace("latency_ms = [0, 200]", "latency_ms = [0]").replace("duration_s = 30", "duration_s = 1200"))
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = subprocess.run(_cmd(str(study), "--out", str(out), "--no-progress"), cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1, r.stderr
    assert time.monotonic() - t0 < 60  # stopped, not run to its end
    (row,) = pq.read_table(out / "results.parquet").to_pylist()
    assert row["status"] == "failed" and row["error"].startswith("timeout: still running after run_timeout_s = 15 s")
    s = json.loads((out / row["run_dir"] / "summary.json").read_text())  # the run wound up: partial results
    assert s["run"]["partial"] is True and 0 < s["run"]["simulated_s"] < 1200
