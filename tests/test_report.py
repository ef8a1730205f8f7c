"""`ecoramp report`: the paper's Table II layout from real short runs, beside the paper's numbers."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from scipy import stats

from messages.errors import UserError
from sim_harness import cli
from sim_harness.report import build_report, collect, fuel_per_mile_saving_pct, gain_pct, paper_reference

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "reference" / "paper_results.json"


def test_package_copy_is_the_shared_reference():
    if not SHARED.exists():
        pytest.skip("../shared is not present (the package copy is then the only one)")
    assert paper_reference() == json.loads(SHARED.read_text())


def test_gain_arithmetic_reproduces_the_papers_headline_claims():
    ref = paper_reference()
    for sc in ("scenario1", "scenario2"):
        res, claims = ref["results"][sc], ref["headline_claims"][sc]
        oc = res["optimal_control"]["overall"]
        for base in ("ramp_metering", "no_control"):
            b = res[base]["overall"]
            assert gain_pct(oc["mobility_mph"], b["mobility_mph"]) == pytest.approx(
                claims[f"mobility_gain_vs_{base}_pct"], abs=0.06)
            assert gain_pct(oc["fuel_mpg"], b["fuel_mpg"]) == pytest.approx(claims[f"fuel_saving_vs_{base}_pct"], abs=0.06)
    # fuel per mile: 30.87 mpg vs 20.93 mpg -> 1/30.87 gal/mi vs 1/20.93 gal/mi
    assert fuel_per_mile_saving_pct(30.87, 20.93) == pytest.approx(100 * (1 / 20.93 - 1 / 30.87) / (1 / 20.93))
    assert gain_pct(1.0, 0.0) is None and gain_pct(None, 1.0) is None


def _run(out: Path, strategy: str, seed: int, *opts: str) -> Path:
    cmd = [sys.executable, "-m", "sim_harness.cli", "run", "--scenario", "scenario1", "--strategy", strategy,
           "--seed", str(seed), "--duration", "30", "--scale-phases", "--out", str(out), "--no-progress", "--quiet"]
    for o in opts:
        cmd += ["--opt", o]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    dirs = {
        "nc1": _run(base / "nc1", "no_control", 1),
        "nc2": _run(base / "nc2", "no_control", 2),
        "rm1": _run(base / "rm1", "ramp_metering", 1),
        "oc1": _run(base / "oc1", "optimal_control", 1, "placement=pooled", "workers=1"),
    }
    # inputs the report must leave out: an impaired, a robustness-drill and an interrupted copy of real runs
    for name, src, edit in (("oc_lat", "oc1", "impaired"), ("oc_drill", "oc1", "drill"), ("rm_partial", "rm1", "partial")):
        d = base / "extra" / name
        shutil.copytree(dirs[src], d)
        s = json.loads((d / "summary.json").read_text())
        if edit == "impaired":
            s["v2x"]["impairment"]["downlink"]["latency_s"] = 0.2
            s["run"]["seed"] = 7
        elif edit == "drill":  # kill_rsu_at / restart_rsu_after
            s["robustness"]["rsu_restarts"], s["robustness"]["rsu_down_steps"] = 1, 50
            s["run"]["seed"] = 9
        else:
            s["run"]["partial"] = True
            s["run"]["seed"] = 8
        (d / "summary.json").write_text(json.dumps(s))
    return base, dirs


def _summary(d: Path) -> dict:
    return json.loads((d / "summary.json").read_text())


def _row(text: str, label: str, group: str) -> list[str]:
    lines = text.splitlines()
    for i, ln in enumerate(lines):
        if ln.startswith(f"| **{label}** |"):
            for row in lines[i:i + 3]:
                cells = [c.strip() for c in row.strip("|").split("|")]
                if cells[1] == group:
                    return cells
    raise AssertionError(f"no row {label}/{group}")


@pytest.mark.e2e
def test_report_table_on_real_runs(runs, tmp_path, capsys):
    base, dirs = runs
    out = tmp_path / "r.md"
    assert cli.main(["report", str(dirs["oc1"]), str(dirs["rm1"]), str(dirs["nc1"]), str(dirs["nc2"]),
                     str(base / "extra"), "--out", str(out)]) == 0
    text = out.read_text()
    assert text in capsys.readouterr().out
    paper = json.loads(SHARED.read_text()) if SHARED.exists() else paper_reference()
    p1 = paper["results"]["scenario1"]
    assert "## Table II: scenario1, 30 s" in text
    for label, key, d in (("Optimal Control", "optimal_control", "oc1"), ("Ramp Metering", "ramp_metering", "rm1")):
        s = _summary(dirs[d])
        for grp, gl in (("overall", "Overall"), ("mainline", "Mainline"), ("ramp", "Ramp")):
            cells = _row(text, label, gl)
            assert cells[2] == f"{s['metrics'][grp]['mobility_mph']:.2f}"
            assert cells[3] == f"{p1[key][grp]['mobility_mph']:.2f}"
            assert cells[4] == f"{s['metrics'][grp]['fuel_mpg']:.2f}"
            assert cells[5] == f"{p1[key][grp]['fuel_mpg']:.2f}"
    # two seeds of no control: mean ± the Student-t half-width, computed here from the two summaries
    x = [_summary(dirs[k])["metrics"]["overall"]["mobility_mph"] for k in ("nc1", "nc2")]
    lo, hi = stats.t.interval(0.95, 1, loc=sum(x) / 2, scale=stats.sem(x))
    cells = _row(text, "No Control", "Overall")
    assert cells[2] == f"{sum(x) / 2:.2f} ± {(hi - lo) / 2:.2f}" and cells[3] == "27.96" and cells[6] == "2"
    # headline gains, ours from the summaries, the paper's from its text
    oc = _summary(dirs["oc1"])["metrics"]["overall"]["mobility_mph"]
    rm = _summary(dirs["rm1"])["metrics"]["overall"]["mobility_mph"]
    ours = re.escape(f"{100 * (oc / rm - 1):+.1f} %")
    assert re.search(rf"\| Mobility vs Ramp Metering \| {ours} \| \+109\.6 % \|", text)
    assert "| Mobility vs No Control |" in text and "+147.5 %" in text
    # the SUMO/VISSIM caveat, with our no-control figure beside the paper's
    assert "not expected to match" in text and "VISSIM" in text
    assert f"our no-control overall mobility is {sum(x) / 2:.1f} mph, the paper's 27.96 mph" in text
    assert "Shortened runs" in text
    # what was left out, and said so
    assert "skipped 1 run(s): impaired communication" in text and "skipped 1 run(s): interrupted" in text
    assert "skipped 1 run(s): robustness drill" in text
    assert "No runs for scenario2" in text


@pytest.mark.e2e
def test_collect_searches_folders_and_dedups(runs):
    base, dirs = runs
    shutil.copytree(dirs["nc1"], base / "dup" / "nc1_again", dirs_exist_ok=True)  # the same run twice
    col = collect([base, dirs["nc1"]])
    assert sorted((r.strategy, r.seed) for r in col.runs) == [("no_control", 1), ("no_control", 2),
                                                              ("optimal_control", 1), ("ramp_metering", 1)]
    assert any("same scenario, strategy, seed and duration" in n for n in col.notes)
    assert "Optimal Control" in build_report(col)


@pytest.mark.e2e
def test_collect_skips_unfinished_runs_and_refuses_mixed_scenario_settings(runs, tmp_path):
    base, dirs = runs
    early = tmp_path / "early"  # Ctrl-C while it started: config.toml and SUMO's files, no summary.json
    early.mkdir()
    shutil.copy(dirs["nc1"] / "config.toml", early / "config.toml")
    col = collect([dirs["nc1"], early])
    assert [r.path for r in col.runs] == [dirs["nc1"]]
    assert any("no summary.json" in n and str(early) in n for n in col.notes)
    # a changed copy of the scenario file; the first 30 s of the phases against phases scaled to 30 s
    for i, edit in enumerate((("main_pcu_h_ln = 1600.0", "main_pcu_h_ln = 400.0"),
                              ("duration_s = 15.0", "duration_s = 600.0"))):
        other = tmp_path / f"nc2_{i}"
        shutil.copytree(dirs["nc2"], other)
        conf = (other / "config.toml").read_text()
        assert edit[0] in conf
        (other / "config.toml").write_text(conf.replace(edit[0], edit[1], 1))
        with pytest.raises(UserError, match="scenario settings") as exc:
            collect([dirs["nc1"], other])
        assert str(dirs["nc1"]) in str(exc.value) and str(other) in str(exc.value)
    # another step length is another experiment too (it was a "duplicate" of the other seed's run, or
    # sat beside it in one table)
    fine = tmp_path / "nc2_fine"
    shutil.copytree(dirs["nc2"], fine)
    s = json.loads((fine / "summary.json").read_text())
    s["run"]["step_s"] = 0.05
    (fine / "summary.json").write_text(json.dumps(s))
    with pytest.raises(UserError, match="one step") as exc:
        collect([dirs["nc1"], fine])
    assert str(dirs["nc1"]) in str(exc.value) and str(fine) in str(exc.value) and "(step)" in str(exc.value)
    (fine / "config.toml").write_text("not toml [")  # the step is compared without a readable config.toml too
    with pytest.raises(UserError, match=r"which differ \(step\)"):
        collect([dirs["nc1"], fine])
    del s["run"]["step_s"]  # and taken from config.toml when summary.json lacks it
    (fine / "summary.json").write_text(json.dumps(s))
    shutil.copy(dirs["nc2"] / "config.toml", fine / "config.toml")
    assert sorted(r.seed for r in collect([dirs["nc1"], fine]).runs) == [1, 2]
    conf = (fine / "config.toml").read_text()
    assert "step_s = 0.1\n" in conf
    (fine / "config.toml").write_text(conf.replace("step_s = 0.1\n", "step_s = 0.05\n", 1))
    with pytest.raises(UserError, match=r"which differ \(step\)"):
        collect([dirs["nc1"], fine])
    # the same demand under another description is the same experiment
    same = tmp_path / "nc2_described"
    shutil.copytree(dirs["nc2"], same)
    conf = (same / "config.toml").read_text()
    (same / "config.toml").write_text(conf.replace('description = "', 'description = "a copy: ', 1))
    assert sorted(r.seed for r in collect([dirs["nc1"], same]).runs) == [1, 2]
    # merge orders checked for Gap_min are not the paper's choice: left out, and said so
    checked = tmp_path / "oc_checked"
    shutil.copytree(dirs["oc1"], checked)
    conf = (checked / "config.toml").read_text()
    assert "order_checks = 0\n" in conf  # resolved, with its default
    (checked / "config.toml").write_text(conf.replace("order_checks = 0\n", "order_checks = 8\n", 1))
    col = collect([dirs["nc1"], checked])
    assert [r.path for r in col.runs] == [dirs["nc1"]] and any("order_checks" in n for n in col.notes)
    # nothing usable: the one line says why each was left out (it used to blame impairment alone)
    with pytest.raises(UserError) as exc:
        collect([base / "extra" / "oc_drill", early])
    msg = str(exc.value)
    assert "1 skipped: the RSU was down" in msg or "1 skipped: robustness drill" in msg, msg
    assert "1 skipped: no summary.json" in msg and "\n" not in msg, msg


def test_report_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ecoramp: error: RUN_DIR: expected a run directory") and "\n" not in err
    (tmp_path / "empty").mkdir()
    assert cli.main(["report", str(tmp_path / "empty")]) == 2
    assert cli.main(["report", str(tmp_path), "--out", str(tmp_path / "x.txt")]) == 2


def test_drills_are_known_by_their_options_or_their_traces(tmp_path):
    from sim_harness.report import _config, _drill, _rsu_down

    (tmp_path / "config.toml").write_text("[strategy_options]\nkill_rsu_at = -1.0\nkill_agent_at = 20.0\n")
    assert _drill(_config(tmp_path), {"robustness": {"kills": [], "rsu_restarts": 0}})
    (tmp_path / "config.toml").write_text("[strategy_options]\nkill_rsu_at = -1.0\nkill_agent_at = -1.0\n")
    assert not _drill(_config(tmp_path), {"robustness": {"kills": [], "rsu_restarts": 0, "rsu_down_steps": 0}})
    assert _drill(_config(tmp_path), {"robustness": {"kills": [{"vid": "r1"}]}})
    # an RSU that died on its own is no drill, but not the paper's experiment either
    down = {"robustness": {"kills": [], "rsu_restarts": 0, "rsu_down_steps": 40}}
    assert not _drill(_config(tmp_path), down) and _rsu_down(down)
