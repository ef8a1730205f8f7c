"""Recording budget on a synthetic Scenario-1-size load.

Scenario 1 is 2 x 600 s at 0.1 s (12 000 steps) with about 150 vehicles in the network.
Two loads are recorded with the default Recorder settings:

* `truth`: what `ecoramp run` records without V2X (static map, log_step every step,
  leader, meter and inflow);
* `closed_loop`: the same plus one BSM per vehicle per step, one command per commanded
  vehicle per step (1 % of each lost), command ages, and an RSU decision per second with
  20 candidate orders.

Reported: file size (budget: <= 100 MB for a full run) and the time spent inside Recorder
calls per step (this is the writer process's work since the harness records out of process).
The synthetic world is generated outside the timed region.

Then the wall-time budget end to end (stage `e2e`, issue 6: recording adds <= 20 %):
`ecoramp run --scenario scenario1 --strategy no_control --duration 300` with and without
`--no-record`, alternating, `--e2e-reps` times each, in fresh processes. Wall = the process's
wall time (writer start-up and close included); also summary.json run.wall_s (excludes the
close) and the CPU time of the run and its writer (getrusage of waited-for children).
Stage `harness`: the same recorded run in this process, timing RunRecorder.log_step (thread
CPU time per step: the harness's cost of recording), close() (the wait for the writer) and
the writer's CPU time.
The load average is printed: on a shared machine the writer competes for the second core.

The last printed line is one JSON object, also written to
benchmarks/results/bench_recording.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_harness.recording import Recorder  # noqa: E402

DT = 0.1  # s: simulation step
ROAD_LENGTH = 2000.0  # m: mainline path length
MERGE_S = 1000.0  # m: where the ramp joins
CONTROL_ZONE = (600.0, 1300.0)  # m: vehicles here are commanded
SPEED_MEAN = 25.0  # m/s
BSM_LATENCY_RANGE = (0.2e-3, 2.0e-3)  # s: loopback-like one-way delay
LOSS_RATE = 0.01  # fraction of messages lost
DECISION_EVERY_STEPS = 10  # one RSU decision cycle per second
N_CANDIDATES = 20


class SyntheticWorld:
    """Vehicles arriving (Poisson), driving along a path, leaving at its end. Seeded."""

    def __init__(self, vehicles_mean: float, seed: int):
        self.rng = np.random.default_rng(seed)
        lifetime_steps = ROAD_LENGTH / SPEED_MEAN / DT
        self.rate = vehicles_mean / lifetime_steps  # arrivals per step
        self.next_id = 0
        self.ids: list[str] = []
        self.ramp = np.zeros(0, dtype=bool)
        self.s = np.zeros(0)
        self.v = np.zeros(0)
        self.fallback = np.zeros(0, dtype=bool)
        # warm start: a full road
        n0 = int(vehicles_mean)
        self._spawn(n0, s=self.rng.uniform(0, ROAD_LENGTH, n0))

    def _spawn(self, n: int, s: np.ndarray | None = None) -> None:
        self.ids += [f"veh{self.next_id + i}" for i in range(n)]
        self.next_id += n
        self.ramp = np.r_[self.ramp, self.rng.random(n) < 0.25]
        self.s = np.r_[self.s, np.zeros(n) if s is None else s]
        self.v = np.r_[self.v, self.rng.normal(SPEED_MEAN, 3.0, n).clip(5, 35)]
        self.fallback = np.r_[self.fallback, self.rng.random(n) < 0.02]

    def step(self, k: int) -> dict:
        accel = 0.5 * np.sin(0.05 * k + np.arange(len(self.ids)))
        self.v = (self.v + accel * DT).clip(0.0, 35.0)
        self.s = self.s + self.v * DT
        keep = self.s < ROAD_LENGTH
        self.ids = [i for i, kp in zip(self.ids, keep, strict=True) if kp]
        self.ramp, self.s, self.v, self.fallback = self.ramp[keep], self.s[keep], self.v[keep], self.fallback[keep]
        accel = accel[keep]
        self._spawn(self.rng.poisson(self.rate))
        accel = np.r_[accel, np.zeros(len(self.ids) - accel.size)]
        n = len(self.ids)
        on_ramp = self.ramp & (self.s < MERGE_S)
        x = self.s.copy()
        y = np.where(on_ramp, -(MERGE_S - self.s) * 0.1, 0.0)
        in_cz = (self.s >= CONTROL_ZONE[0]) & (self.s <= CONTROL_ZONE[1])
        mode = np.where(in_cz, np.where(self.fallback, "fallback", "commanded"), "autonomous")
        cmd = np.where(mode == "commanded", accel, np.nan)
        order = np.argsort(self.s)
        gap = np.full(n, np.nan)
        gap[order[:-1]] = np.diff(self.s[order]) - 5.0
        return {
            "ids": list(self.ids),
            "origin": np.where(self.ramp, "ramp", "mainline"),
            "x": x,
            "y": y,
            "s": self.s.copy(),
            "speed": self.v.copy(),
            "accel": accel,
            "mode": mode,
            "cmd": cmd,
            "gap": gap,
            "mainline_mask": ~on_ramp,
        }


def run_load(
    path: Path, steps: int, vehicles: float, closed_loop: bool, seed: int, recorder_kwargs: dict | None = None
) -> dict:
    world = SyntheticWorld(vehicles, seed)
    rng = np.random.default_rng(seed + 1)
    frames = [world.step(k) for k in range(steps)]  # generated outside the timed region
    lanes = [("main_0", np.array([[0.0, 0.0], [ROAD_LENGTH, 0.0]])), ("ramp_0", np.array([[0.0, -100.0], [MERGE_S, 0.0]]))]
    zones = {"control_zone": np.array([[CONTROL_ZONE[0], -5], [CONTROL_ZONE[1], -5], [CONTROL_ZONE[1], 5], [CONTROL_ZONE[0], 5], [CONTROL_ZONE[0], -5]])}
    zone_s = {"control_zone": CONTROL_ZONE}
    n_messages = 0
    t_rec = 0.0
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    c0 = time.perf_counter()
    rec = Recorder(path, recording_id="bench-recording", **(recorder_kwargs or {}))
    rec.log_static(lanes, zones, zone_s, {"scenario": "synthetic", "steps": steps, "dt": DT})
    t_rec += time.perf_counter() - c0
    for k, f in enumerate(frames):
        t = k * DT
        n = len(f["ids"])
        if closed_loop:
            lat = rng.uniform(*BSM_LATENCY_RANGE, n)
            lost = rng.random(n) < LOSS_RATE
            commanded = np.flatnonzero(f["mode"] == "commanded")
            clat = rng.uniform(*BSM_LATENCY_RANGE, commanded.size)
            clost = rng.random(commanded.size) < LOSS_RATE
            ages = rng.uniform(0.0, 0.3, commanded.size)
            cand = None
            if k % DECISION_EVERY_STEPS == 0 and n >= 6:
                members = [f["ids"][i] for i in range(6)]
                fuel = rng.uniform(20.0, 40.0, N_CANDIDATES)
                orders = [list(rng.permutation(members)) for _ in range(N_CANDIDATES)]
                best = int(np.argmin(fuel))
                cand = (members, list(zip(orders, fuel.tolist(), strict=True)), orders[best])
        c0 = time.perf_counter()
        rec.log_step(k, t, **f)
        rec.log_leader(k, t, f["ids"][0] if n and (k // 300) % 2 == 0 else None)
        rec.log_meter(k, t, "red" if (k // 40) % 2 else "green", 900.0)
        rec.log_inflow(k, t, 850.0, 800.0 + 50.0 * np.sin(0.01 * k))
        if closed_loop:
            ids = f["ids"]
            for i in range(n):
                rec.log_v2x(k, t, "bsm", ids[i], k, t - lat[i], None if lost[i] else t, bool(lost[i]))
            for j, i in enumerate(commanded):
                rec.log_v2x(k, t, "cmd", ids[i], k, t - clat[j], None if clost[j] else t, bool(clost[j]))
            rec.log_cmd_age(k, t, [ids[i] for i in commanded], ages)
            n_messages += n + commanded.size
            if cand is not None:
                members, cands, chosen = cand
                pt = t + np.arange(0, 10.0, 0.5)
                rec.log_decision(k, t, k // DECISION_EVERY_STEPS, members[0], members, cands, chosen, pt, {m: 20.0 * (pt - t) + 500.0 for m in members})
        t_rec += time.perf_counter() - c0
    cpu_steps = time.process_time() - cpu0
    c0 = time.perf_counter()
    p0 = time.process_time()
    rec.close()
    close_s = time.perf_counter() - c0
    close_cpu_s = time.process_time() - p0
    t_rec += close_s
    wall = time.perf_counter() - wall0
    vehicles_present = float(np.mean([len(f["ids"]) for f in frames]))
    return {
        "size_mb": path.stat().st_size / 1e6,
        "record_ms_per_step": t_rec / steps * 1e3,
        "process_cpu_ms_per_step": cpu_steps / steps * 1e3,
        "close_s": close_s,
        "close_cpu_s": close_cpu_s,
        "wall_s": wall,
        "vehicles_mean": vehicles_present,
        "vehicles_total": world.next_id,
        "messages": n_messages,
        "flushes": rec.n_flushes,
    }


E2E_ARGS = ("--scenario", "scenario1", "--strategy", "no_control")
WALL_BUDGET_RATIO = 1.2  # issue 6: recording adds at most 20 % to the run's wall time


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_e2e(base: Path, duration_s: float, reps: int) -> dict:
    """`ecoramp run` with and without --no-record, alternating, in fresh processes."""
    cmd = [sys.executable, "-m", "sim_harness.cli", "run", *E2E_ARGS, "--duration", f"{duration_s:g}", "--quiet",
           "--no-progress"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(Path(__file__).resolve().parents[1]),
                                                                  os.environ.get("PYTHONPATH")) if p))
    runs: dict[str, list[dict]] = {"record": [], "no_record": []}
    load0 = os.getloadavg()
    for rep in range(reps):
        for mode in ("record", "no_record"):
            out = base / f"e2e_{mode}_{rep}"
            extra = [] if mode == "record" else ["--no-record"]
            c0, w0 = _children_cpu_s(), time.perf_counter()
            proc = subprocess.run([*cmd, "--out", str(out), *extra], env=env, capture_output=True, text=True)
            wall, cpu = time.perf_counter() - w0, _children_cpu_s() - c0
            if proc.returncode != 0:
                raise RuntimeError(f"ecoramp run failed ({proc.returncode}): {proc.stderr[-2000:]}")
            summary = json.loads((out / "summary.json").read_text())
            rrd = out / "recording.rrd"
            r = {"wall_s": wall, "summary_wall_s": summary["run"]["wall_s"], "cpu_s": cpu,
                 "rrd_mb": rrd.stat().st_size / 1e6 if rrd.exists() else 0.0}
            runs[mode].append(r)
            print(f"e2e {mode:9s} rep {rep}: {wall:6.2f} s wall, {r['summary_wall_s']:6.2f} s summary run.wall_s, "
                  f"{cpu:6.2f} s CPU (run + writer), recording {r['rrd_mb']:.1f} MB")
    keys = ("wall_s", "summary_wall_s", "cpu_s")
    med = {m: {k: statistics.median(r[k] for r in rs) for k in keys} for m, rs in runs.items()}
    best = {m: {k: min(r[k] for r in rs) for k in keys} for m, rs in runs.items()}  # least disturbed by load
    out = {
        "command": f"ecoramp run {' '.join(E2E_ARGS)} --duration {duration_s:g} [--no-record]",
        "reps": reps,
        "runs": runs,
        "median": med,
        "min": best,
        "wall_ratio": med["record"]["wall_s"] / med["no_record"]["wall_s"],
        "wall_ratio_min": best["record"]["wall_s"] / best["no_record"]["wall_s"],
        "summary_wall_ratio": med["record"]["summary_wall_s"] / med["no_record"]["summary_wall_s"],
        "cpu_ratio": med["record"]["cpu_s"] / med["no_record"]["cpu_s"],
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "budget_wall_ratio": WALL_BUDGET_RATIO,
    }
    out["within_wall_budget"] = out["wall_ratio"] <= WALL_BUDGET_RATIO
    print(f"e2e: recording costs x{out['wall_ratio']:.3f} process wall time (median of {reps}; budget "
          f"x{WALL_BUDGET_RATIO}; x{out['wall_ratio_min']:.3f} best of {reps}), x{out['summary_wall_ratio']:.3f} summary "
          f"run.wall_s, x{out['cpu_ratio']:.3f} CPU; "
          f"load average {load0[0]:.1f} -> {out['loadavg_end'][0]:.1f} on {os.cpu_count()} cores")
    return out


def run_harness(base: Path, duration_s: float) -> dict:
    """One recorded run in this process: the harness's own cost of recording, and the writer's
    CPU time (children's CPU of the recorded run minus that of an unrecorded one: netconvert)."""
    import sim_harness.run_recording as run_recording  # noqa: PLC0415
    from sim_harness.runner import run_scenario  # noqa: PLC0415
    from sim_harness.scenario import load_scenario  # noqa: PLC0415

    acc = {"log_cpu": 0.0, "log_wall": 0.0, "steps": 0, "close_wall": 0.0, "init_wall": 0.0}
    cls = run_recording.RunRecorder
    stats: dict = {}

    class Timed(cls):
        def __init__(self, ctx, world):
            w = time.perf_counter()
            super().__init__(ctx, world)
            acc["init_wall"] += time.perf_counter() - w

        def log_step(self, world, strategy):
            c, w = time.thread_time(), time.perf_counter()
            super().log_step(world, strategy)
            acc["log_cpu"] += time.thread_time() - c
            acc["log_wall"] += time.perf_counter() - w
            acc["steps"] += 1

        def close(self):
            w = time.perf_counter()
            try:
                super().close()
            finally:
                acc["close_wall"] += time.perf_counter() - w
                stats.update(self.stats)

    sc = load_scenario(E2E_ARGS[1]).with_duration(duration_s)
    c0 = _children_cpu_s()
    run_scenario(sc, E2E_ARGS[3], 1, base / "harness_norec", duration_s=duration_s, record=False, progress=False)
    other_cpu = _children_cpu_s() - c0  # netconvert
    run_recording.RunRecorder = Timed
    c0 = _children_cpu_s()
    try:
        summary = run_scenario(sc, E2E_ARGS[3], 1, base / "harness", duration_s=duration_s, record=True, progress=False)
    finally:
        run_recording.RunRecorder = cls
    writer_cpu = _children_cpu_s() - c0 - other_cpu
    n = max(acc["steps"], 1)
    out = {
        "steps": acc["steps"],
        "log_step_cpu_us": acc["log_cpu"] / n * 1e6,
        "log_step_wall_us": acc["log_wall"] / n * 1e6,
        "init_ms": acc["init_wall"] * 1e3,
        "close_wait_s": acc["close_wall"],
        "run_wall_s": summary["run"]["wall_s"],
        "run_us_per_step": summary["run"]["wall_s"] / n * 1e6,
        "writer": stats,
        "writer_cpu_s": writer_cpu,
    }
    print(f"harness: RunRecorder.log_step {out['log_step_cpu_us']:.1f} us CPU/step ({out['log_step_wall_us']:.1f} us wall) "
          f"vs {out['run_us_per_step']:.0f} us/step for the whole step; start {out['init_ms']:.1f} ms, close waits "
          f"{out['close_wait_s']:.2f} s; writer: start-up {stats.get('startup_s', float('nan')):.2f} s, "
          f"replay {stats.get('replay_s', float('nan')):.2f} s, close {stats.get('close_s', float('nan')):.2f} s, "
          f"{writer_cpu:.2f} s CPU in all (on the second core when one is free)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12000, help="simulation steps (Scenario 1: 12000)")
    ap.add_argument("--vehicles", type=float, default=150.0, help="mean vehicles present")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="directory to keep the .rrd files in")
    ap.add_argument("--flush-every-steps", type=int, default=None, help="Recorder flush_every_steps")
    ap.add_argument("--series-every-steps", type=int, default=None, help="Recorder series_every_steps")
    ap.add_argument("--series-flush-steps", type=int, default=None, help="Recorder series_flush_steps")
    ap.add_argument("--stages", default="truth,closed_loop,harness,e2e",
                    help="comma-separated subset of truth, closed_loop, harness, e2e")
    ap.add_argument("--e2e-duration", type=float, default=300.0, help="simulated seconds of the end-to-end runs")
    ap.add_argument("--e2e-reps", type=int, default=3, help="repetitions per mode (alternating)")
    args = ap.parse_args(argv)
    stages = [x.strip() for x in args.stages.split(",") if x.strip()]
    unknown = set(stages) - {"truth", "closed_loop", "harness", "e2e"}
    if unknown:
        ap.error(f"--stages: unknown {sorted(unknown)}")
    kwargs: dict = {}
    if args.flush_every_steps is not None:
        kwargs["flush_every_steps"] = args.flush_every_steps
    if args.series_every_steps is not None:
        kwargs["series_every_steps"] = args.series_every_steps
    if args.series_flush_steps is not None:
        kwargs["series_flush_steps"] = args.series_flush_steps
    out: dict = {"benchmark": "bench_recording", "steps": args.steps, "dt_s": DT, "recorder_kwargs": kwargs}
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for name, closed in (("truth", False), ("closed_loop", True)):
            if name not in stages:
                continue
            r = run_load(base / f"{name}.rrd", args.steps, args.vehicles, closed, args.seed, kwargs)
            full_run_mb = r["size_mb"] * 12000 / args.steps
            print(
                f"{name:12s} {r['size_mb']:8.1f} MB ({full_run_mb:.1f} MB scaled to 12000 steps), "
                f"{r['record_ms_per_step']:.3f} ms/step in Recorder (wall, incl. close {r['close_s']:.1f} s), "
                f"{r['process_cpu_ms_per_step']:.3f} ms/step process CPU, {r['vehicles_mean']:.0f} vehicles on average, "
                f"{r['vehicles_total']} vehicles, {r['messages']} V2X messages, {r['flushes']} flushes"
            )
            out[name] = {**r, "size_mb_per_12000_steps": full_run_mb}
        if "harness" in stages:
            out["harness"] = run_harness(base, args.e2e_duration)
        if "e2e" in stages:
            out["e2e"] = run_e2e(base, args.e2e_duration, args.e2e_reps)
    out["budget_size_mb"] = 100.0
    sized = [n for n in ("truth", "closed_loop") if n in out]
    if sized:
        out["within_size_budget"] = all(out[n]["size_mb_per_12000_steps"] <= 100.0 for n in sized)
    res_dir = Path(__file__).resolve().parent / "results"
    res_dir.mkdir(parents=True, exist_ok=True)
    line = json.dumps(out, sort_keys=True)
    (res_dir / "bench_recording.json").write_text(line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
