"""The harness's recording runs in a separate writer process (sim_harness.run_recording).

- an error in the writer surfaces in the harness as an exception with the writer's message (at
  the next batch, or at close), and a writer that dies is an error, not a hang;
- the harness killed with SIGKILL: the writer sees end of input, finishes the file (footer
  included: `rerun rrd verify` with footer checks passes) and exits; what it holds is exactly the
  steps the harness logged, in order, with the truth's positions;
- Ctrl-C (SIGINT to the whole process group, as a terminal sends it) mid-run: exit 130, a
  complete file holding every finished step, equal to trajectories.parquet.
Oracles: Rerun's own reader and CLI, the truth written by the test's own hook, SUMO's
trajectories via parquet.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader
from test_recording_common import read_rows, rerun_cli

from sim_harness.network import build_network
from sim_harness.run_recording import BATCH_STEPS, RecordingWriterError, RunRecorder
from sim_harness.scenario import load_scenario
from sim_harness.strategies import RunContext

pytestmark = [pytest.mark.timeout(180), pytest.mark.filterwarnings("ignore:RRD file has no footer")]

HERE = Path(__file__).resolve().parent
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent)]))


# ---------------------------------------------------------------------------------- fake world


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    sc = load_scenario("scenario1")
    return sc, build_network(sc.network, tmp_path_factory.mktemp("net"))


def fake_world(network, n: int = 4):
    """A World stand-in: the attributes RunRecorder reads, frames made by `frame(k)`."""
    sc, net = network
    ids = [f"v{i}" for i in range(n)]

    def frame(k: int, x_bad: bool = False):
        x = np.arange(n, dtype=float) * 10.0 + k
        if x_bad:
            x[1] = np.nan
        return SimpleNamespace(step=k, t=0.1 * k, ids=ids, n=n, origin=np.zeros(n, np.int8), x=x,
                               y=np.zeros(n), s=x - 500.0, speed=np.full(n, 20.0), accel=np.zeros(n),
                               leader_gap=np.full(n, 8.0))

    world = SimpleNamespace(network=net, frame=frame(0), frame_annotations={}, meter_state=None)
    return world, frame


def make_recorder(network, tmp_path, run_id="proc-test"):
    sc, _ = network
    ctx = RunContext(sc, 1, tmp_path, run_id, "no_control", 60.0, 0.1)
    world, frame = fake_world(network)
    return RunRecorder(ctx, world), world, frame


def writer_gone(pid: int) -> bool:
    """The process has exited (an unreaped zombie counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def wait_gone(pid: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if writer_gone(pid):
            return True
        time.sleep(0.05)
    return writer_gone(pid)


# ---------------------------------------------------------------------------------- errors


def test_writer_error_surfaces_at_a_later_batch(network, tmp_path):
    rec, world, frame = make_recorder(network, tmp_path)
    strategy = SimpleNamespace()
    with pytest.raises(ValueError, match="log_step x: expected finite values") as info:
        deadline = time.monotonic() + 60
        k = 0
        while time.monotonic() < deadline:  # the writer needs ~1 s to import rerun
            world.frame = frame(k, x_bad=(k == 3))
            rec.log_step(world, strategy)
            k += 1
            if k % BATCH_STEPS == 0:
                time.sleep(0.05)
    assert any("recording writer process" in note for note in info.value.__notes__)
    rec.close()  # already raised: close cleans up without raising again
    assert writer_gone(rec.pid)
    # the writer closed its file: the static part is there and readable
    assert rerun_cli("rrd", "verify", str(tmp_path / "recording.rrd")).returncode == 0


def test_writer_error_surfaces_at_close(network, tmp_path):
    rec, world, frame = make_recorder(network, tmp_path)
    for k in range(BATCH_STEPS + 3):  # the bad step is in the last, partial batch
        world.frame = frame(k, x_bad=(k == BATCH_STEPS + 1))
        rec.log_step(world, SimpleNamespace())
    with pytest.raises(ValueError, match="log_step x: expected finite values"):
        rec.close()
    assert writer_gone(rec.pid)
    rows = read_rows(tmp_path / "recording.rrd", "/world/vehicles")
    assert [r["step"] for r in rows] == list(range(BATCH_STEPS + 1))  # everything before the bad step


def test_writer_killed_is_an_error_not_a_hang(network, tmp_path):
    rec, world, frame = make_recorder(network, tmp_path)
    os.kill(rec.pid, signal.SIGKILL)
    assert wait_gone(rec.pid, 10)
    t0 = time.monotonic()
    with pytest.raises(RecordingWriterError, match=f"exited with code -{int(signal.SIGKILL)} without a report"):
        for k in range(10 * BATCH_STEPS):
            world.frame = frame(k)
            rec.log_step(world, SimpleNamespace())
        rec.close()
    assert time.monotonic() - t0 < 15


def test_clean_close_reports_every_step(network, tmp_path):
    rec, world, frame = make_recorder(network, tmp_path)
    n = 3 * BATCH_STEPS + 7
    for k in range(n):
        world.frame = frame(k)
        rec.log_step(world, SimpleNamespace())
    rec.close()
    assert rec.stats["steps"] == n
    assert writer_gone(rec.pid)
    rows = read_rows(tmp_path / "recording.rrd", "/world/vehicles")
    assert [r["step"] for r in rows] == list(range(n))
    for r in rows[::11]:
        f = frame(r["step"])
        assert r["Points2D:labels"] == f.ids
        assert np.array_equal(np.asarray(r["Points2D:positions"]), np.c_[f.x, f.y].astype(np.float32))


def temporal_content(path: Path) -> list[tuple]:
    """Every non-static chunk in file order, without row ids."""
    out = []
    for c in RrdReader(path).stream().to_chunks():
        if c.is_static:
            continue
        batch = c.to_record_batch()
        batch = batch.drop_columns([n for n in batch.schema.names if n == "rerun.controls.RowId"])
        out.append((c.entity_path, sorted((n, batch.column(n).to_pylist()) for n in batch.schema.names)))
    return out


def test_same_content_as_the_recorder_fed_in_process(network, tmp_path):
    """Frames with both origins, missing leaders, commanded vehicles, meter changes and V2X
    fates go through the writer process; the same steps fed to a Recorder here, converted by
    this test, give the same temporal chunks."""
    from sim_harness.recording import Recorder

    rng = np.random.default_rng(5)
    n_steps, n = 4 * BATCH_STEPS + 9, 6
    ids = [f"v{i}" for i in range(n)]
    steps = []
    for k in range(1, n_steps + 1):
        origin = (np.arange(n) % 3 == 0).astype(np.int8)  # 1 = ramp
        f = SimpleNamespace(step=k, t=0.1 * k, ids=ids, n=n, origin=origin, x=rng.normal(0, 100, n),
                            y=rng.normal(0, 5, n), s=rng.uniform(-500, 300, n), speed=rng.uniform(0, 30, n),
                            accel=rng.normal(0, 1, n), leader_gap=np.where(rng.random(n) < 0.3, -1.0, rng.uniform(2, 50, n)))
        ann = {v: {"mode": "commanded", "cmd_accel": float(rng.normal()), "cmd_age_s": float(rng.uniform(0, 0.3))}
               for v in ids[:3]} if k % 7 else {}
        if ann:
            ann[ids[3]] = {"mode": "fallback", "cmd_accel": float("nan"), "cmd_age_s": -1.0}
        meter = ("red", "green")[(k // 10) % 2]
        v2x = [("cmd", ids[0], k, 0.1 * k - 0.002, None if k % 5 == 0 else 0.1 * k)] if k % 2 else []
        steps.append((f, ann, meter, v2x))

    sc, _ = network
    ctx = RunContext(sc, 1, tmp_path / "proc", "same-content", "ramp_metering", 60.0, 0.1)
    world, _ = fake_world(network)
    queue: list = []
    strategy = SimpleNamespace(meter=SimpleNamespace(rate=600.0), drain_v2x=lambda _step: queue.pop() if queue else [])
    rec = RunRecorder(ctx, world)
    for f, ann, meter, v2x in steps:
        world.frame, world.frame_annotations, world.meter_state = f, ann, meter
        queue.append(v2x)
        rec.log_step(world, strategy)
    rec.close()

    ref = Recorder(tmp_path / "ref.rrd", "same-content")
    last_meter = None
    for f, ann, meter, v2x in steps:
        mode = [ann.get(v, {}).get("mode", "sumo") for v in ids]
        cmd = [ann.get(v, {}).get("cmd_accel", np.nan) for v in ids]
        ref.log_step(f.step, f.t, ids, ["ramp" if o else "mainline" for o in f.origin], f.x, f.y, f.s, f.speed,
                     f.accel, np.array(mode), np.array(cmd), np.where(f.leader_gap < 0, np.nan, f.leader_gap),
                     f.origin == 0)
        aged = [v for v in ids if ann.get(v, {}).get("cmd_age_s", -1.0) >= 0]
        if aged:
            ref.log_cmd_age(f.step, f.t, aged, np.array([ann[v]["cmd_age_s"] for v in aged]))
        if meter != last_meter:
            ref.log_meter(f.step, f.t, meter, 600.0)
            last_meter = meter
        for kind, vid, seq, sent, delivered in v2x:
            ref.log_v2x(f.step, f.t, kind, vid, seq, sent, delivered, delivered is None)
    ref.close()
    got, want = temporal_content(tmp_path / "proc" / "recording.rrd"), temporal_content(tmp_path / "ref.rrd")
    assert {e for e, _ in want} >= {"/world/vehicles", "/meter/state", "/v2x/cmd_age", "/v2x/drops"}
    assert got == want


# ---------------------------------------------------------------------------------- real runs


def recording_steps(path: Path) -> list[int]:
    try:
        return [r["step"] for r in read_rows(path, "/world/vehicles")]
    except Exception:  # noqa: BLE001  (file still being written)
        return []


KILLED = """
import json, sys, time
from pathlib import Path
import sim_harness.runner as R
from sim_harness.scenario import load_scenario
out = Path(sys.argv[1])
truth = open(out.parent / "truth.jsonl", "w")
make = R._make_recorder
def hooked(ctx, world):
    rec = make(ctx, world)
    print("WRITER", rec.pid, flush=True)
    log = rec.log_step
    def log_step(world, strategy):
        f = world.frame
        truth.write(json.dumps([f.step, f.ids, f.x.tolist(), f.y.tolist()]) + "\\n")
        truth.flush()
        log(world, strategy)
        if f.step == 200:
            print("STEP", f.step, flush=True)
        if f.step > 200:
            time.sleep(0.01)  # slow: the writer has caught up when the test kills us
    rec.log_step = log_step
    return rec
R._make_recorder = hooked
sc = load_scenario("scenario1").with_duration(600)
R.run_scenario(sc, "no_control", 2, out, duration_s=600, record=True, progress=False)
"""


def test_harness_killed_writer_finishes_the_file_and_exits(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", KILLED, str(out)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("WRITER"), proc.stderr.read()[-3000:]
        pid = int(line.split()[1])
        assert proc.stdout.readline().startswith("STEP")
        time.sleep(2.0)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert wait_gone(pid, 30), "the writer outlived the harness"
    path = out / "recording.rrd"
    verify = rerun_cli("rrd", "verify", str(path))  # footers checked: the writer closed the file
    assert verify.returncode == 0, verify.stderr[-2000:]
    truth = {}
    for text in (tmp_path / "truth.jsonl").read_text().splitlines():
        try:
            step, ids, x, y = json.loads(text)
        except json.JSONDecodeError:  # torn last line
            continue
        truth[step] = (ids, x, y)
    rows = read_rows(path, "/world/vehicles")
    steps = [r["step"] for r in rows]
    last = max(truth)
    assert steps == list(range(1, len(steps) + 1))  # contiguous from the first step
    # every shipped batch is there: at most the unshipped tail is missing
    assert last - BATCH_STEPS - 1 <= steps[-1] <= last
    assert steps[-1] > 200
    for r in rows[::37]:
        ids, x, y = truth[r["step"]]
        assert r["Points2D:labels"] == ids
        assert np.array_equal(np.asarray(r["Points2D:positions"]).reshape(-1, 2),
                              np.c_[x, y].astype(np.float32).reshape(-1, 2))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_ctrl_c_mid_run_leaves_a_complete_file(tmp_path, sig):
    """SIGINT to the process group is a terminal's Ctrl-C; SIGTERM to it is `timeout`, a job
    scheduler or `kill -- -PGID`: the writer never takes either, the harness winds up."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "sim_harness.cli", "run", "--scenario", "scenario1", "--strategy", "no_control",
           "--duration", "900", "--out", str(out), "--quiet", "--no-progress"]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # its own process group, like a terminal job
    try:
        deadline = time.monotonic() + 90
        seen: list[int] = []
        while time.monotonic() < deadline and proc.poll() is None:
            seen = recording_steps(out / "recording.rrd")
            if len(seen) >= 200:  # at least two writer flushes are on disk
                break
            time.sleep(0.3)
        assert proc.poll() is None and len(seen) >= 200, "the run did not get going"
        os.killpg(proc.pid, sig)  # harness AND writer get it
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + sig, err[-3000:]  # the shell's convention: 130 for SIGINT, 143 for SIGTERM
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["partial"] is True and summary["run"]["stopped_by"] == sig.name
    n = summary["run"]["steps"]
    assert len(seen) <= n < 9000
    path = out / "recording.rrd"
    verify = rerun_cli("rrd", "verify", str(path))  # footers checked: closed, not killed
    assert verify.returncode == 0, verify.stderr[-2000:]
    rows = read_rows(path, "/world/vehicles")
    steps = [r["step"] for r in rows]
    # every finished step, nothing torn (a Ctrl-C between metrics.update and log_step leaves the
    # recording one step short of the summary's count)
    assert steps == list(range(1, len(steps) + 1)) and n - 1 <= len(steps) <= n
    traj = pq.read_table(out / "trajectories.parquet", columns=["step", "vid", "x", "y"]).to_pandas()
    assert set(traj["step"]) - set(steps) <= {n, n + 1}  # SUMO may be a step ahead of the recording
    for r in rows[:: max(1, n // 9)] + rows[-1:]:
        at = traj[traj["step"] == r["step"]]
        want = dict(zip(at["vid"], np.c_[at["x"], at["y"]].astype(np.float32).tolist()))
        got = dict(zip(r["Points2D:labels"], np.asarray(r["Points2D:positions"], np.float32).reshape(-1, 2).tolist()))
        assert got == want
