"""`ecoramp view RUN_DIR`: loopback-bound viewer with analytics off, or instructions when
there is no display; bad input is a one-line error with exit code 2."""

from __future__ import annotations

import ipaddress
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(60)


def ecoramp(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim_harness.cli", *args], capture_output=True, text=True, timeout=30, env=env
    )


def headless_env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(extra)
    return env


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "rsu.rrd").write_bytes(b"x")  # content is the viewer's business
    (d / "recording.rrd").write_bytes(b"x")
    (d / "trajectories.parquet").write_bytes(b"x")
    return d


def _addresses(tokens) -> set[str]:
    """The tokens that are IP addresses."""
    out = set()
    for t in tokens:
        try:
            out.add(str(ipaddress.ip_address(t)))
        except ValueError:
            pass
    return out


def test_headless_prints_how_to_open_and_exits_0(run_dir):
    proc = ecoramp("view", str(run_dir), env=headless_env())
    assert proc.returncode == 0, proc.stderr
    assert "rerun --bind 127.0.0.1 recording.rrd rsu.rrd" in proc.stdout
    assert "rerun analytics disable" in proc.stdout
    assert _addresses(proc.stdout.split()) == {"127.0.0.1"}  # every address it tells you to bind is loopback
    assert "trajectories.parquet" not in proc.stdout


@pytest.mark.parametrize("make", ["missing", "empty", "file"])
def test_bad_run_dir_is_a_one_line_error(tmp_path, make):
    target = tmp_path / "x"
    if make == "empty":
        target.mkdir()
    elif make == "file":
        target.write_text("not a directory")
    proc = ecoramp("view", str(target), env=headless_env())
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ecoramp: error: RUN_DIR: expected")


def test_with_a_display_spawns_a_loopback_viewer_without_analytics(run_dir, tmp_path):
    """The viewer binary is replaced (RERUN_CLI_PATH) by a script recording argv and env."""
    log = tmp_path / "spawned.json"
    fake = tmp_path / "fake_rerun"
    fake.write_text(
        f"#!{sys.executable}\n"
        "import json, os, sys\n"
        f"json.dump({{'argv': sys.argv[1:], 'CI': os.environ.get('CI'),"
        f" 'FORCE': os.environ.get('FORCE_RERUN_ANALYTICS')}}, open({str(log)!r}, 'w'))\n"
    )
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    env = headless_env(DISPLAY=":99", RERUN_CLI_PATH=str(fake), FORCE_RERUN_ANALYTICS="1")
    env.pop("CI", None)
    proc = ecoramp("view", str(run_dir), env=env)
    assert proc.returncode == 0, proc.stderr
    spawned = json.loads(log.read_text())
    argv = spawned["argv"]
    assert argv[:3] == ["--bind", "127.0.0.1", "--new"]
    assert [Path(a).name for a in argv[3:]] == ["recording.rrd", "rsu.rrd"]
    assert all(Path(a).is_absolute() for a in argv[3:])
    assert _addresses(argv) == {"127.0.0.1"}
    assert spawned["CI"] and spawned["FORCE"] is None  # Rerun's analytics pipeline is off under CI


def test_print_only_overrides_a_display(run_dir):
    proc = ecoramp("view", "--print-only", str(run_dir), env=headless_env(DISPLAY=":99"))
    assert proc.returncode == 0 and "rerun --bind 127.0.0.1" in proc.stdout
    assert "No display here" not in proc.stdout and "(--print-only)" in proc.stdout  # there is one
    # the command for here is the one `view` starts (the bundled CLI, analytics off): it runs without the venv on PATH
    from sim_harness.recording import rerun_cli

    lines = proc.stdout.splitlines()
    here = lines[lines.index(next(x for x in lines if x.endswith("Here:"))) + 1].split()
    assert here[:5] == ["env", "-u", "FORCE_RERUN_ANALYTICS", "CI=1", rerun_cli()[0]] and Path(here[4]).is_file()
