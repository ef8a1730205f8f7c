"""The distributed closed loop end to end: real RSU and agent processes, a real router, real SUMO.

Each test runs `ecoramp run --strategy optimal_control` as a subprocess on a shortened scenario
(the first seconds of Scenario 1) and checks the run against independent evidence: SUMO's own
trajectories, process tables, sockets, the RSU's and agents' own counters.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from gap_min_oracle import gap_min_episodes

pytestmark = pytest.mark.e2e

ECORAMP = [sys.executable, "-m", "sim_harness.cli"]


def run(out: Path, duration: float = 60.0, *opts: str, seed: int = 3, check: bool = True) -> dict:
    cmd = [*ECORAMP, "run", "--scenario", "scenario1", "--strategy", "optimal_control", "--duration", str(duration),
           "--seed", str(seed), "--out", str(out)]
    for o in opts:
        cmd += ["--opt", o]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if check:
        assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def ideal(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ideal")
    return out, run(out, 60.0)


def test_every_vehicle_is_driven_by_its_own_agent(ideal):
    out, s = ideal
    traj = pq.read_table(out / "trajectories.parquet").to_pandas()
    assert s["run"]["clock"] == "lockstep" and s["run"]["placement"] == "process" and s["run"]["speed"] is None
    # one agent per vehicle SUMO ever had in the network
    assert s["run"]["agents_spawned"] == traj["vid"].nunique() > 20
    # SUMO inserts a vehicle (its first row); from then on its agent drives it (never left to SUMO)
    first = traj.groupby("vid")["step"].transform("min") == traj["step"]
    assert (traj.loc[first, "mode"] == "sumo").all()
    assert set(traj.loc[~first, "mode"].unique()) <= {"commanded", "fallback", "autonomous"}
    assert (traj["mode"] == "commanded").sum() > 100


def test_ideal_channel_counts_agree_and_nothing_is_lost(ideal):
    _, s = ideal
    v = s["v2x"]
    assert v["bsm_sent"] == v["bsm_received"] == v["bsm_delivered"] > 0
    assert v["cmd_sent"] == v["cmd_received"] == v["cmd_delivered"] > 0
    assert v["bsm_dropped"] == v["cmd_dropped"] == 0
    assert v["cmd_age_p99_ms"] == 0.0  # lockstep, no delay: a command is applied in its own step
    assert s["control"]["fallback_steps"] == 0
    assert s["control"]["groups"] >= 1 and s["control"]["decisions"] >= 1
    cm = s["control"]["compute_ms"]  # the RSU decided once per lockstep step, and timed each decision
    assert cm["n"] == s["run"]["steps"]
    assert 0.0 <= cm["p50"] <= cm["p99"] <= cm["max"] and 0 <= cm["over_period"] <= cm["n"]


def test_ideal_run_has_no_collision_and_bounded_commands(ideal):
    out, s = ideal
    assert s["safety"]["collisions"] == 0
    traj = pq.read_table(out / "trajectories.parquet").to_pandas()
    cmd = traj[traj["mode"] == "commanded"]
    # commanded accelerations stay in the paper's bounds (8.2 / -9.8 ft/s^2)
    assert cmd["cmd_accel"].max() <= 2.499 + 1e-9 and cmd["cmd_accel"].min() >= -2.987 - 1e-9


def test_ideal_run_keeps_gap_min_on_controlled_vehicles(ideal):
    out, s = ideal
    # the paper's hard constraint, where it imposes it: on vehicles under RSU control (metrics.py)
    assert s["safety"]["gap_violations_controlled"] == 0
    assert gap_min_episodes(pq.read_table(out / "trajectories.parquet").to_pandas()) == (0, 0)


def test_ramp_vehicles_merge_where_the_plan_put_them(tmp_path):
    """Scenario 1, seed 5, 150 s (in-process twin: same controllers, same trajectories; seed 2 until the
    search stopped scoring far predecessors, which changed its plans so that none needed the gate): a plan spaced
    on Gap_min = 2 s x v_i0 leaves ramp cars gaps SUMO's lane changer refuses at 33 m/s (it wants
    tau = 1.75 s x v); before the merge gate one ran to the end of the acceleration lane, stopped dead
    there and was hit. Checked on the truth file: nobody reaches the lane end, no Gap_min violation."""
    from sim_harness.runner import run_scenario
    from sim_harness.scenario import load_scenario

    sc = load_scenario("scenario1")
    s = run_scenario(sc, "optimal_control_inproc", 5, tmp_path, duration_s=150.0, progress=False, record=False)
    assert s["control"]["merges_gated"] >= 1
    assert s["safety"]["collisions"] == 0 and s["safety"]["gap_violations_controlled"] == 0
    assert s["safety"]["sumo_warnings"]["emergency_stop"] == 0
    traj = pq.read_table(tmp_path / "trajectories.parquet").to_pandas()
    assert gap_min_episodes(traj) == (0, 0)
    acc = traj[(traj["edge"] == "main_acc") & (traj["lane"] == 0)]
    assert not acc.empty and acc["s"].max() < sc.network.accel_lane_m - 5.0
    ramp_out = traj[(traj["origin"] == "ramp") & (traj["edge"] == "main_down")]["vid"].nunique()
    assert ramp_out >= 5  # ramp cars did get through


def test_decisions_on_record_match_the_summary(ideal):
    out, s = ideal
    recs = [json.loads(line) for line in (out / "decisions.jsonl").read_text().splitlines()]
    assert sum(r["type"] == "decision" for r in recs) == s["control"]["decisions"]
    assert sum(r["type"] == "group" for r in recs) == s["control"]["groups"]
    for r in recs:
        if r["type"] == "decision":
            from math import comb

            groups = {g["group_id"]: g for g in recs if g["type"] == "group"}
            g = groups[r["group_id"]]
            if r["reason"] == "trigger":  # all C(M+N, N) order-preserving interleavings were scored
                assert r["n_orders"] == comb(len(g["main"]) + len(g["ramp"]), len(g["ramp"]))


def _sessions_alive(sid: int) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if os.getsid(int(d.name)) == sid:
                    pids.append(int(d.name))
            except (ProcessLookupError, PermissionError):
                pass
    return pids


_CTRL_C_IN_WORKER_START = """
import os, signal, sys
from sim_harness import spawner
from sim_harness.cli import main
real = spawner.subprocess.Popen
class Popen(real):  # a Ctrl-C right after the first pool worker's fork
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        if "--pool" in a[0] and self.args[-1] == "w0":
            os.kill(os.getpid(), signal.SIGINT)
spawner.subprocess.Popen = Popen
sys.exit(main(sys.argv[1:]))
"""


def test_ctrl_c_while_the_pool_workers_start_is_a_clean_stop(tmp_path):
    """The signal is held while the worker starts and raised after: the run stops as interrupted
    (exit 130, startup_incomplete), not with a traceback, and the worker is stopped with the rest."""
    cmd = [sys.executable, "-c", _CTRL_C_IN_WORKER_START, "run", "--scenario", "scenario1", "--strategy",
           "optimal_control", "--opt", "placement=pooled", "--duration", "30", "--no-record", "--out", str(tmp_path)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, text=True)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    time.sleep(0.5)
    assert _sessions_alive(p.pid) == [], "a process of the run survived"
    run = json.loads((tmp_path / "summary.json").read_text())["run"]
    assert run["partial"] is True and run["startup_incomplete"] is True and "error" not in run, run


def test_ctrl_c_stops_every_process_and_frees_the_port(tmp_path):
    cmd = [*ECORAMP, "run", "--scenario", "scenario1", "--strategy", "optimal_control", "--duration", "600",
           "--out", str(tmp_path)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    log = tmp_path / "agents.log"
    deadline = time.time() + 120
    while time.time() < deadline and len(_sessions_alive(p.pid)) < 8:  # harness + RSU + agents up
        time.sleep(0.5)
    assert len(_sessions_alive(p.pid)) >= 8, "the run never started its processes"
    os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-2000:]
    time.sleep(0.5)
    assert _sessions_alive(p.pid) == [], "orphan processes survived Ctrl-C"
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["run"]["partial"] is True
    port = int(s["run"]["router"].rsplit(":", 1)[1])
    with socket.socket() as sock:  # nobody listens on the router's port any more (TIME_WAIT is fine)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))
        sock.listen()
    assert log.exists()


def test_pooled_placement_gives_byte_identical_trajectories(ideal, tmp_path):
    """Acceptance 4 in CI: a second lockstep run, same seed, the other placement (pool workers with
    batched plumbing instead of one process per agent): the same trajectories.parquet, byte for byte."""
    out, s = ideal
    p = run(tmp_path, 60.0, "placement=pooled")
    assert p["run"]["placement"] == "pooled" and p["run"]["agents_spawned"] == s["run"]["agents_spawned"]
    assert (tmp_path / "trajectories.parquet").read_bytes() == (out / "trajectories.parquet").read_bytes()
    for k in ("bsm_sent", "bsm_delivered", "cmd_sent", "cmd_delivered"):
        assert p["v2x"][k] == s["v2x"][k] > 0, k
    assert p["v2x"]["rejected"] == {"harness": {}, "rsu": {}, "agents": 0, "agents_by_reason": {}}
    assert p["control"]["decisions"] == s["control"]["decisions"]


def test_agents_apply_the_scenarios_acceleration_limits(tmp_path):
    """A scenario whose cars accelerate at 3.5 m/s^2 and brake at 4: the RSU plans with these limits and
    the agent processes apply its commands up to them (they clipped to the paper's 2.499 / -2.987, so the
    RSU's safety filter counted on braking the agents never applied). Checked on SUMO's own accelerations;
    the in-process twin, given the same scenario, drives the same trajectories byte for byte."""
    from sim_harness.runner import run_scenario
    from sim_harness.scenario import load_scenario

    base = (Path(__file__).parents[1] / "sim_harness" / "scenarios" / "scenario1.toml").read_text()
    sc = tmp_path / "strong_brakes.toml"
    sc.write_text(base + "\n[vehicle]\naccel_mps2 = 3.5\ndecel_mps2 = 4.0\n")
    out = tmp_path / "run"
    p = subprocess.run([*ECORAMP, "run", "--scenario", str(sc), "--strategy", "optimal_control", "--opt",
                        "placement=pooled", "--duration", "30", "--seed", "3", "--no-record", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    traj = pq.read_table(out / "trajectories.parquet").to_pandas()
    sumo = traj[traj["mode"] == "commanded"]["accel"]  # SUMO's, of vehicles on their agents' commands
    assert sumo.between(-4.0 - 1e-6, 3.5 + 1e-6).all()
    assert sumo.max() > 2.499 + 0.4 and sumo.min() < -2.987 - 0.4, (sumo.min(), sumo.max())
    assert json.loads((out / "summary.json").read_text())["safety"]["collisions"] == 0
    twin = tmp_path / "twin"
    run_scenario(load_scenario(str(sc)), "optimal_control_inproc", 3, twin, duration_s=30.0, progress=False, record=False)
    assert (twin / "trajectories.parquet").read_bytes() == (out / "trajectories.parquet").read_bytes()


def test_in_process_twin_reports_what_the_distributed_run_reports(ideal, tmp_path):
    """The in-process twin (same RsuCore and AgentCore, no Zenoh): the same trajectories, byte for
    byte, and the same V2X figures, age of information included."""
    from sim_harness.runner import run_scenario
    from sim_harness.scenario import load_scenario

    out, s = ideal
    p = run_scenario(load_scenario("scenario1"), "optimal_control_inproc", 3, tmp_path, duration_s=60.0, progress=False)
    assert (tmp_path / "trajectories.parquet").read_bytes() == (out / "trajectories.parquet").read_bytes()
    for k in ("bsm_delivered", "cmd_sent", "cmd_delivered", "cmd_age_p50_ms", "cmd_age_p99_ms", "aoi_p50_ms", "aoi_p99_ms"):
        assert p["v2x"][k] == s["v2x"][k] is not None, k


def test_realtime_clock_runs_the_loop_on_the_agents_own_timers(tmp_path):
    """Realtime (SUMO paced at 2x the wall clock, pool workers, agents and RSU on their own timers):
    commands arrive, are applied while fresh, and nothing is lost on the ideal link."""
    s = run(tmp_path, 40.0, "clock=realtime", "placement=pooled", "speed=2")
    assert s["run"]["clock"] == "realtime" and s["run"]["speed"] == 2.0
    v, c, r = s["v2x"], s["control"], s["robustness"]
    # ideal link: everything received is delivered; only what is in flight at shutdown may be missing
    assert v["bsm_received"] == v["bsm_delivered"] >= 0.99 * v["bsm_sent"] > 1000
    assert v["cmd_received"] == v["cmd_delivered"] >= 0.99 * v["cmd_sent"] > 100
    assert c["decisions"] >= 1 and c["commanded_steps"] > 500
    assert c["fallback_steps"] <= 0.05 * c["commanded_steps"]
    assert 0 < c["compute_ms"]["n"] <= s["run"]["steps"] + 5  # one decision per BSM period, timed
    rsu = json.loads((tmp_path / "rsu_stats.json").read_text())  # gains cached before going live, and kept
    assert rsu["warm_up_s"] > 0 and 1 <= rsu["warm_up_sizes"] <= rsu["controller"]["cache_entries"]
    assert v["cmd_age_p99_ms"] < 300.0  # the agents' command timeout
    # a step more than a period late: load-dependent (50 of 400 with a second job on the 2 cores; the
    # benchmark measures it), so the bound only catches a harness that cannot keep pace at all
    assert r["realtime_overruns"] <= 0.25 * s["run"]["steps"]


def test_realtime_uplink_delay_is_age_of_information_not_command_age(tmp_path):
    """Realtime with 200 ms uplink and 150 ms downlink: the RSU decides on its own clock, so a late BSM
    shows as age of information (~200 ms) and a command's age at the agent is the downlink's (~150 ms),
    as in lockstep. The RSU used to date its commands by the BSMs' time: every command then arrived
    350 ms old, past the 0.3 s timeout, and not one step was commanded (AoI read 0)."""
    s = run(tmp_path, 30.0, "clock=realtime", "placement=pooled", "uplink_latency_ms=200", "downlink_latency_ms=150")
    v, c = s["v2x"], s["control"]
    # (upper bounds loose: a command waits for the harness's next step, and the machine may be loaded)
    assert 195.0 <= v["aoi_p50_ms"] <= 300.0, v
    assert 145.0 <= v["cmd_age_p50_ms"] < 300.0, v  # the old RSU: 350 ms or more, all stale
    assert c["commanded_steps"] > 500 and c["fallback_steps"] <= 0.05 * c["commanded_steps"], c


def test_realtime_hung_agent_is_declared_dead_and_its_vehicle_goes_back_to_sumo(tmp_path):
    """SIGSTOP of an agent (realtime): Zenoh sees it alive until its lease ends, but its last action
    must not be replayed: silent for REALTIME_SILENT_S, it is killed and SUMO drives its vehicle."""
    from sim_harness.closed_loop import REALTIME_SILENT_S

    s = run(tmp_path, 30.0, "clock=realtime", "freeze_agent_at=15")
    r = s["robustness"]
    (freeze,) = r["kills"]
    assert freeze["signal"] == "SIGSTOP" and freeze["pid"] > 0
    assert r["agents_timeout"] == 1 and r["agents_lost"] == 0
    traj = pq.read_table(tmp_path / "trajectories.parquet").to_pandas()
    victim = traj[(traj["vid"] == freeze["vid"]) & (traj["t"] > freeze["t"] + REALTIME_SILENT_S + 0.3)]
    assert len(victim) and (victim["mode"] == "sumo").all(), victim["mode"].value_counts().to_dict()
    assert s["safety"]["collisions"] == 0 and s["run"]["partial"] is False


def test_realtime_rsu_kill_shows_in_rsu_down_steps(tmp_path):
    """Realtime, RSU SIGKILLed at 15 s of 30 (speed 2): the steps without it are counted, as in lockstep
    (they were 0 in realtime, and `ecoramp report` then took the run for a clean one); agents fall back."""
    from sim_harness.report import _rsu_down

    s = run(tmp_path, 30.0, "clock=realtime", "placement=pooled", "speed=2", "kill_rsu_at=15")
    r = s["robustness"]
    assert 100 <= r["rsu_down_steps"] <= 150 and r["rsu_restarts"] == 0, r  # 150: 15 s at 0.1 s steps
    assert _rsu_down(s)
    traj = pq.read_table(tmp_path / "trajectories.parquet").to_pandas()
    late = traj[traj["t"] > 17.0]
    assert "commanded" not in set(late["mode"]) and s["safety"]["collisions"] == 0


def test_lockstep_hung_agent_is_declared_dead_before_its_lease_ends(tmp_path):
    """SIGSTOP of an agent (lockstep): the step waits LOCKSTEP_SILENT_S for it, under Zenoh's 10 s lease,
    so it is found silent and killed (agents_timeout), not counted lost when its token lapses (which
    it was with a 10 s wait); SUMO drives its vehicle from that step on."""
    s = run(tmp_path, 25.0, "freeze_agent_at=10")
    r = s["robustness"]
    (freeze,) = r["kills"]
    assert freeze["signal"] == "SIGSTOP" and freeze["t"] == round(freeze["t"], 1)
    assert (r["agents_timeout"], r["agents_lost"]) == (1, 0)
    traj = pq.read_table(tmp_path / "trajectories.parquet").to_pandas()
    victim = traj[(traj["vid"] == freeze["vid"]) & (traj["t"] > freeze["t"] + 0.15)]
    assert len(victim) and (victim["mode"] == "sumo").all(), victim["mode"].value_counts().to_dict()
    assert s["safety"]["collisions"] == 0 and s["run"]["partial"] is False


@pytest.mark.slow
def test_lockstep_is_deterministic_across_runs(tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    run(a, 40.0, "placement=pooled", seed=11)
    run(b, 40.0, "placement=pooled", seed=11)
    assert (a / "trajectories.parquet").read_bytes() == (b / "trajectories.parquet").read_bytes()
    # the recordings too, the commands of each step included (README's recipe: the names differ)
    from test_recording_common import rerun_cli

    for name in ("recording.rrd", "rsu.rrd"):
        for x in (a, b):
            f = rerun_cli("rrd", "filter", "--drop-entity", "/__properties", str(x / name), "-o", str(x / f"cmp-{name}"))
            assert f.returncode == 0, f.stderr[-2000:]
        cmp = rerun_cli("rrd", "compare", str(a / f"cmp-{name}"), str(b / f"cmp-{name}"))
        assert cmp.returncode == 0, (name, cmp.stdout[-1000:], cmp.stderr[-2000:])


@pytest.mark.slow
def test_killed_agent_is_noticed_and_the_run_goes_on(tmp_path):
    s = run(tmp_path, 45.0, "kill_agent_at=20")
    r = s["robustness"]
    assert len(r["kills"]) == 1 and r["kills"][0]["signal"] == "SIGKILL" and r["agents_lost"] == 1
    assert r["rsu_lost_notice_ms_max"] is not None and r["rsu_lost_notice_ms_max"] < 500.0
    assert s["run"]["partial"] is False and s["safety"]["collisions"] == 0
    traj = pq.read_table(tmp_path / "trajectories.parquet").to_pandas()
    victim = traj[traj["vid"] == r["kills"][0]["vid"]]
    assert (victim[victim["t"] > r["kills"][0]["t"] + 0.5]["mode"] == "sumo").all()


@pytest.mark.parametrize("placement", ["pooled", pytest.param("process", marks=pytest.mark.slow)])
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed RSU's rsu.rrd
def test_killed_rsu_makes_agents_fall_back_and_restart_resumes(tmp_path, placement):
    """While the RSU is down the harness sends Tick(act) itself (agents fall back); the restarted RSU
    sends it again and commands resume."""
    s = run(tmp_path, 60.0, "kill_rsu_at=25", "restart_rsu_after=5", f"placement={placement}")
    r = s["robustness"]
    assert r["rsu_restarts"] == 1 and r["rsu_down_steps"] > 0
    traj = pq.read_table(tmp_path / "trajectories.parquet").to_pandas()
    down = traj[(traj["t"] > 25.5) & (traj["t"] < 30.0)]
    assert "fallback" in set(down["mode"]) and "commanded" not in set(down["mode"])
    after = traj[traj["t"] > 40.0]
    assert "commanded" in set(after["mode"])
    assert s["safety"]["collisions"] == 0
    # The restarted RSU regroups vehicles its predecessor had commanded: they follow its commands
    # from its first decision on (its seqs continue above the old ones; it remembers none).
    groups = [json.loads(ln) for ln in (tmp_path / "decisions.jsonl").read_text().splitlines()]
    regrouped = [(g["t"], v) for g in groups if g["type"] == "group" and g["t"] >= 30.0
                 for v in g["main"] + g["ramp"]
                 if (traj[(traj["vid"] == v) & (traj["t"] < 25.0)]["mode"] == "commanded").any()]
    assert regrouped, "no vehicle of the old RSU's groups was regrouped: the check below would be empty"
    for t0, v in regrouped:
        modes = traj[(traj["vid"] == v) & (traj["t"] > t0 + 0.05) & (traj["t"] < t0 + 2.0)]["mode"]
        assert len(modes) and (modes == "commanded").all(), (v, t0, modes.value_counts().to_dict())
    # the killed RSU's work is on record too: its events (line-buffered) and its figures (each 1 s)
    formed = [g["t"] for g in groups if g["type"] == "group"]
    assert any(t < 25.0 for t in formed) and any(t >= 30.0 for t in formed)
    first = json.loads((tmp_path / "rsu_stats.json").read_text())
    second = json.loads((tmp_path / "rsu_stats.restart1.json").read_text())
    # (the killed RSU wrote its figures each simulated second: a group of its last second may be missing)
    assert sum(t < 24.0 for t in formed) <= first["controller"]["groups"] <= sum(t < 25.0 for t in formed)
    assert s["control"]["groups"] == first["controller"]["groups"] + second["controller"]["groups"]
    assert second["controller"]["groups"] == sum(t >= 30.0 for t in formed)
    assert s["v2x"]["cmd_sent"] == first["cmd_sent"] + second["cmd_sent"]
    # and in the recording: the killed RSU's file (no footer: SIGKILL) beside its successor's
    from test_recording_common import read_rows

    decided = sorted(round(d["t"], 6) for d in groups if d["type"] == "decision")
    def on_file(name: str) -> list[float]:
        return [round(r["sim_time"] / 1e9, 6) for r in read_rows(tmp_path / name, "/rsu/decisions")]

    assert sorted(on_file("rsu.restart1.rrd")) == [t for t in decided if t >= 30.0]
    try:  # the kill falls between the RSU's flushes (every 10 s), but under load its sink may be mid-write
        killed = on_file("rsu.rrd")
    except RuntimeError as exc:  # a torn last message: the reader stops there
        pytest.skip(f"the killed RSU's rsu.rrd was torn by the SIGKILL: {exc}")
    assert killed and set(killed) <= {t for t in decided if t < 25.0}  # (its last unflushed ones may be missing)


def test_a_killed_harness_leaves_no_orphans(tmp_path):
    """SIGKILL gives the harness no chance to clean up: its children must notice on their own."""
    cmd = [*ECORAMP, "run", "--scenario", "scenario1", "--strategy", "optimal_control", "--duration", "600",
           "--out", str(tmp_path)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(_sessions_alive(p.pid)) < 8:
        time.sleep(0.5)
    assert len(_sessions_alive(p.pid)) >= 8
    p.kill()
    p.wait()
    deadline = time.time() + 15
    while time.time() < deadline and _sessions_alive(p.pid):
        time.sleep(0.2)
    assert _sessions_alive(p.pid) == [], "children outlived a SIGKILLed harness"


def test_recording_agrees_with_the_trajectories(ideal):
    """The run's Rerun files, read back with Rerun's own reader, tell the same story as the parquet."""
    from test_recording_common import read_rows, rerun_cli

    out, s = ideal
    files = [str(out / "recording.rrd"), str(out / "rsu.rrd")]
    verify = rerun_cli("rrd", "verify", *files)
    assert verify.returncode == 0, verify.stderr
    traj = pq.read_table(out / "trajectories.parquet").to_pandas()
    rows = read_rows(out / "recording.rrd", "/world/vehicles")
    assert len(rows) == s["run"]["steps"]  # one map frame per step, empty before the first departure
    rows = [r for r in rows if r["Points2D:labels"]]
    assert [r["step"] for r in rows] == sorted(traj["step"].unique())
    labels = {lab for r in rows for lab in r["Points2D:labels"]}
    assert labels == set(traj["vid"])
    for r in rows[:: max(1, len(rows) // 7)]:
        at = traj[traj["step"] == r["step"]].set_index("vid")
        got = dict(zip(r["Points2D:labels"], r["Points2D:positions"]))
        assert set(got) == set(at.index)
        for vid, (x, y) in got.items():
            assert x == pytest.approx(at.at[vid, "x"], abs=1e-3) and y == pytest.approx(at.at[vid, "y"], abs=1e-3)
    # the ramp-leader marker (rsu.rrd, at the RSU's latest BSM) sits on the leader /rsu/leader names,
    # where the parquet has that vehicle at the marker's step
    changes = [(r["step"], (r["StateChange:state"] or [""])[0]) for r in read_rows(out / "rsu.rrd", "/rsu/leader")]
    marks = read_rows(out / "rsu.rrd", "/world/leader")
    assert changes and len(marks) > 10
    xy = traj.set_index(["step", "vid"])[["x", "y"]]
    for r in marks:
        who = [vid for k, vid in changes if k <= r["step"]][-1]
        if not who:  # no leader: the marker is cleared, at the change
            assert r["Points2D:positions"] == [] and (r["step"], "") in changes
            continue
        assert who.startswith("r") and xy.loc[(r["step"], who)].tolist() == pytest.approx(r["Points2D:positions"][0], abs=1e-3)
    for k, who in changes:  # and every change to no leader has its empty marker
        if not who:
            assert any(r["step"] == k and r["Points2D:positions"] == [] for r in marks), k
    # the RSU's decisions on record are the ones the summary counts
    decisions = read_rows(out / "rsu.rrd", "/rsu/decisions")
    assert len(decisions) == s["control"]["decisions"] >= 1
    recs = [json.loads(line) for line in (out / "decisions.jsonl").read_text().splitlines()]
    chosen = [r["chosen"] for r in recs if r["type"] == "decision"]
    assert [d["chosen"] for d in decisions] == [[">".join(c)] for c in chosen]  # recorded as ["a>b>c"]
    # every RSU row sits on its step's sim_time (k x 0.1 s, integer ns), as the harness's rows do
    for entity in ("/v2x/bsm/delivered", "/rsu/decisions", "/world/leader"):
        got = read_rows(out / "rsu.rrd", entity)
        assert got and all(r["sim_time"] == r["step"] * 100_000_000 for r in got), entity


@pytest.mark.slow
def test_full_scenario1_is_safe_and_inflow_follows_q_suggested(tmp_path):
    # acceptance 2 on all 1200 s, with the in-process twin (byte-identical to the distributed run, above)
    from sim_harness.runner import run_scenario
    from sim_harness.scenario import load_scenario

    s = run_scenario(load_scenario("scenario1"), "optimal_control_inproc", 3, tmp_path, progress=False)
    assert s["safety"]["collisions"] == 0
    assert s["safety"]["gap_violations_controlled"] == 0
    assert gap_min_episodes(pq.read_table(tmp_path / "trajectories.parquet").to_pandas())[0] == 0
    for ph in s["ramp"]["inflow_by_phase"]:
        assert 0.85 <= ph["achieved_ratio"] <= 1.15, ph


def _inproc(tmp_path, duration: float, **opts):
    from sim_harness.runner import run_scenario
    from sim_harness.scenario import load_scenario

    sc = load_scenario("scenario1").with_duration(duration, scale=True)
    s = run_scenario(sc, "optimal_control_inproc", 1, tmp_path, progress=False, options=opts)
    return s, pq.read_table(tmp_path / "trajectories.parquet").to_pandas()


def test_a_lost_release_does_not_leave_a_vehicle_on_its_stale_command(tmp_path):
    """With 20 % downlink loss and no fallback, a single lost `release` used to leave a vehicle applying
    its last command for the rest of its trip (cmd_age 21 s); the RSU now repeats it for 2 s."""
    s, t = _inproc(tmp_path, 120.0, downlink_loss="bernoulli", downlink_loss_rate=0.2, fallback=False)
    commanded = t[t["mode"] == "commanded"]
    assert s["control"]["commanded_steps"] > 1000 and s["v2x"]["cmd_dropped"] > 100
    # staler than 1 s = 10 commands lost in a row (0.2^10 = 1e-7): only a vehicle nobody commands any more
    assert commanded["cmd_age_s"].max() < 1.0


def test_agents_may_use_a_command_for_as_long_as_their_timeout(tmp_path):
    """cmd_timeout_s = 0.5 with a 400 ms downlink: every command is applied at 400 ms, none falls back
    (the RSU's valid_until follows the agents' timeout instead of a fixed 0.3 s)."""
    s, t = _inproc(tmp_path, 90.0, downlink_latency_ms=400.0, cmd_timeout_s=0.5)
    ages = t.loc[t["mode"] == "commanded", "cmd_age_s"]
    assert s["control"]["commanded_steps"] > 500 and s["control"]["fallback_steps"] == 0
    assert ages.round(6).eq(0.4).all()
    assert s["v2x"]["cmd_late"] == 0


def test_in_process_age_of_information_is_the_uplink_delay(tmp_path):
    """Oracle: the configured link. A fixed 200 ms uplink delivers every BSM two steps after it was
    sent, so the RSU's age of information is 200 ms at p50 and p99; 250 ms rounds up to the next
    step the RSU decides at (300 ms)."""
    for lat, age in ((200.0, 200.0), (250.0, 300.0)):
        s, _ = _inproc(tmp_path / str(lat), 30.0, uplink_latency_ms=lat)
        v = s["v2x"]
        assert v["aoi_p50_ms"] == pytest.approx(age, abs=1e-6) and v["aoi_p99_ms"] == pytest.approx(age, abs=1e-6), v


def test_every_lost_bsm_is_on_record_the_last_ones_of_a_vehicle_too(tmp_path):
    """Oracle: the seeded uplink model, replayed over every BSM each agent says it sent. The RSU's
    /v2x/drops holds exactly those it dropped, a vehicle's last BSMs included (no later BSM of that
    vehicle reveals them), and the counters agree."""
    from messages.impairment import ImpairmentSpec, link_models
    from test_recording_common import read_rows

    s = run(tmp_path, 30.0, "placement=pooled", "uplink_loss=bernoulli", "uplink_loss_rate=0.3")
    up, _ = link_models(ImpairmentSpec.from_dict({"uplink": {"loss": "bernoulli", "loss_rate": 0.3}}), 3)
    sent = {}
    for line in (tmp_path / "agent_stats.jsonl").read_text().splitlines():
        st = json.loads(line)
        if "vid" in st:
            sent[st["vid"]] = st["uplink"]["sent"]
    want = {(vid, q) for vid, n in sent.items() for q in range(n) if up.lost(vid, q)}
    rows = read_rows(tmp_path / "rsu.rrd", "/v2x/drops")
    got = [(v, q) for r in rows for kd, v, q in zip(r["kind"], r["vid"], r["seq"], strict=True) if kd == "bsm"]
    assert len(got) == len(set(got))
    assert set(got) == want and len(want) == s["v2x"]["bsm_sent"] - s["v2x"]["bsm_delivered"] > 100
    last = {vid: max(q for v, q in want if v == vid) for vid in {v for v, _ in want}}
    assert any(q == sent[vid] - 1 for vid, q in last.items())  # a vehicle's very last BSM, lost


def test_every_summary_key_is_explained_in_the_readme(ideal):
    """README's summary.json table names every key a real run writes (two levels down), so it cannot rot."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme.split("### What `summary.json` holds", 1)[1].split("\n## ", 1)[0]
    rows = table.split("\n| key |", 1)[1].split("\n\n", 1)[0].splitlines()
    assert all(r.startswith("|") and r.endswith("|") for r in rows[1:]), "a table row broken over lines"
    named = set(re.findall(r"`([a-z0-9_]+)", table)) | {"overall", "mainline", "ramp"}
    _, s = ideal
    keys = {k for sec in s.values() for k in sec}
    keys |= {k for group in s["metrics"].values() for k in group}
    assert set(s) <= named and keys - named == set()


def test_recorded_latencies_are_the_ages_at_intake_in_both_directions(tmp_path):
    """Oracle: the configured links and the step. In lockstep a 150 ms downlink is taken in two steps
    after issue and a 50 ms uplink one step after sending, so /v2x/stats/{cmd,bsm}_latency_ms are 200 and
    100 ms (as summary.json's command age and age of information), and a command is on record at the
    step it was taken in, not before."""
    from test_recording_common import read_rows

    s = run(tmp_path, 30.0, "placement=pooled", "downlink_latency_ms=150", "uplink_latency_ms=50")
    assert s["v2x"]["cmd_age_p50_ms"] == pytest.approx(200.0) and s["v2x"]["aoi_p50_ms"] == pytest.approx(100.0)
    for kind, rrd, ms in (("cmd", "recording.rrd", 200.0), ("bsm", "rsu.rrd", 100.0)):
        rows = read_rows(tmp_path / rrd, f"/v2x/stats/{kind}_latency_ms")
        assert len(rows) > 50, kind
        assert all(r["Scalars:scalars"] == pytest.approx([ms, ms]) for r in rows), kind
    rows = read_rows(tmp_path / "recording.rrd", "/v2x/cmd/delivered")
    assert rows
    for r in rows:
        t = r["sim_time"] / 1e9
        assert all(d == pytest.approx(t) for d in r["delivered_t_s"]), r["step"]
        assert all(x == pytest.approx(200.0) for x in r["latency_ms"]), r["step"]
