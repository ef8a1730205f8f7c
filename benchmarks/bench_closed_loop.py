"""Closed-loop benchmark (issue 5): the distributed system against the same controllers in one process.

Four runs of Scenario 1 (one seed, one invocation, so they share the machine's conditions):
  1. `optimal_control_inproc`, lockstep: the same RsuCore / AgentCore objects in one process, no
     Zenoh -- the baseline of the cost of distribution;
  2. `optimal_control`, lockstep, placement=pooled (2 workers);
  3. `optimal_control`, lockstep, placement=process (one OS process per CAV);
  4. `optimal_control`, realtime (speed 1, pooled): SUMO paced to the wall clock, agents and the RSU
     on their own timers; the loop latency is measured in the last `--rt-window` s, once the road is
     full (Scenario 1 under optimal_control holds ~100 vehicles from t ~ 400 s on).

Figures:
- real-time factor RTF = simulated s / wall s (runner's wall_s: SUMO start, router, RSU, spawning
  included), and CPU s per simulated s of this process plus all its children (less sensitive to
  other load on the machine than wall time); cost of distribution = wall(distributed) / wall(inproc).
  Goals: pooled RTF >= 10, process RTF >= 1, cost <= 3x.
- whether the lockstep trajectories of the three runs are identical (step, vid, x, y, speed, accel,
  mode columns of trajectories.parquet).
- BSM-to-command loop latency, measured OUTSIDE the system by an observer process (a separate
  Zenoh client of the same router) that subscribes to `ecoramp/<site>/v2x/bsm/*` and `.../v2x/cmd/*`
  and stamps every arrival with CLOCK_MONOTONIC. For each command:
      loop = arrival(cmd) - arrival(cmd.vid's BSM of the period the RSU decided)
  The realtime RSU decides once per BSM period, once the period's BSMs are in, and dates its
  commands by its own clock then: the period decided is the newest one no later than the
  command's date of which a BSM had arrived before the command. A command whose vehicle's BSM of
  that period was not in (the 20 ms wait ran out; a lost BSM) is counted as unmatched. Also reported:
      reaction = arrival(cmd) - arrival(last BSM of that period, any vehicle): the RSU's own part
                 (it decides once the period's BSMs are in, or 20 ms after the first);
      send_to_cmd = arrival(cmd) - bsm.wall_time (the agent's clock at send; same host): two hops
                 plus the RSU, the like-for-like partner of the raw round trip.
  Raw Zenoh round trip in the same run: a ping process and a pong process (two client sessions of
  the same router), express, BLOCK, payload = the median BSM size, one ping every 20 ms.
  Goal: loop p99 <= 3 ms.
- RSS per agent: the observer reads /proc/PID/status (VmRSS, and RssAnon = private memory) of
  every child of this process twice a second; per agent process its peak. Pooled: worker RSS
  / live agents (liveliness tokens) at the peak. Goal VmRSS <= 40 MB.
- spawn -> first BSM: from just before the harness's Popen of the agent (AgentSpawner.spawn,
  wrapped here) to the observer's arrival of that vehicle's first BSM. Lockstep, so it includes
  the harness waiting for the agent's liveliness token and its first Sense. Goal <= 300 ms.

The observer's BSM subscription adds one subscriber to the router in the distributed runs (the
in-process run has no router). How the router endpoint is known in advance: the run's
`zenoh_config` option points the harness's router at a free loopback port chosen here.

    python benchmarks/bench_closed_loop.py [--duration 1200] [--rt-duration 480] [--quick]

Prints a table, then ONE JSON line (the last line), also written to
benchmarks/results/bench_closed_loop.json.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import platform
import resource
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

GOAL_RTF_POOLED = 10.0  # x real time
GOAL_RTF_PROCESS = 1.0  # x real time
GOAL_COST = 3.0  # wall(distributed) / wall(in-process)
GOAL_LOOP_P99_MS = 3.0  # ms
GOAL_RSS_MB = 40.0  # MB per agent process
GOAL_SPAWN_MS = 300.0  # ms, spawn -> first BSM
SITE = "sr91"  # the harness's site (messages.keys.DEFAULT_SITE)
RTT_KEY = "ecoramp/benchrtt"  # ping/pong keys, outside the site's key space
PING_PERIOD_S = 0.02  # s between pings
RSS_PERIOD_S = 0.5  # s between /proc scans
CONNECT_TIMEOUT_S = 120.0  # s a helper keeps trying to reach the run's router
TRAJ_COLUMNS = ("step", "vid", "x", "y", "speed", "accel", "mode")
FEEDER_STARTUP_S = 5.0  # s from launching the feeders to their first period (imports, session)
RIG_START_SLACK_S = 30.0  # s from launching the rig's RSU to its (and the feeders') first period
CLOCK_EPS_S = 0.005  # s; clock reading differences between the RSU and the agents (same host)
RIG_WARMUP_S = 5.0  # s of replay left out of the rig's statistics (the RSU's table fills, groups form)
KB = 1024.0  # bytes
MB = 1024.0 * 1024.0  # bytes


# ==================================================================================================
# helper processes (run as `python bench_closed_loop.py --role ...`): observer, ping, pong
# ==================================================================================================
def _connect(endpoint: str):
    """A client session of the run's router, retrying until the harness has opened it."""
    from messages.errors import UserError
    from messages.session import open_config, zenoh_config

    end = time.monotonic() + CONNECT_TIMEOUT_S
    while True:
        try:
            return open_config(zenoh_config("client", [endpoint]))
        except UserError:
            if time.monotonic() > end:
                raise
            time.sleep(0.02)


def _wait_stdin_eof() -> None:
    sys.stdin.read()


def _proc_children(parent: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        if int(fields[1]) == parent:  # fields: state, ppid, ...
            out.append(int(d))
    return out


def _proc_role(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            argv = fh.read().split(b"\0")
    except OSError:
        return None
    if b"vehicle_agent.process" in argv:
        return "worker" if b"--pool" in argv else "agent"
    if b"rsu.process" in argv:
        return "rsu"
    return None  # the helpers themselves


def _proc_cpu(pid: int) -> float | None:
    """utime + stime of a process so far (s)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            stat = fh.read()
    except OSError:
        return None
    fields = stat[stat.rfind(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # stat fields 14, 15


def _proc_mem(pid: int) -> tuple[int, int] | None:
    """(VmRSS, RssAnon) in bytes."""
    rss = anon = None
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) * 1024
                elif line.startswith("RssAnon:"):
                    anon = int(line.split()[1]) * 1024
    except OSError:
        return None
    return None if rss is None else (rss, anon or 0)


def role_observer(a: argparse.Namespace) -> None:
    """Arrival times of BSMs and commands, agent liveliness, and the RSS of the harness's children."""
    import msgspec
    import zenoh

    sys.setswitchinterval(0.0005)  # callbacks must not wait for the GIL behind the /proc scan
    dec = msgspec.msgpack.decode
    first_bsm: dict[str, int] = {}
    bsms: list[tuple] = []  # (vid, sim_time, arrival ns, arrival wall s, sent wall s, bytes)
    cmds: list[tuple] = []  # (vid, issued_at, arrival ns, arrival wall s, mode)
    sizes: list[int] = []
    live: set[str] = set()
    lock = threading.Lock()

    def on_bsm(sample) -> None:
        t, w = time.monotonic_ns(), time.time()
        vid = str(sample.key_expr).rsplit("/", 1)[1]
        if vid not in first_bsm:
            first_bsm[vid] = t
        if a.record:
            data = sample.payload.to_bytes()
            d = dec(data)
            if d["sim_time"] >= a.window_start:
                bsms.append((vid, d["sim_time"], t, w, d["wall_time"], len(data)))
        elif len(sizes) < 1000:
            sizes.append(len(sample.payload))

    def on_cmd(sample) -> None:
        t, w = time.monotonic_ns(), time.time()
        d = dec(sample.payload.to_bytes())
        if d["issued_at"] >= a.window_start:
            cmds.append((d["vid"], d["issued_at"], t, w, d["mode"]))

    def on_alive(sample) -> None:
        vid = str(sample.key_expr).rsplit("/", 1)[1]
        with lock:
            (live.add if sample.kind == zenoh.SampleKind.PUT else live.discard)(vid)

    s = _connect(a.endpoint)
    try:
        subs = [s.declare_subscriber(f"ecoramp/{SITE}/v2x/bsm/*", on_bsm),
                s.liveliness().declare_subscriber(f"ecoramp/{SITE}/alive/agent/*", on_alive, history=True)]
        if a.record:
            subs.append(s.declare_subscriber(f"ecoramp/{SITE}/v2x/cmd/*", on_cmd))
        ready = time.monotonic_ns()
        done = threading.Event()
        threading.Thread(target=lambda: (_wait_stdin_eof(), done.set()), daemon=True).start()
        roles: dict[int, str | None] = {}
        peak: dict[int, list] = {}  # pid -> [role, max rss, max anon, samples, cpu s at the last sample]
        pooled: list[tuple[int, int]] = []  # (sum of worker rss, live agents) per scan
        while not done.wait(RSS_PERIOD_S):
            worker_rss = 0
            for pid in _proc_children(a.parent):
                if pid not in roles:
                    roles[pid] = _proc_role(pid)
                role = roles[pid]
                mem = _proc_mem(pid) if role else None
                if mem is None:
                    continue
                p = peak.setdefault(pid, [role, 0, 0, 0, 0.0])
                p[1], p[2], p[3] = max(p[1], mem[0]), max(p[2], mem[1]), p[3] + 1
                p[4] = _proc_cpu(pid) or p[4]
                if role == "worker":
                    worker_rss += mem[0]
            if worker_rss:
                with lock:
                    pooled.append((worker_rss, len(live)))
        for sub in subs:
            sub.undeclare()
    finally:
        s.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    out = {"ready_ns": ready, "first_bsm_ns": first_bsm, "bsms": bsms, "cmds": cmds, "bsm_bytes": sizes,
           "procs": [{"pid": pid, "role": r, "rss": m, "anon": an, "samples": n, "cpu_s": c}
                     for pid, (r, m, an, n, c) in peak.items()],
           "pooled": pooled, "cpu_s": ru.ru_utime + ru.ru_stime}
    Path(a.result).write_text(json.dumps(out))


def role_pong(a: argparse.Namespace) -> None:
    """Echo every ping back on the pong key."""
    import zenoh

    sys.setswitchinterval(0.0005)
    s = _connect(a.endpoint)
    try:
        pub = s.declare_publisher(f"{RTT_KEY}/pong", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        sub = s.declare_subscriber(f"{RTT_KEY}/ping", lambda sample: pub.put(sample.payload.to_bytes()))
        _wait_stdin_eof()
        sub.undeclare()
        pub.undeclare()
    finally:
        s.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    Path(a.result).write_text(json.dumps({"cpu_s": ru.ru_utime + ru.ru_stime}))


def role_ping(a: argparse.Namespace) -> None:
    """One ping every PING_PERIOD_S; round trip = pong arrival - ping send (perf_counter, one process)."""
    import zenoh

    sys.setswitchinterval(0.0005)
    sent: dict[int, int] = {}
    rtt: list[tuple[float, float]] = []  # (send wall s, round trip us)

    def on_pong(sample) -> None:
        t = time.perf_counter_ns()
        seq = struct.unpack_from("<q", sample.payload.to_bytes())[0]
        t0 = sent.pop(seq, None)
        if t0 is not None and seq >= 0:
            rtt.append((wall.get(seq, 0.0), (t - t0) / 1000.0))
        echoed.set()

    wall: dict[int, float] = {}
    echoed = threading.Event()
    s = _connect(a.endpoint)
    try:
        pub = s.declare_publisher(f"{RTT_KEY}/ping", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        sub = s.declare_subscriber(f"{RTT_KEY}/pong", on_pong)
        done = threading.Event()
        threading.Thread(target=lambda: (_wait_stdin_eof(), done.set()), daemon=True).start()
        pad = b"\x00" * max(0, a.payload - 8)
        probe = -1  # until the pong side's publisher knows our subscriber, echoes are lost: probe first
        while not echoed.is_set() and not done.is_set():
            sent[probe] = time.perf_counter_ns()
            pub.put(struct.pack("<q", probe) + pad)
            probe -= 1
            done.wait(0.05)
        sent.clear()
        seq = 0
        next_t = time.monotonic()
        while not done.is_set():
            wall[seq] = time.time()
            sent[seq] = time.perf_counter_ns()
            pub.put(struct.pack("<q", seq) + pad)
            seq += 1
            next_t += PING_PERIOD_S
            done.wait(max(0.0, next_t - time.monotonic()))
        time.sleep(0.1)
        sub.undeclare()
        pub.undeclare()
    finally:
        s.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    Path(a.result).write_text(json.dumps({"rtt": rtt, "lost": len(sent), "cpu_s": ru.ru_utime + ru.ru_stime}))


def role_feeder(a: argparse.Namespace) -> None:
    """Stand-in for a pooled agent worker (one session, one publisher and liveliness token per vehicle):
    replays recorded vehicle states as BSMs, every vehicle of a period in one burst, 10 Hz on the wall
    clock from `--start` (wall s); a vehicle's token is undeclared when it leaves the recording."""
    from messages import j2735, keys
    from messages.schema import Bsm
    from messages.transport import Publisher

    periods = json.loads(Path(a.data).read_text())
    s = _connect(a.endpoint)
    pubs: dict[str, Publisher] = {}
    tokens: dict[str, Any] = {}
    seq: dict[str, int] = {}
    late = 0  # periods published more than half a period behind the wall schedule
    try:
        for k, (t, rows) in enumerate(periods):
            present = {r[0] for r in rows}
            for vid in sorted(set(tokens) - present):
                tokens.pop(vid).undeclare()
                pubs.pop(vid).close()
            for vid in sorted(present - set(tokens)):
                pubs[vid] = Publisher(s, keys.bsm(SITE, vid))
                tokens[vid] = s.liveliness().declare_token(keys.alive_agent(SITE, vid))
            delay = a.start + k * a.period - time.time()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5 * a.period:
                late += 1
            for vid, x, y, sp, edge, lane, origin, speed, accel in rows:
                q = seq[vid] = seq.get(vid, -1) + 1
                pubs[vid].put(Bsm(msg_cnt=q % j2735.MSG_CNT_MOD, temp_id=j2735.temp_id(vid, 1), sec_mark=j2735.sec_mark(t),
                                  vid=vid, x=x, y=y, s=sp, edge=edge, lane=lane, origin=origin, speed=speed,
                                  heading=90.0, accel=accel, length=5.0, width=1.8, sim_time=t, wall_time=time.time(),
                                  seq=q))
        for tok in tokens.values():
            tok.undeclare()
        for pub in pubs.values():
            pub.close()
    finally:
        s.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    Path(a.result).write_text(json.dumps({"periods": len(periods), "late": late, "cpu_s": ru.ru_utime + ru.ru_stime}))


# ==================================================================================================
# the benchmark
# ==================================================================================================
class Helper:
    """One helper process; `finish()` closes its stdin and returns its JSON result."""

    def __init__(self, role: str, endpoint: str, tmp: Path, **kw: Any):
        self.result = tmp / f"{role}-{time.monotonic_ns()}.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--role", role, "--endpoint", endpoint,
               "--result", str(self.result)]
        for k, v in kw.items():
            if v is True:
                cmd.append(f"--{k.replace('_', '-')}")
            elif v is not False and v is not None:
                cmd += [f"--{k.replace('_', '-')}", str(v)]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
        self.p = subprocess.Popen(cmd, stdin=subprocess.PIPE, env=env)

    def finish(self, timeout: float = 60.0) -> dict:
        assert self.p.stdin is not None
        self.p.stdin.close()
        try:
            self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise RuntimeError(f"helper {self.p.args[3]} did not stop")
        if self.p.returncode != 0 or not self.result.exists():
            raise RuntimeError(f"helper {self.p.args[3]} failed (exit {self.p.returncode})")
        return json.loads(self.result.read_text())


class SpawnLog:
    """Wraps AgentSpawner.spawn to note the monotonic time just before each agent's Popen / spawn line."""

    times: dict[str, int] = {}

    @classmethod
    def install(cls) -> None:
        from sim_harness import spawner

        if getattr(spawner.AgentSpawner.spawn, "_bench", False):
            return
        orig = spawner.AgentSpawner.spawn

        def spawn(self, vid: str) -> None:
            cls.times[vid] = time.monotonic_ns()
            orig(self, vid)

        spawn._bench = True  # type: ignore[attr-defined]
        spawner.AgentSpawner.spawn = spawn  # type: ignore[method-assign]


def _machine_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs since boot, from /proc/stat."""
    with open("/proc/stat") as fh:
        v = [int(x) for x in fh.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (v + [0] * 8)[:8]
    busy = user + nice + system + irq + softirq + steal
    return busy, busy + idle + iowait


def _cpu_s() -> float:
    me, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def _q(xs, q: float) -> float | None:
    xs = np.asarray(xs, dtype=float)
    return round(float(np.percentile(xs, q)), 3) if xs.size else None


def _dist(xs) -> dict:
    xs = np.asarray(xs, dtype=float)
    if not xs.size:
        return {"n": 0}
    return {"n": int(xs.size), "p50": _q(xs, 50), "p90": _q(xs, 90), "p99": _q(xs, 99), "max": round(float(xs.max()), 3),
            "mean": round(float(xs.mean()), 3)}


def one_run(name: str, strategy: str, options: dict, a: argparse.Namespace, tmp: Path, duration: float,
            helpers: dict[str, dict]) -> dict:
    """Run one scenario with observer helpers attached (distributed runs); return its figures."""
    from messages.session import free_port, loopback_endpoint
    from sim_harness.runner import run_scenario
    from sim_harness.scenario import load_scenario

    out = tmp / name
    opts = dict(options)
    procs: dict[str, Helper] = {}
    if strategy == "optimal_control":
        endpoint = loopback_endpoint(free_port())
        zcfg = tmp / f"{name}.json5"
        zcfg.write_text(json.dumps({"listen": {"endpoints": [endpoint]}}))
        opts["zenoh_config"] = str(zcfg)
        for role, kw in helpers.items():
            procs[role] = Helper(role, endpoint, tmp, **kw)
    SpawnLog.times = {}
    load0 = os.getloadavg()[0]
    cpu0 = _cpu_s()
    me0 = resource.getrusage(resource.RUSAGE_SELF)
    ticks0 = _machine_ticks()
    print(f"[{name}] {strategy} {opts} for {duration:g} s ...", file=sys.stderr, flush=True)
    try:
        s = run_scenario(load_scenario("scenario1"), strategy, a.seed, out, duration_s=duration, options=opts,
                         progress=False)
    finally:
        results = {role: h.finish() for role, h in procs.items()}
    if s["run"]["partial"]:  # Ctrl-C / SIGTERM: the runner stopped cleanly; so does the benchmark
        raise SystemExit(f"{name}: run interrupted at {s['run']['simulated_s']:g} s simulated")
    helper_cpu = sum(r.get("cpu_s", 0.0) for r in results.values())
    cpu = _cpu_s() - cpu0 - helper_cpu
    me1 = resource.getrusage(resource.RUSAGE_SELF)
    harness_cpu = me1.ru_utime + me1.ru_stime - me0.ru_utime - me0.ru_stime
    ticks1 = _machine_ticks()
    hz = os.sysconf("SC_CLK_TCK")
    machine_cpu = (ticks1[1] - ticks0[1]) / hz  # CPU-seconds the machine had during the run
    busy_cpu = (ticks1[0] - ticks0[0]) / hz
    r = s["run"]
    fig = {
        "strategy": strategy, "options": {k: v for k, v in opts.items() if k != "zenoh_config"},
        "simulated_s": r["simulated_s"], "wall_s": round(r["wall_s"], 3),
        "rtf": round(r["simulated_s"] / r["wall_s"], 3),
        "cpu_s": round(cpu, 2), "cpu_per_sim_s": round(cpu / r["simulated_s"], 4),
        "agents_spawned": r.get("agents_spawned", s.get("run", {}).get("agents_spawned")),
        "collisions": s["safety"]["collisions"], "partial": r["partial"],
        "loadavg_1min_start": round(load0, 2), "loadavg_1min_end": round(os.getloadavg()[0], 2),
        "max_vehicles": _max_vehicles(out),
        "rsu_compute_ms": s["control"].get("compute_ms"),  # every RSU decision's wall time, whole run
        # of all the machine's CPU time during the run: busy in total, and used by other jobs
        "machine_busy_pct": round(100 * busy_cpu / machine_cpu, 1) if machine_cpu else None,
        "others_cpu_pct": round(100 * max(0.0, busy_cpu - cpu - helper_cpu) / machine_cpu, 1) if machine_cpu else None,
    }
    if strategy == "optimal_control":
        fig["fallback_steps"] = s["control"]["fallback_steps"]
        fig["realtime_overruns"] = s["robustness"]["realtime_overruns"]
        fig["rejected"] = s["v2x"]["rejected"]
        fig["cmd_age_ms"] = {"p50": s["v2x"]["cmd_age_p50_ms"], "p99": s["v2x"]["cmd_age_p99_ms"]}
        fig["control"] = {k: s["control"].get(k) for k in ("groups", "decisions", "replans", "search_ms_mean",
                                                           "search_ms_max", "commanded_steps")}
        fig["aoi_ms"] = {"p50": s["v2x"]["aoi_p50_ms"], "p99": s["v2x"]["aoi_p99_ms"]}
    obs = results.get("observer")
    if obs is not None:
        split = {"harness": harness_cpu}
        for p in obs["procs"]:
            key = "agents" if p["role"] in ("agent", "worker") else p["role"]
            split[key] = split.get(key, 0.0) + p["cpu_s"]
        fig["cpu_split_s"] = {k: round(v, 2) for k, v in split.items()}
        fig.update(_memory(obs, options.get("placement")))
        fig["spawn_to_first_bsm_ms"] = _spawn_latency(obs)
    fig["_dir"] = out
    fig["_obs"] = obs
    fig["_ping"] = results.get("ping")
    return fig


def _max_vehicles(out: Path) -> int | None:
    import csv

    try:
        with open(out / "timeseries.csv") as fh:
            return max(int(row["n_main"]) + int(row["n_ramp"]) for row in csv.DictReader(fh))
    except (OSError, ValueError):
        return None


def _memory(obs: dict, placement: str | None) -> dict:
    procs = obs["procs"]
    agents = [p for p in procs if p["role"] == "agent" and p["samples"] > 0]
    rsu = [p for p in procs if p["role"] == "rsu"]
    out: dict[str, Any] = {"rsu_rss_mb": round(max(p["rss"] for p in rsu) / MB, 1) if rsu else None}
    if placement == "process":
        out["agent_rss_mb"] = _dist([p["rss"] / MB for p in agents])
        out["agent_rss_anon_mb"] = _dist([p["anon"] / MB for p in agents])
    else:
        pooled = [(rss, n) for rss, n in obs["pooled"] if n > 0]
        workers = [p for p in procs if p["role"] == "worker"]
        if pooled:
            rss, n = max(pooled, key=lambda x: (x[1], x[0]))
            out["pooled_worker_rss_mb"] = [round(p["rss"] / MB, 1) for p in workers]
            out["pooled_rss_per_agent_mb_at_peak"] = round(rss / n / MB, 2)
            out["pooled_live_agents_at_peak"] = n
            xs = np.array([n for _r, n in pooled], dtype=float)
            if np.ptp(xs) >= 10:  # marginal memory of one more agent in a worker: the slope of RSS(agents)
                slope = np.polyfit(xs, np.array([r for r, _n in pooled], dtype=float), 1)[0]
                out["pooled_marginal_mb_per_agent"] = round(float(slope) / MB, 3)
    return out


def _spawn_latency(obs: dict) -> dict:
    """Popen -> first BSM arrival, only for agents spawned after the observer was listening."""
    ready = obs["ready_ns"]
    ms = [(obs["first_bsm_ns"][v] - t0) / 1e6 for v, t0 in SpawnLog.times.items()
          if t0 > ready and v in obs["first_bsm_ns"]]
    d = _dist(ms)
    d["agents_without_bsm"] = sum(1 for v, t0 in SpawnLog.times.items() if t0 > ready and v not in obs["first_bsm_ns"])
    d["excluded_before_observer"] = sum(1 for t0 in SpawnLog.times.values() if t0 <= ready)
    return d


def replay_periods(traj: Path, t0: float, t1: float) -> list[tuple[float, list[list]]]:
    """Every step in [t0, t1) of a lockstep run's trajectories.parquet as BSM rows
    [vid, x, y, s, edge, lane (through-lane index), origin, speed, accel], vehicles in file order."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from sim_harness.network import through_lane

    cols = ["t", "vid", "x", "y", "s", "edge", "lane", "origin", "speed", "accel"]
    tbl = pq.read_table(traj, columns=cols)
    tbl = tbl.filter(pc.and_(pc.greater_equal(tbl["t"], t0), pc.less(tbl["t"], t1)))
    d = {c: tbl.column(c).to_pylist() for c in cols}
    periods: dict[float, list[list]] = {}
    for i, t in enumerate(d["t"]):
        periods.setdefault(t, []).append([
            d["vid"][i], d["x"][i], d["y"][i], d["s"][i], d["edge"][i], through_lane(d["edge"][i], d["lane"][i]),
            d["origin"][i], max(0.0, d["speed"][i]), min(max(d["accel"][i], -20.0), 20.0)])
    return sorted(periods.items())


def rig_run(a: argparse.Namespace, tmp: Path, traj: Path, window: tuple[float, float]) -> dict:
    """The real RSU process (realtime clock) fed the BSMs of ~100 vehicles at 10 Hz by `a.workers` feeder
    processes replaying a lockstep run's recorded states, with the observer and ping/pong attached."""
    from messages import keys
    from messages.session import Router, open_session
    from sim_harness.closed_loop import rsu_config, stop_process
    from sim_harness.scenario import load_scenario
    from sim_harness.strategies import RunContext

    t0, t1 = window
    periods = replay_periods(traj, t0, t1)
    owner: dict[str, int] = {}
    for _t, rows in periods:  # round robin over the workers, in order of appearance
        for r in rows:
            owner.setdefault(r[0], len(owner) % a.workers)
    data = []
    for w in range(a.workers):
        f = tmp / f"rig-feed{w}.json"
        f.write_text(json.dumps([(t, [r for r in rows if owner[r[0]] == w]) for t, rows in periods]))
        data.append(f)
    ctx = RunContext(load_scenario("scenario1"), a.seed, tmp, "rig", "optimal_control", t1, 0.1, {"policy": "optimal"})
    out = tmp / "rig"
    out.mkdir(exist_ok=True)
    print(f"[rig] RSU + {a.workers} feeders replaying t = {t0:g}..{t1:g} s ...", file=sys.stderr, flush=True)
    me = os.getpid()
    ticks0 = _machine_ticks()
    with Router() as router, open_session("client", [router.endpoint]) as session:
        ep = router.endpoint
        up = threading.Event()
        tok = session.liveliness().declare_subscriber(keys.alive_rsu(SITE), lambda smp: up.set(), history=True)
        helpers = {"observer": Helper("observer", ep, tmp, parent=me, window_start=t0, record=True),
                   "pong": Helper("pong", ep, tmp), "ping": Helper("ping", ep, tmp, payload=_bsm_bytes())}
        conf = {"site": SITE, "seed": a.seed, "clock": "realtime", "speed": 1.0, **rsu_config(ctx)}
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
        log = open(out / "rsu.log", "wb")
        rsu = None
        feeders: list[Helper] = []
        try:
            # the realtime RSU decides on its own clock: the feeders' sim time t0 must be its t0 too,
            # however long it takes to come up (imports, compiled loops, gain-cache warm-up)
            start = time.time() + RIG_START_SLACK_S
            conf["epoch"] = start - t0
            rsu = subprocess.Popen([sys.executable, "-m", "rsu.process", "--connect", ep, "--config-json", json.dumps(conf),
                                    "--out", str(out), "--lifeline"], stdin=subprocess.PIPE, stdout=log, stderr=log,
                                   env=env, cwd=ROOT)
            if not up.wait(60.0):
                raise RuntimeError(f"the RSU did not come up; see {out / 'rsu.log'}")
            if time.time() > start - FEEDER_STARTUP_S:
                raise RuntimeError(f"the RSU took more than {RIG_START_SLACK_S - FEEDER_STARTUP_S:g} s to come up; "
                                   "raise RIG_START_SLACK_S")
            feeders = [Helper("feeder", ep, tmp, data=f, start=start) for f in data]
            results = [f.finish(timeout=t1 - t0 + 120.0) for f in feeders]
        finally:
            for f in feeders:
                if f.p.poll() is None:
                    f.p.kill()
                    f.p.wait()
            if rsu is not None:
                stop_process(rsu, grace_s=30.0)  # it writes rsu_stats.json on its way out
            log.close()
            res = {k: h.finish() for k, h in helpers.items()}
            tok.undeclare()
    ticks1 = _machine_ticks()
    warm = t0 + RIG_WARMUP_S
    lat = loop_latency(res["observer"], res["ping"], (warm, t1))
    lat["ping_payload_bytes"] = _bsm_bytes()
    rsu_stats = json.loads((out / "rsu_stats.json").read_text()) if (out / "rsu_stats.json").exists() else {}
    ctrl = rsu_stats.get("controller", {})
    rsu_proc = [p for p in res["observer"]["procs"] if p["role"] == "rsu"]
    hz = os.sysconf("SC_CLK_TCK")
    machine = (ticks1[1] - ticks0[1]) / hz
    return {
        "source": "recorded states of the in-process lockstep run, replayed open loop",
        "feeders": a.workers, "periods_replayed": len(periods), "warmup_s": RIG_WARMUP_S,
        "rsu_cpu_s": round(rsu_proc[0]["cpu_s"], 2) if rsu_proc else None,
        "rsu_rss_mb": round(rsu_proc[0]["rss"] / MB, 1) if rsu_proc else None,
        "control": {k: ctrl.get(k) for k in ("groups", "decisions", "replans", "search_ms_mean", "search_ms_max")},
        "rsu_cmd_sent": rsu_stats.get("cmd_sent"), "feeder_cpu_s": round(sum(r["cpu_s"] for r in results), 2),
        "machine_busy_pct": round(100 * (ticks1[0] - ticks0[0]) / hz / machine, 1) if machine else None,
        "feeder_late_periods": sum(r["late"] for r in results),
        "latency": lat,
    }


def trajectories_equal(a: Path, b: Path) -> bool:
    import pyarrow.parquet as pq

    ta = pq.read_table(a / "trajectories.parquet", columns=list(TRAJ_COLUMNS))
    tb = pq.read_table(b / "trajectories.parquet", columns=list(TRAJ_COLUMNS))
    return ta.num_rows == tb.num_rows and ta.equals(tb)


def loop_latency(obs: dict, ping: dict | None, window: tuple[float, float]) -> dict:
    """The loop latency figures from the observer's arrival records in the sim-time window; the raw
    round trips are taken over the same stretch of wall time (first to last BSM send in the window)."""
    t0, t1 = window
    wall = [w for _v, st, _t, _a, w, _n in obs["bsms"] if t0 <= st < t1]
    bsm: dict[tuple[str, float], tuple[int, float]] = {}  # (vid, sim time) -> (arrival ns, sent wall s)
    arrived: dict[float, list[int]] = {}  # sim time -> arrival ns of that period's BSMs
    sizes = []
    for vid, st, t, _w, sent_w, n in obs["bsms"]:
        bsm[(vid, st)] = (t, sent_w)  # newest arrival wins (there is one per vehicle and period)
        arrived.setdefault(st, []).append(t)
        if t0 <= st < t1:
            sizes.append(n)
    periods = sorted(arrived)
    first = {st: min(ts) for st, ts in arrived.items()}
    last = {st: max(ts) for st, ts in arrived.items()}
    per_period = {st: arrived[st] for st in periods if t0 <= st < t1}
    loop, react, send = [], [], []
    unmatched = 0
    modes: dict[str, int] = {}
    for vid, issued, t, w, mode in obs["cmds"]:
        if not t0 <= issued < t1:
            continue
        modes[mode] = modes.get(mode, 0) + 1
        # the period decided: the newest one the RSU could have seen when it decided (sim time <= the
        # command's date, the RSU's clock then) and of which a BSM was in before the command
        i = bisect.bisect_right(periods, issued + CLOCK_EPS_S) - 1
        while i >= 0 and first[periods[i]] >= t:
            i -= 1
        st = periods[i] if i >= 0 else None
        b = bsm.get((vid, st))
        if b is None or b[0] >= t:  # this vehicle's BSM of that period was not in: the RSU used an older one
            unmatched += 1
            continue
        loop.append((t - b[0]) / 1e6)
        react.append((t - last[st]) / 1e6)
        send.append((w - b[1]) * 1e3)
    agents = [len(v) for v in per_period.values()]
    out = {
        "window_sim_s": [t0, t1],
        "periods": len(per_period),
        "agents_per_period": {"min": min(agents) if agents else 0, "p50": _q(agents, 50), "max": max(agents) if agents else 0},
        "commands": len(loop) + unmatched, "commands_unmatched": unmatched, "command_modes": modes,
        "bsm_bytes_p50": _q(sizes, 50),
        "loop_ms": _dist(loop), "reaction_ms": _dist(react), "send_to_cmd_ms": _dist(send),
    }
    if ping is not None:
        rtt = [us / 1000.0 for w, us in ping["rtt"] if wall and min(wall) <= w <= max(wall)]
        out["raw_rtt_ms"] = _dist(rtt)
        out["raw_rtt_lost"] = ping["lost"]
        for k in ("loop_ms", "send_to_cmd_ms"):
            if out[k]["n"] and out["raw_rtt_ms"]["n"]:
                out[f"{k[:-3]}_over_raw_rtt"] = {q: round(out[k][q] / out["raw_rtt_ms"][q], 2) for q in ("p50", "p99")}
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=1200.0, help="lockstep runs: simulated s (default 1200 = all of Scenario 1)")
    ap.add_argument("--rt-duration", type=float, default=480.0, help="realtime run: simulated = wall s (default 480)")
    ap.add_argument("--rt-window", type=float, default=60.0, help="realtime: latency over the last S simulated s (default 60)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2, help="pooled worker processes (default 2)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 60 s lockstep, 40 s realtime")
    ap.add_argument("--skip", action="append", default=[], choices=["inproc", "pooled", "process", "realtime", "rig"],
                    help="leave a run out (repeatable)")
    ap.add_argument("--keep", help="keep the run directories here (default: a temporary directory)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_closed_loop.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.rt_duration, a.rt_window = min(a.duration, 60.0), min(a.rt_duration, 40.0), min(a.rt_window, 20.0)
    if not (a.duration > 0 and a.rt_duration > 0 and 0 < a.rt_window <= a.rt_duration):
        ap.error("durations must be > 0 and --rt-window <= --rt-duration")

    SpawnLog.install()
    tmp_cm = tempfile.TemporaryDirectory(prefix="bench_closed_loop-") if not a.keep else None
    tmp = Path(a.keep or tmp_cm.name)  # type: ignore[union-attr]
    tmp.mkdir(parents=True, exist_ok=True)
    me = os.getpid()
    runs: dict[str, dict] = {}
    try:
        if "inproc" not in a.skip:
            runs["inproc"] = one_run("inproc", "optimal_control_inproc", {}, a, tmp, a.duration, {})
        for placement in ("pooled", "process"):
            if placement not in a.skip:
                opts = {"placement": placement, **({"workers": a.workers} if placement == "pooled" else {})}
                runs[placement] = one_run(placement, "optimal_control", opts, a, tmp, a.duration,
                                          {"observer": {"parent": me, "window_start": 1e9}})
        if "realtime" not in a.skip:
            w0 = a.rt_duration - a.rt_window
            opts = {"placement": "pooled", "workers": a.workers, "clock": "realtime", "speed": 1.0}
            bsm_bytes = _bsm_bytes()
            runs["realtime"] = one_run("realtime", "optimal_control", opts, a, tmp, a.rt_duration, {
                "observer": {"parent": me, "window_start": w0, "record": True},
                "pong": {}, "ping": {"payload": bsm_bytes}})
            rt = runs["realtime"]
            rt["latency"] = loop_latency(rt["_obs"], rt["_ping"], (w0, a.rt_duration + 1.0))
            rt["latency"]["ping_payload_bytes"] = bsm_bytes
        if "rig" not in a.skip:
            w0 = a.rt_duration - a.rt_window
            traj = runs["inproc"]["_dir"] / "trajectories.parquet" if "inproc" in runs else None
            if traj is None or runs["inproc"]["simulated_s"] < a.rt_duration:
                ref = one_run("rig-source", "optimal_control_inproc", {}, a, tmp, a.rt_duration, {})
                traj = ref["_dir"] / "trajectories.parquet"
            rig = rig_run(a, tmp, traj, (w0, a.rt_duration))
        same = {}
        if "inproc" in runs:
            for p in ("pooled", "process"):
                if p in runs:
                    same[f"inproc_vs_{p}"] = trajectories_equal(runs["inproc"]["_dir"], runs[p]["_dir"])
    finally:
        if tmp_cm is not None:
            tmp_cm.cleanup()

    result = _result(runs, same, a)
    if "rig" not in a.skip:
        result["rig"] = rig
        if rig["latency"]["loop_ms"].get("n"):
            result["meets_goal"]["rig_loop_p99<=3ms"] = rig["latency"]["loop_ms"]["p99"] <= GOAL_LOOP_P99_MS
    _print(result)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, separators=(",", ":")))
    return result


def _bsm_bytes() -> int:
    """Size of a typical encoded BSM (the ping payload)."""
    from messages.codec import encode
    from messages.schema import Bsm

    return len(encode(Bsm(msg_cnt=7, temp_id=123456789, sec_mark=12345, vid="main_1.123", x=1204.25, y=-33.5,
                          s=-180.75, edge="main_in", lane=0, origin="main", speed=29.87, heading=72.5, accel=0.35,
                          length=5.0, width=1.8, sim_time=612.3, wall_time=1.7e9, seq=6123)))


def _result(runs: dict[str, dict], same: dict, a: argparse.Namespace) -> dict:
    clean = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in runs.items()}
    res: dict[str, Any] = {"benchmark": "bench_closed_loop", "scenario": "scenario1", "seed": a.seed,
                           "duration_s": a.duration, "quick": a.quick, "runs": clean, "trajectories_identical": same}
    inproc = runs.get("inproc")
    goals: dict[str, Any] = {}
    for p in ("pooled", "process"):
        if p in runs:
            goals[f"rtf_{p}"] = runs[p]["rtf"]
            if inproc:
                res[f"cost_of_distribution_{p}"] = round(runs[p]["wall_s"] / inproc["wall_s"], 3)
                res[f"cpu_cost_of_distribution_{p}"] = round(runs[p]["cpu_s"] / inproc["cpu_s"], 3)
    if inproc:
        goals["rtf_inproc"] = inproc["rtf"]
    meets: dict[str, bool] = {}
    if "pooled" in runs:
        meets["rtf_pooled>=10"] = runs["pooled"]["rtf"] >= GOAL_RTF_POOLED
        if inproc:
            meets["cost_pooled<=3x"] = res["cost_of_distribution_pooled"] <= GOAL_COST
    if "process" in runs:
        meets["rtf_process>=1"] = runs["process"]["rtf"] >= GOAL_RTF_PROCESS
        rss = runs["process"].get("agent_rss_mb", {})
        if rss.get("n"):
            meets["agent_rss_max<=40MB"] = rss["max"] <= GOAL_RSS_MB
        sp = runs["process"].get("spawn_to_first_bsm_ms", {})
        if sp.get("n"):
            meets["spawn_to_first_bsm_p99<=300ms"] = sp["p99"] <= GOAL_SPAWN_MS
    if "realtime" in runs and runs["realtime"]["latency"]["loop_ms"].get("n"):
        meets["loop_p99<=3ms"] = runs["realtime"]["latency"]["loop_ms"]["p99"] <= GOAL_LOOP_P99_MS
    res["meets_goal"] = meets
    res["machine"] = {"python": platform.python_version(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
                      "loadavg_end": [round(x, 2) for x in os.getloadavg()],
                      "note": "2 cores shared with other jobs: wall-time figures are inflated by their load; "
                              "compare ratios within one run and the cpu_per_sim_s figures"}
    return res


def _print(res: dict) -> None:
    runs = res["runs"]
    print(f"Scenario 1, seed {res['seed']}, lockstep {res['duration_s']:g} s simulated; load avg at end "
          f"{res['machine']['loadavg_end']}; others% = share of the machine's CPU used by other jobs during the run")
    print(f"{'run':10} {'sim s':>7} {'wall s':>8} {'RTF':>7} {'CPU s/sim s':>11} {'agents':>7} {'max veh':>7} "
          f"{'coll':>4} {'load0':>6} {'load1':>6} {'others%':>7}")
    for name, r in runs.items():
        print(f"{name:10} {r['simulated_s']:7.0f} {r['wall_s']:8.1f} {r['rtf']:7.2f} {r['cpu_per_sim_s']:11.4f} "
              f"{str(r['agents_spawned']):>7} {str(r['max_vehicles']):>7} {r['collisions']:4d} "
              f"{r['loadavg_1min_start']:6.2f} {r['loadavg_1min_end']:6.2f} {str(r['others_cpu_pct']):>7}")
    for p in ("pooled", "process"):
        if f"cost_of_distribution_{p}" in res:
            print(f"cost of distribution ({p}): wall x{res[f'cost_of_distribution_{p}']:.2f}, "
                  f"CPU x{res[f'cpu_cost_of_distribution_{p}']:.2f}")
    if res["trajectories_identical"]:
        print("trajectories identical to in-process: " + ", ".join(f"{k}={v}" for k, v in res["trajectories_identical"].items()))
    pr = runs.get("process", {})
    if pr.get("agent_rss_mb", {}).get("n"):
        r, an = pr["agent_rss_mb"], pr["agent_rss_anon_mb"]
        print(f"agent process VmRSS MB: p50 {r['p50']:.1f} max {r['max']:.1f} (n={r['n']}); "
              f"RssAnon p50 {an['p50']:.1f} max {an['max']:.1f}; RSU {pr['rsu_rss_mb']} MB")
    if pr.get("spawn_to_first_bsm_ms", {}).get("n"):
        sp = pr["spawn_to_first_bsm_ms"]
        print(f"spawn -> first BSM ms (process, lockstep): p50 {sp['p50']:.0f} p99 {sp['p99']:.0f} max {sp['max']:.0f} "
              f"(n={sp['n']})")
    po = runs.get("pooled", {})
    if "pooled_rss_per_agent_mb_at_peak" in po:
        print(f"pooled: workers {po['pooled_worker_rss_mb']} MB at {po['pooled_live_agents_at_peak']} agents = "
              f"{po['pooled_rss_per_agent_mb_at_peak']:.2f} MB per agent (marginal "
              f"{po.get('pooled_marginal_mb_per_agent')} MB)")
    for name, r in runs.items():
        if "cpu_split_s" in r:
            print(f"CPU s by process ({name}): " + ", ".join(f"{k} {v:.1f}" for k, v in r["cpu_split_s"].items()))
    rt = runs.get("realtime")
    if rt:
        L = rt["latency"]
        ap = L["agents_per_period"]
        print(f"\nrealtime (pooled, speed 1), sim window {L['window_sim_s']}: {L['periods']} periods, agents per period "
              f"min {ap['min']} p50 {ap['p50']} max {ap['max']}; {L['commands']} commands "
              f"({L['commands_unmatched']} unmatched); overruns {rt['realtime_overruns']}")
        cm = rt.get("rsu_compute_ms") or {}
        if cm.get("n"):
            print(f"RSU decision ms (whole run): p50 {cm['p50']} p99 {cm['p99']} max {cm['max']}, "
                  f"{cm['over_period']} of {cm['n']} longer than the control period")
        _print_latency(L)
    rig = res.get("rig")
    if rig:
        L = rig["latency"]
        ap = L["agents_per_period"]
        print(f"\nrig (real RSU, realtime; {rig['feeders']} feeder processes replay recorded BSMs at 10 Hz), sim window "
              f"{L['window_sim_s']}: vehicles per period min {ap['min']} p50 {ap['p50']} max {ap['max']}; "
              f"{L['commands']} commands ({L['commands_unmatched']} unmatched); RSU CPU {rig['rsu_cpu_s']} s, "
              f"search ms mean/max {rig['control']['search_ms_mean']}/{rig['control']['search_ms_max']}")
        _print_latency(L)
    print("goals: " + ", ".join(f"{k} {'OK' if v else 'MISSED'}" for k, v in res["meets_goal"].items()))


def _print_latency(L: dict) -> None:
    print(f"{'latency ms':22} {'n':>6} {'p50':>8} {'p90':>8} {'p99':>8} {'max':>8}")
    for k in ("loop_ms", "reaction_ms", "send_to_cmd_ms", "raw_rtt_ms"):
        d = L.get(k, {"n": 0})
        if d["n"]:
            print(f"{k:22} {d['n']:6d} {d['p50']:8.3f} {d['p90']:8.3f} {d['p99']:8.3f} {d['max']:8.3f}")


def _helper_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", required=True, choices=["observer", "ping", "pong", "feeder"])
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--result", required=True)
    ap.add_argument("--parent", type=int, default=0)
    ap.add_argument("--window-start", type=float, default=0.0)
    ap.add_argument("--record", action="store_true")
    ap.add_argument("--payload", type=int, default=240)
    ap.add_argument("--data", help="feeder: JSON list of [t, rows] periods")
    ap.add_argument("--start", type=float, default=0.0, help="feeder: wall time of the first period")
    ap.add_argument("--period", type=float, default=0.1, help="feeder: s between periods")
    a = ap.parse_args(argv)
    {"observer": role_observer, "ping": role_ping, "pong": role_pong, "feeder": role_feeder}[a.role](a)


if __name__ == "__main__":
    if "--role" in sys.argv[1:]:
        _helper_main(sys.argv[1:])
    else:
        main()
    sys.exit(0)
