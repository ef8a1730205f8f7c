"""Study files: one-line errors naming the field, and the plan (dedup, ideal runs, stable keys).

No simulation here: parse_study/plan only load the scenario and strategy tables, and have SUMO judge
each scenario's vType and options once (sim_harness.world.preflight: a scratch sumo run, no traffic).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from messages.errors import UserError
from sim_harness import cli
from sim_harness.study import parse_study, plan

BASE = """
[study]
name = "t"
scenario = "scenario1"
duration_s = 30
scale_phases = true
seeds = [1, 2]
strategies = ["optimal_control", "no_control", "ramp_metering"]
[options]
placement = "pooled"
"""


def _study(text: str, tmp_path: Path):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return parse_study(text, p)


@pytest.mark.parametrize(
    ("extra", "field", "fragment"),
    [
        ("[sweep]\nuplink_latency_ms = 'abc'\n", "sweep.uplink_latency_ms", "expected a list of numbers >= 0, got 'abc'"),
        ("[sweep]\nlatency_ms = [0, -5]\n", "sweep.latency_ms", "got -5"),
        ("[sweep]\nlatency_ms = []\n", "sweep.latency_ms", "a list of numbers >= 0"),
        ("[sweep]\nlatency_ms = [0, 0]\n", "sweep.latency_ms", "without repeats"),
        ("[sweep]\nloss_rate = [1.0]\nloss = ['bernoulli']\n", "sweep.loss_rate", "[0, 1)"),
        ("[sweep]\nloss_rate = [0.2]\n", "sweep.loss_rate", "loss model 'none'"),
        ("[sweep]\nloss = ['gilbert_elliott']\nloss_rate = [0.6]\n", "sweep.loss_rate", "burst_len/(burst_len+1)"),
        ("[sweep]\nloss = ['bernoulli']\nloss_rate = [0.1]\nburst_len = [3]\n", "sweep.burst_len", "gilbert_elliott"),
        ("[sweep]\nloss = ['lossy']\n", "sweep.loss", "'bernoulli'"),
        # misspelt names that a zero rate or jitter would have made moot
        ("uplink_jitter_dist = 'gauss'\n[sweep]\nlatency_ms = [0, 100]\n", "options.uplink_jitter_dist", "normal, uniform"),
        ("downlink_loss = 'burst'\n[sweep]\nlatency_ms = [0, 100]\n", "options.downlink_loss", "bernoulli"),
        ("[sweep]\nfallback = ['yes']\n", "sweep.fallback", "booleans"),
        ("[sweep]\ncmd_timeout_s = [0]\n", "sweep.cmd_timeout_s", "(0, 60]"),
        ("[sweep]\ncmd_timeout_s = [1e9]\n", "sweep.cmd_timeout_s", "(0, 60]"),
        ("[sweep]\nlatency = [1]\n", "sweep.latency", "one of"),
        ("[sweep]\nlatency_ms = [1]\nuplink_latency_ms = [2]\n", "sweep.uplink_latency_ms", "sets both links"),
        ("[sweep]\njitter_dist = ['uniform']\njitter_ms = [50]\nlatency_ms = [10]\n", "sweep.jitter_ms", "uniform jitter"),
        ("[[sweep]]\nname = 'a'\nlatency_ms = [1]\n[[sweep]]\nname = 'a'\nlatency_ms = [2]\n", "sweep[1].name", "not used"),
        ("[[sweep]]\nlatency_ms = [1]\n[[sweep]]\nloss_rate = 'x'\n", "sweep[1].loss_rate", "[0, 1)"),
    ],
)
def test_bad_sweep_field_is_named(tmp_path, extra, field, fragment):
    with pytest.raises(UserError) as ei:
        _study(BASE + extra, tmp_path)
    msg = str(ei.value)
    assert msg.startswith(field + ": expected"), msg
    assert fragment in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    ("text", "field"),
    [
        (BASE.replace("seeds = [1, 2]", "seeds = [1, 1]"), "study.seeds"),
        (BASE.replace("seeds = [1, 2]", "seeds = 'one'"), "study.seeds"),
        (BASE.replace('"ramp_metering"]', '"warp_drive"]'), "study.strategies"),
        (BASE.replace('scenario = "scenario1"', 'scenario = "nowhere.toml"'), "study.scenario"),
        (BASE.replace("duration_s = 30", "duration_s = -1"), "study.duration_s"),
        (BASE.replace("duration_s = 30", "duration_s = 30.05"), "study.duration_s"),  # not whole 0.1 s steps
        (BASE.replace("[options]", "[study2]"), "study2"),
        (BASE + "colour = 1\n", "options.colour"),
        (BASE.replace('placement = "pooled"', 'placement = ["pooled"]'), "options.placement"),
        (BASE.replace('placement = "pooled"', "cmd_timeout_s = 'soon'"), "options.cmd_timeout_s"),
        # typed TOML: the string forms are for `ecoramp run --opt` only
        (BASE + 'fallback = "false"\n', "options.fallback"),
        (BASE + "cmd_timeout_s = '0.3'\n", "options.cmd_timeout_s"),
        (BASE + "workers = 2.5\n", "options.workers"),
        (BASE + "uplink_latency_ms = true\n", "options.uplink_latency_ms"),
        (BASE.replace('placement = "pooled"', "placement = 3"), "options.placement"),
        # a timeout below the step on a delayed downlink: every command stale (refused once per run, after it started)
        (BASE.replace("duration_s = 30", "duration_s = 30\nstep_s = 0.5") + "[sweep]\nlatency_ms = [0, 100]\n",
         "options.cmd_timeout_s"),
        (BASE.replace("[study]", "[study]\nwork = 1"), "study.work"),
        ("[study\n", None),
    ],
)
def test_bad_study_table_is_named(tmp_path, text, field):
    with pytest.raises(UserError) as ei:
        _study(text, tmp_path)
    msg = str(ei.value)
    if field is None:  # a TOML syntax error names the file
        assert msg.startswith(str(tmp_path / "s.toml") + ": expected a valid TOML study file")
    else:
        assert msg.startswith(field + ":"), msg
    assert "\n" not in msg


def test_typed_options_pass(tmp_path):
    st = _study(BASE + "fallback = false\ncmd_timeout_s = 1\nworkers = 2\nlatency_ms = 50\n", tmp_path)
    assert st.options["fallback"] is False and st.options["cmd_timeout_s"] == 1
    assert st.options["uplink_latency_ms"] == st.options["downlink_latency_ms"] == 50


def test_cli_prints_one_line_and_exits_2(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(BASE + "[sweep]\nuplink_latency_ms = 'abc'\n")
    assert cli.main(["study", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ecoramp: error: sweep.uplink_latency_ms: expected a list of numbers >= 0, got 'abc'"]
    assert not (tmp_path / "o").exists()
    assert cli.main(["study", str(tmp_path / "missing.toml")]) == 2
    good = tmp_path / "good.toml"
    good.write_text(BASE)
    capsys.readouterr()
    assert cli.main(["study", str(good), "--workers", "0", "--dry-run"]) == 2
    assert capsys.readouterr().err.strip() == "ecoramp: error: --workers: expected an integer >= 1, got '0'"


def test_workers_bounded_by_cores(tmp_path, capsys):
    import os

    p = tmp_path / "s.toml"
    p.write_text(BASE)
    n = len(os.sched_getaffinity(0))
    assert cli.main(["study", str(p), "--workers", str(n + 1), "--dry-run"]) == 2
    assert f"--workers: expected at most {n}" in capsys.readouterr().err
    assert cli.main(["study", str(p), "--workers", "1", "--dry-run"]) == 0
    capsys.readouterr()
    # a study file written for a bigger machine still runs here: its workers are capped at the cores
    big = tmp_path / "big.toml"
    big.write_text(BASE.replace("[study]", "[study]\nworkers = 64"))
    assert cli.main(["study", str(big), "--dry-run"]) == 0
    assert f", {min(64, n)} workers ->" in capsys.readouterr().out


def test_out_dir_needs_resume(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(BASE)
    out = tmp_path / "o"
    out.mkdir()
    (out / "results.csv").write_text("x\n")
    assert cli.main(["study", str(p), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err


def test_plan_crosses_dedups_and_adds_ideal_runs(tmp_path):
    text = BASE + """
[[sweep]]
name = "lat"
latency_ms = [0, 100, 200]
fallback = [true, false]
[[sweep]]
name = "loss"
loss = ["gilbert_elliott"]
loss_rate = [0, 0.1, 0.3]
burst_len = [3]
"""
    st = _study(text, tmp_path)
    runs = plan(st)
    keys = [r.key for r in runs]
    assert len(keys) == len(set(keys))
    oc = [r for r in runs if r.strategy == "optimal_control"]
    base = [r for r in runs if r.strategy != "optimal_control"]
    # baselines ignore the sweep: once per seed and strategy
    assert sorted((r.strategy, r.seed) for r in base) == sorted(itertools.product(["no_control", "ramp_metering"], [1, 2]))
    # brute force: the distinct link/fallback settings the two grids describe (loss rate 0 = no loss)
    settings = {(lat, fb, "none", 0.0) for lat in (0.0, 100.0, 200.0) for fb in (True, False)}
    settings |= {(0.0, True, "gilbert_elliott" if r else "none", r) for r in (0.0, 0.1, 0.3)}
    got = {(r.options["uplink_latency_ms"], r.options["fallback"], r.options["uplink_loss"], r.options["uplink_loss_rate"])
           for r in oc}
    assert got == settings
    assert len(oc) == len(settings) * 2  # x 2 seeds
    for r in oc:
        assert r.options["placement"] == "pooled"
        assert r.options["uplink_latency_ms"] == r.options["downlink_latency_ms"]
        ideal = next(x for x in runs if x.key == r.ideal_key)
        assert ideal.ideal and ideal.seed == r.seed and ideal.options["fallback"] == r.options["fallback"]
        assert ideal.options["uplink_latency_ms"] == 0.0 and ideal.options["downlink_loss"] == "none"
    # the shared ideal point (latency 0, fallback on) belongs to both grids
    shared = [r for r in oc if r.ideal and r.options["fallback"] and r.seed == 1]
    assert len(shared) == 1 and {g for g, _ in shared[0].points} == {"lat", "loss"}
    # per seed: baselines first, then ideal runs, then the grid points
    first = [r for r in runs if r.seed == 1]
    assert runs[: len(first)] == first
    assert [r.strategy for r in first[:2]] == ["no_control", "ramp_metering"]


def test_keys_are_stable_and_follow_the_config(tmp_path):
    text = BASE + "[sweep]\nlatency_ms = [0, 100]\n"
    a = [r.key for r in plan(_study(text, tmp_path))]
    (tmp_path / "sub").mkdir()
    b = [r.key for r in plan(_study(text.replace('name = "t"', 'name = "other"'), tmp_path / "sub"))]
    assert a == b  # study name and file location are not part of a run's identity
    c = [r.key for r in plan(_study(text.replace("duration_s = 30", "duration_s = 31"), tmp_path))]
    assert not set(a) & set(c)
    d = plan(_study(text.replace("[0, 100]", "[0, 150]"), tmp_path))
    assert set(a) & {r.key for r in d} and set(a) != {r.key for r in d}
    # the same run written with the per-link keys is the same run
    e = [r.key for r in plan(_study(BASE + "[sweep]\nuplink_latency_ms = [0, 100]\ndownlink_latency_ms = [0, 100]\n",
                                    tmp_path))]
    assert set(a) <= set(e)


def test_sweep_needs_an_impaired_strategy(tmp_path):
    text = BASE.replace('"optimal_control", ', "").replace('[options]\nplacement = "pooled"\n', "")
    with pytest.raises(UserError, match=r"^sweep: expected a study with an impaired strategy"):
        _study(text + "[sweep]\nlatency_ms = [0, 100]\n", tmp_path)


def test_shipped_studies_parse(tmp_path):
    root = Path(__file__).resolve().parents[1] / "studies"
    quick = parse_study((root / "quick.toml").read_text(), root / "quick.toml")
    full = parse_study((root / "full.toml").read_text(), root / "full.toml")
    assert quick.duration_s < 1200 and len(quick.seeds) >= 2
    oc = [r.options for r in plan(quick) if r.strategy == "optimal_control"]
    # per direction, both loss models, fallback on and off
    assert any(o["uplink_latency_ms"] > 0 and o["downlink_latency_ms"] == 0 for o in oc)
    assert {o["fallback"] for o in oc if o["downlink_latency_ms"] > 0 and o["uplink_latency_ms"] == 0} == {True, False}
    assert {o["fallback"] for o in oc if o["uplink_loss"] == "bernoulli"} == {True, False}
    assert any(o["uplink_loss"] == o["downlink_loss"] == "gilbert_elliott" for o in oc)
    assert full.duration_s == 1200 and len(full.seeds) >= 5
    assert [sc.name for sc in full.scenarios] == ["scenario1", "scenario2"]
    lat = {r.options["uplink_latency_ms"] for r in plan(full) if r.strategy == "optimal_control"}
    loss = {r.options["uplink_loss_rate"] for r in plan(full) if r.strategy == "optimal_control"}
    assert min(lat) == 0 and max(lat) == 500
    assert min(loss) == 0 and max(loss) == 0.5


@pytest.mark.parametrize("out", ["/sys/kernel/ecoramp-study", ""], ids=["unwritable", "empty"])
def test_an_out_dir_that_cannot_be_used_is_one_line(tmp_path, capsys, out):
    """(Unwritable: a traceback before; empty: silently the default directory.) Sysfs refuses even root."""
    p = tmp_path / "s.toml"
    p.write_text(BASE)
    assert cli.main(["study", str(p), "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ecoramp: error: --out: expected a directory"), err


def test_a_step_that_does_not_divide_a_second_is_named(tmp_path):
    with pytest.raises(UserError) as ei:
        _study(BASE.replace("[study]", "[study]\nstep_s = 0.07"), tmp_path)
    assert str(ei.value).startswith("study.step_s: expected a step in") and "divide 1 s" in str(ei.value)


def test_a_scenario_sumo_refuses_fails_the_study_before_any_run(tmp_path, capsys):
    """SUMO's own judgement of a scenario (here an emission class it does not know) comes when the
    study file is read, not as a failure of every run."""
    base = (Path(__file__).resolve().parent.parent / "sim_harness" / "scenarios" / "scenario1.toml").read_text()
    sc = tmp_path / "odd.toml"
    sc.write_text(base + '\n[vehicle]\nemission_class = "HBEFA4/nope"\n')
    p = tmp_path / "s.toml"
    p.write_text(BASE.replace('scenario = "scenario1"', 'scenario = "odd.toml"'))
    out = tmp_path / "o"
    assert cli.main(["study", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"ecoramp: error: {sc}: vehicle.emission_class: expected "), err
    assert not out.exists()


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_while_the_outputs_are_written_waits_for_the_whole_set(tmp_path, capsys, monkeypatch, sig):
    """Ctrl-C (or SIGTERM) once every run has finished, while tables, plots and report are written: the
    set is completed, then the study exits 130 saying so. It used to stop half-way (results written,
    no report.md; SIGTERM killed it silently). The runs are stood in for: every one 'ok', no outputs
    of its own (write_outputs then reports them as missing, which is not what is checked here)."""
    import os
    import signal

    from sim_harness import study as st

    p = tmp_path / "s.toml"
    p.write_text(BASE)
    out = tmp_path / "o"
    monkeypatch.setattr(st, "execute", lambda study, runs, out, **kw: ({r.key: ("ok", "") for r in runs}, False))
    real_tables, calls = st.write_table, []

    def write_table(rows, base, schema):  # the first table written, the signal arrives
        if not calls:
            os.kill(os.getpid(), getattr(signal, sig))
        calls.append(base.name)
        return real_tables(rows, base, schema)

    monkeypatch.setattr(st, "write_table", write_table)
    monkeypatch.setattr(st, "make_plots", lambda *a: [])  # (matplotlib: slow, and not what is tested)
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["study", str(p), "--out", str(out), "--no-progress"]) == 130
    assert calls[:2] == ["results", "aggregate"]
    assert (out / "report.md").is_file() and (out / "results.csv").is_file()
    err = capsys.readouterr().err
    assert "interrupted once its runs had finished; its outputs are complete" in err
    assert signal.getsignal(signal.SIGTERM) == before  # the study's SIGTERM handler is gone again
