"""AgentSpawner: the pool command's config survives a remote shell, a pool command that cannot
start or dies at once is a one-line error, not a traceback, and a Ctrl-C while a child starts
leaves no child the harness does not know of."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time

import pytest

from messages.errors import RunFailure, UserError
from messages.session import free_port, loopback_endpoint
from sim_harness import spawner as spawner_mod
from sim_harness.interrupts import signals_held
from sim_harness.spawner import AgentSpawner
from vehicle_agent import process as agent_process

CONF = {"site": "sr91", "seed": 7, "clock": "lockstep", "connect": [loopback_endpoint(free_port())],  # never opened
        "impairment": {"uplink": {"latency_s": 0.05, "jitter_dist": "normal"}}, "stats_file": "runs/a b/x.jsonl"}


def _parse(argv: list[str], monkeypatch) -> dict:
    """What `ecoramp agent ARGV` would run with (its conf), without starting it."""
    import argparse

    seen: dict = {}
    monkeypatch.setattr(agent_process, "run", lambda conf, **kw: seen.update(conf=conf, **kw) or 0)
    sub = argparse.ArgumentParser().add_subparsers()
    agent_process.register(sub)
    args = sub.choices["agent"].parse_args(argv)
    args.func(args)
    return seen


def test_pool_command_config_survives_ssh_style_rejoin_and_resplit(tmp_path, monkeypatch):
    """ssh joins its arguments with spaces and the remote shell splits them again (shlex.split is
    that split): the agent must still read the exact config (a JSON argument would break apart)."""
    sp = AgentSpawner("process", CONF, tmp_path, pool_cmd=["ssh", "hostB", "/opt/ecoramp/bin/ecoramp", "agent"])
    cmd = sp.command(["--pool", "w0"])
    assert cmd[:4] == ["ssh", "hostB", "/opt/ecoramp/bin/ecoramp", "agent"]
    remote = shlex.split(" ".join(cmd[4:]))  # what the remote ecoramp agent receives
    seen = _parse(remote, monkeypatch)
    assert seen["pool"] == "w0" and seen["lifeline"] is True
    assert {k: seen["conf"][k] for k in CONF} == json.loads(json.dumps(CONF))
    # the local interpreter keeps the readable --config-json (no shell in between)
    local = AgentSpawner("process", CONF, tmp_path).command(["--vid", "m000001"])
    assert local[local.index("--config-json") + 1] == json.dumps(CONF)


def test_pool_command_that_cannot_start_names_the_option(tmp_path):
    with pytest.raises(UserError) as exc:
        AgentSpawner("pooled", CONF, tmp_path, workers=1, pool_cmd=[str(tmp_path / "no-such-agent")]).start()
    assert exc.value.field == "--opt pool_cmd" and "no-such-agent" in str(exc.value)


def test_pool_worker_that_exits_at_once_is_a_run_failure(tmp_path):
    sp = AgentSpawner("pooled", CONF, tmp_path, workers=1, pool_cmd=[sys.executable, "-c", "pass"])
    with pytest.raises(RuntimeError, match="start"):
        sp.spawn("m000001")  # before the workers are started
    sp.start()
    try:
        sp._workers[0].wait(timeout=10)
        with pytest.raises(RunFailure) as exc:
            sp.spawn("m000001")
        msg = str(exc.value)
        assert "pool worker w0" in msg and "exited (code 0)" in msg and str(tmp_path / "agents.log") in msg
        assert sys.executable not in msg  # not its command line (with pool_cmd: the whole config)
    finally:
        sp.close()


def test_cli_reports_a_pool_worker_that_died_in_one_line(tmp_path):
    """End to end: the harness, its router and the RSU start, the pool worker exits at once; the CLI
    prints one `ecoramp: error:` line naming agents.log (exit 1), no traceback, and nothing is left running."""
    import subprocess

    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "sim_harness.cli", "run", "--scenario", "scenario1", "--strategy", "optimal_control",
         "--duration", "20", "--no-record", "--no-progress", "--quiet", "--out", str(out),
         "--opt", "placement=pooled", "--opt", "workers=1", "--opt", f"pool_cmd={sys.executable} -c pass"],
        capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    # (the worker dies before the first spawn line is written, or just after: either one line)
    assert lines[-1].startswith("ecoramp: error: ") and "agents.log" in lines[-1], res.stderr
    assert "pool worker" in lines[-1] or "exited" in lines[-1], res.stderr
    assert "Traceback" not in res.stderr
    assert (out / "summary.json").exists()  # what it had is written (partial)


class _Stop(Exception):
    pass


def _raising_handler(signum, _frame):
    raise _Stop(signum)


@pytest.mark.parametrize("placement", ["process", "pooled"])
def test_a_ctrl_c_while_an_agent_starts_leaves_it_known_and_it_is_stopped(tmp_path, monkeypatch, placement):
    """The signal lands after the fork, before Popen returns (where a real Ctrl-C did land: a run
    counted 6 agents spawned, and one outlived the harness). The spawner must still hold the child,
    so that the run's stop waits for it; the interrupt then goes on as if it came just after."""
    real_popen = subprocess.Popen
    started: list[subprocess.Popen] = []

    def popen_then_ctrl_c(cmd, **kw):
        p = real_popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE,
                       stdout=kw["stdout"], stderr=kw["stderr"])
        started.append(p)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs here, inside "Popen"
        return p

    sp = AgentSpawner(placement, CONF, tmp_path, workers=2)
    monkeypatch.setattr(spawner_mod.subprocess, "Popen", popen_then_ctrl_c)
    old = signal.signal(signal.SIGINT, _raising_handler)
    try:
        with pytest.raises(_Stop):
            sp.spawn("m000001") if placement == "process" else sp.start()  # (a pool worker: its first)
        assert signal.getsignal(signal.SIGINT) is _raising_handler  # put back
    finally:
        signal.signal(signal.SIGINT, old)
        sp.close()
    (child,) = started
    alive = child.poll() is None
    if alive:  # (a failing spawner: do not leave it behind)
        child.kill()
        child.wait()
    assert not alive, "the child started during the Ctrl-C outlived the spawner's close()"


def test_signals_held_raises_each_held_signal_once_after_the_block():
    got: list[int] = []
    old = {s: signal.signal(s, lambda signum, _f: got.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with signals_held():
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGTERM):
                os.kill(os.getpid(), sig)
                time.sleep(0.01)
            assert got == []
        assert got == [signal.SIGTERM, signal.SIGINT]
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def test_signals_held_keeps_an_ignored_signal_ignored_and_raises_after_an_error_too():
    """A harness that ignores Ctrl-C must start children that ignore it (they inherit SIG_IGN);
    a signal noted in a block that then fails is still raised."""
    got: list[int] = []
    old = signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, lambda s, _f: got.append(s))
    try:
        with signals_held():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            child = subprocess.run([sys.executable, "-c", "import signal; print(signal.getsignal(signal.SIGINT) == signal.SIG_IGN)"],
                                   capture_output=True, text=True, timeout=30)
        assert child.stdout.strip() == "True", child.stdout
        with pytest.raises(OSError), signals_held():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
            raise OSError("Popen failed")
        assert got == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])
