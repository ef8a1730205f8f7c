"""AgentSpawner: the pool command's config survives a remote shell, and a pool command that
cannot start or dies at once is a one-line error, not a traceback."""

from __future__ import annotations

import json
import shlex
import sys

import pytest

from messages.errors import RunFailure, UserError
from messages.session import free_port, loopback_endpoint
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
        AgentSpawner("pooled", CONF, tmp_path, workers=1, pool_cmd=[str(tmp_path / "no-such-agent")])
    assert exc.value.field == "--opt pool_cmd" and "no-such-agent" in str(exc.value)


def test_pool_worker_that_exits_at_once_is_a_run_failure(tmp_path):
    sp = AgentSpawner("pooled", CONF, tmp_path, workers=1, pool_cmd=[sys.executable, "-c", "pass"])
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
