"""`ecoramp run`: one-line errors for bad input, the run directory, determinism, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from sim_harness.cli import main
from sim_harness.scenario import load_scenario, scenario_from_dict


@pytest.mark.parametrize("argv,needle", [
    (["--scenario", "scenario7", "--strategy", "no_control"], "--scenario"),
    (["--scenario", "missing.toml", "--strategy", "no_control"], "--scenario"),
    (["--scenario", "scenario1", "--strategy", "teleport"], "--strategy"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--duration", "-5"], "--duration"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--duration", "soon"], "--duration"),
    # 1.26 s would run 13 steps (1.3 s) and report 1.26
    (["--scenario", "scenario1", "--strategy", "no_control", "--duration", "1.26"], "whole number of steps"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--seed", "x"], "--seed"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--step", "0"], "--step"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--step", "0.0002"], ">= 0.001"),  # SUMO's least
    # the per-second samples need a whole number of steps per second (0.07: 10.01 s run for 10 s asked)
    (["--scenario", "scenario1", "--strategy", "no_control", "--step", "0.07"], "divide 1 s"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--step", "0.3333333333333333"], "whole ms"),  # SUMO: 0.333
    (["--scenario", "scenario1", "--strategy", "no_control", "--out", ""], "--out"),  # was: the default
    (["--scenario", "scenario1", "--strategy", "optimal_control", "--opt", "kill_agent_at=-3"], "or -1 for off"),
    (["--scenario", "scenario1", "--strategy", "optimal_control", "--opt", "kill_rsu_at=nan"], "--opt kill_rsu_at"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--opt", "rate_veh_h=3"], "--opt rate_veh_h"),
    (["--scenario", "scenario1", "--strategy", "ramp_metering", "--opt", "novalue"], "--opt"),
    (["--scenario", "scenario1", "--strategy", "no_control", "--scale-phases"], "--scale-phases"),
    # an existing directory nobody may write in (sysfs: not even root)
    (["--scenario", "scenario1", "--strategy", "no_control", "--out", "/sys/kernel"], "--out"),
])
def test_bad_arguments_give_one_line(capsys, argv, needle):
    rc = main(["run", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ecoramp: error: ") and needle in lines[0]


def test_malformed_toml_field_and_syntax(tmp_path, capsys):
    bad = tmp_path / "s.toml"
    bad.write_text('[[phases]]\nduration_s = 60.0\nmain_pcu_h_ln = "heavy"\nramp_pcu_h = 1.0\n')
    assert main(["run", "--scenario", str(bad), "--strategy", "no_control"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "phases[0].main_pcu_h_ln" in err[0] and "heavy" in err[0]
    bad.write_text("[[phases]]\nduration_s = \n")
    assert main(["run", "--scenario", str(bad), "--strategy", "no_control"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "valid TOML" in err[0]
    bad.write_bytes(b"\xff\xfe[[phases]]\n")  # not UTF-8: was a UnicodeDecodeError traceback
    for argv in (["run", "--scenario", str(bad), "--strategy", "no_control"], ["study", str(bad), "--dry-run"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "a UTF-8 text file (TOML)" in err[0] and "0xff" in err[0], err


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "sim_harness.cli", "run", *args], capture_output=True, text=True,
                          timeout=300, **kw)


def test_run_directory(tmp_path):
    out = tmp_path / "run"
    res = _cli("--scenario", "scenario1", "--strategy", "no_control", "--duration", "60", "--seed", "4", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "pyarrow" not in res.stdout and "Warning" not in res.stdout
    assert "Mobility (mph)" in res.stdout and "Overall" in res.stdout and "Ramp" in res.stdout
    for name in ("config.toml", "summary.json", "vehicles.csv", "trajectories.parquet", "tripinfo.xml"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    for group in ("overall", "mainline", "ramp"):
        for key in ("vmt_mi", "vht_h", "mobility_mph", "fuel_gal", "fuel_mpg"):
            assert isinstance(s["metrics"][group][key], float), (group, key)
    for key in ("collisions", "gap_violations", "min_gap_m"):
        assert key in s["safety"]
    assert {k: s["run"][k] for k in ("scenario", "strategy", "seed", "duration_s")} == {
        "scenario": "scenario1", "strategy": "no_control", "seed": 4, "duration_s": 60.0}
    assert s["run"]["wall_s"] > 0 and s["run"]["partial"] is False
    cfg = tomllib.loads((out / "config.toml").read_text())
    assert scenario_from_dict(cfg["scenario"], source="builtin:scenario1") == load_scenario("scenario1")
    assert cfg["run"]["seed"] == 4 and cfg["run"]["duration_s"] == 60.0
    rows = (out / "vehicles.csv").read_text().strip().splitlines()
    assert len(rows) - 1 == s["metrics"]["overall"]["vehicles"]
    t = pq.read_table(out / "trajectories.parquet")
    assert t.column_names[:11] == ["step", "t", "vid", "origin", "x", "y", "s", "edge", "lane", "speed", "accel"]
    assert t.num_rows > 1000 and max(t.column("step").to_pylist()) == 600


def test_same_seed_same_trajectories(tmp_path):
    from sim_harness.runner import run_scenario

    sc = load_scenario("scenario2")
    for name, seed in (("a", 9), ("b", 9), ("c", 10)):
        run_scenario(sc, "no_control", seed, tmp_path / name, duration_s=60.0, progress=False)
    a, b, c = (pq.read_table(tmp_path / n / "trajectories.parquet") for n in "abc")
    assert a.num_rows > 1000 and a.equals(b)
    assert not (a.num_rows == c.num_rows and a.equals(c))


def test_ctrl_c_keeps_a_partial_run(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "sim_harness.cli", "run", "--scenario", "scenario1",
                             "--strategy", "no_control", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "trajectories.parquet").exists():
        time.sleep(0.2)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "partial" in stderr and "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["partial"] is True and 0 < s["run"]["simulated_s"] < 1200
    t = pq.read_table(out / "trajectories.parquet")
    assert t.num_rows > 0
    assert (out / "tripinfo.xml").stat().st_size > 0


def test_an_interrupt_a_callback_swallowed_still_stops_the_run(tmp_path, monkeypatch):
    """Zenoh runs a local subscriber's callback on the publishing thread, and the transport's callback
    wrapper catches everything (it must never raise into Zenoh): a Ctrl-C landing there is swallowed.
    The runner remembers the signal and stops at the next step."""
    import signal

    from sim_harness import runner
    from sim_harness.strategies import Strategy

    class SwallowsAnInterrupt(Strategy):
        def before_step(self, world):
            if world.step_index == 5:
                try:
                    signal.raise_signal(signal.SIGINT)  # the handler raises here ...
                except BaseException:  # noqa: BLE001 -- ... and a catch-all callback eats it
                    pass

    monkeypatch.setattr(runner, "load_strategy", lambda name: SwallowsAnInterrupt)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)  # (an xdist worker may ignore SIGINT)
    try:
        s = runner.run_scenario(load_scenario("scenario1"), "no_control", 1, tmp_path, duration_s=60.0, progress=False)
    finally:
        signal.signal(signal.SIGINT, old)
    assert s["run"]["partial"] is True and s["run"]["steps"] <= 7


def test_a_scenario_sumo_refuses_is_one_line_and_keeps_the_previous_run(tmp_path, capsys, monkeypatch):
    """An emission class SUMO does not know, and an option it cannot parse: one line naming the field
    with SUMO's own words, exit 2, and the previous run in --out untouched (SUMO's start in the run
    directory had truncated its tripinfo.xml and the other outputs were removed before it)."""
    base = (Path(__file__).resolve().parent.parent / "sim_harness" / "scenarios" / "scenario1.toml").read_text()
    out = tmp_path / "o"
    assert main(["run", "--scenario", "scenario1", "--strategy", "no_control", "--duration", "5", "--out", str(out),
                 "--no-record", "--no-progress"]) == 0
    before = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert Path("tripinfo.xml") in before and Path("summary.json") in before
    capsys.readouterr()
    cases = [('[vehicle]\nemission_class = "Nope/Nope"\n', "vehicle.emission_class", "Nope/Nope"),
             # (with extra options too: they are checked apart)
             ('[vehicle]\nemission_class = "Nope/Nope"\n[sumo]\nextra_args = ["--collision.stoptime", "0"]\n',
              "vehicle.emission_class", "Nope/Nope"),
             ('[sumo]\nextra_args = ["--bogus-option"]\n', "sumo.extra_args", "bogus-option"),
             ('[sumo]\nextra_args = ["--additional-files", "x.add.xml"]\n', "sumo.extra_args", "already set")]
    for i, (extra, field, needle) in enumerate(cases):
        sc = tmp_path / f"s{i}.toml"
        sc.write_text(base + "\n" + extra)
        rc = main(["run", "--scenario", str(sc), "--strategy", "no_control", "--duration", "1", "--out", str(out),
                   "--no-record", "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith(f"ecoramp: error: {sc}: {field}: expected "), err
        assert needle in err[0] and "SUMO: " in err[0], err
        after = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
        assert after == before, field
        new = tmp_path / f"new{i}"  # nor is a new run directory made for it
        assert main(["run", "--scenario", str(sc), "--strategy", "no_control", "--duration", "1", "--out", str(new),
                     "--no-record", "--no-progress"]) == 2
        capsys.readouterr()
        assert not new.exists(), field
    # known options pass, a relative path in them taken from the caller's directory, as by the run
    sc = tmp_path / "ok.toml"
    sc.write_text(base + '\n[sumo]\nextra_args = ["--fcd-output", "fcd.xml", "--collision.stoptime", "0"]\n')
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--scenario", str(sc), "--strategy", "no_control", "--duration", "1", "--out",
                 str(tmp_path / "ok"), "--no-record", "--no-progress", "--quiet"]) == 0, capsys.readouterr().err
    assert (tmp_path / "fcd.xml").stat().st_size > 0


@pytest.mark.parametrize("argv,needle", [
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "m9", "--cmd-timeout", "nan"], "--cmd-timeout"),
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "m9", "--cmd-timeout", "0"], "(0, 60]"),  # was 0.3, silently
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "m9", "--seed", "-3"], "--seed"),
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "m9", "--config-json", '{"vehicle": {"acc_min": 2}}'],
     "error: vehicle.acc_min: expected a finite number, m/s^2 < 0"),
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "m9", "--config-json", '{"vehicle": {"acc": 2}}'],
     "error: vehicle: expected a table with keys among desired_speed, acc_min, acc_max"),
    (["rsu", "--config", "CONF:[1, 2]"], "a JSON object"),
    (["rsu", "--config", 'CONF:{"seed": "x"}'], "--config seed"),
    (["rsu", "--config", 'CONF:{"sede": 3}'], "--config sede"),
    (["rsu", "--config", 'CONF:{"record": 5}'], "--config record"),
    (["rsu", "--config", 'CONF:{"demand": [{"t0": 0}]}'], "--config demand[0]"),
    (["rsu", "--config", 'CONF:{"clock": 5}'], "--config clock"),
    (["rsu", "--config", 'CONF:{"control": {"zones": {"trigger_s": "a"}}}'], "--config control.zones.trigger_s"),
    (["rsu", "--out", "/proc/x"], "--out"),
    (["report", "RUN", "--out", "/proc/x.md"], "--out"),
    # the session set-up's errors named as the flags typed (they said connect: / zenoh_config:)
    (["agent", "--connect", "garbage", "--vid", "m9"], "error: --connect: expected Zenoh endpoints"),
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "m9", "--zenoh-config", "/nope.json5"], "error: --zenoh-config: "),
    (["agent", "--connect", "tcp/127.0.0.1:9", "--vid", "a b"], "error: --vid: "),
    (["rsu", "--listen", "garbage"], "error: --listen: expected Zenoh endpoints"),
    (["rsu", "--config", 'CONF:{"impairment": {"uplink": {"loss": "x"}}}'], "error: --config impairment.uplink.loss: "),
    (["rsu", "--config", 'CONF:{"control": {"dtt": 0.1}}'], "got 'dtt'"),
])
def test_process_commands_reject_bad_input_in_one_line(tmp_path, capsys, argv, needle):
    """Checked before any session opens (the endpoints given are never dialled)."""
    conf = tmp_path / "rsu.json"
    args = []
    for a in argv:
        if a.startswith("CONF:"):
            conf.write_text(a[5:])
            a = str(conf)
        elif a == "RUN":  # a real (short) run for the report to read
            assert main(["run", "--scenario", "scenario1", "--strategy", "no_control", "--duration", "2", "--out",
                         str(tmp_path / "run"), "--no-record", "--no-progress", "--quiet"]) == 0
            capsys.readouterr()
            a = str(tmp_path / "run")
        args.append(a)
    rc = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("ecoramp: error: ") and needle in err[0], err


def test_a_run_without_rows_leaves_csvs_with_their_header(tmp_path):
    # 0.5 s: no vehicle has entered and no 1 s sample is due; the files were 0 bytes (pandas: EmptyDataError)
    import pandas as pd

    from sim_harness.metrics import TIMESERIES_COLUMNS, VEHICLE_COLUMNS

    assert main(["run", "--scenario", "scenario1", "--strategy", "no_control", "--duration", "0.5", "--scale-phases",
                 "--out", str(tmp_path), "--no-record", "--no-progress", "--quiet"]) == 0
    for name, cols in (("vehicles.csv", VEHICLE_COLUMNS), ("timeseries.csv", TIMESERIES_COLUMNS)):
        df = pd.read_csv(tmp_path / name)
        assert list(df.columns) == list(cols) and len(df) == 0, name


@pytest.mark.parametrize("argv", [["agent", "--seed", "x"], ["rsu", "--clock", "fast"], ["rsu", "--bogus"],
                                  ["run", "--scenario"], ["warp"]])
def test_argparse_errors_are_one_line_too(capsys, argv):
    with pytest.raises(SystemExit) as ei:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert ei.value.code == 2 and len(err) == 1 and ": error: " in err[0] and "-h)" in err[0], err


@pytest.mark.parametrize("unbuffered", [True, False])
def test_output_into_a_closed_pipe_is_a_quiet_exit_141(unbuffered):
    """`ecoramp ... | head` once head has left: no BrokenPipeError traceback, SIGPIPE's exit code."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if unbuffered:
        env["PYTHONUNBUFFERED"] = "1"
    r, w = os.pipe()
    os.close(r)
    try:
        study = Path(__file__).resolve().parent.parent / "studies" / "quick.toml"  # (--dry-run prints its plan)
        p = subprocess.run([sys.executable, "-m", "sim_harness.cli", "study", str(study), "--dry-run"], stdout=w,
                           stderr=subprocess.PIPE, text=True, env=env, timeout=60)
    finally:
        os.close(w)
    assert (p.returncode, p.stderr) == (141, "")


def test_an_rsu_started_by_hand_in_realtime_says_its_epoch(tmp_path):
    """`ecoramp rsu --clock realtime` by hand: agents started by hand need its epoch and speed
    (`ecoramp agent --epoch E --speed K`), so it prints them, once, on stderr; SIGINT ends it."""
    t0 = time.time()
    proc = subprocess.Popen([sys.executable, "-m", "sim_harness.cli", "rsu", "--clock", "realtime", "--listen",
                             "tcp/127.0.0.1:0", "--out", str(tmp_path)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
    finally:
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=30)[1]
    words = line.split()
    assert words[:3] == ["ecoramp", "rsu:", "realtime"] and words[3] == "epoch", line
    assert t0 - 1.0 <= float(words[4].rstrip(",")) <= time.time() and words[6] == "1", line
    assert "Traceback" not in rest and proc.returncode in (0, 130), rest
