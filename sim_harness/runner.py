"""One run: World + strategy + metrics, the run directory, the end-of-run table.

Run directory (all written by `run_scenario`):
    config.toml           fully resolved configuration (scenario + run + strategy options)
    summary.json          metrics / safety / ramp / demand / cross_check / run (+ strategy sections)
    vehicles.csv          one row per vehicle that entered the network
    trajectories.parquet  per step and vehicle: step, t, vid, origin, x, y, s, edge, lane,
                          speed, accel, + the strategy's annotate() columns
    timeseries.csv        every simulated second: ramp queue, vehicles, mean speeds, ramp crossings
    tripinfo.xml          SUMO's own trip output (unfinished trips included, arrival -1)
    demand.rou.xml, network/, sumo.log   the exact SUMO inputs and SUMO's messages
"""

from __future__ import annotations

import csv
import json
import math
import signal
import sys
import time
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from messages.errors import UserError, writable_dir

from . import tomlw
from .metrics import M_PER_MILE, TIMESERIES_COLUMNS, VEHICLE_COLUMNS, Metrics
from .scenario import Scenario
from .strategies import RunContext, load_strategy, resolve_options
from .sumo import STEP_RULE, step_ok, sumo_version
from .world import ROUTES_FILE, SUMO_ERROR_LOG_FILE, SUMO_LOG_FILE, TRAJECTORY_FILE, TRIPINFO_FILE, World, preflight

OUTPUT_FILES = (
    "config.toml", "summary.json", "vehicles.csv", "timeseries.csv", TRAJECTORY_FILE, TRIPINFO_FILE,
    ROUTES_FILE, SUMO_LOG_FILE, SUMO_ERROR_LOG_FILE, "recording.rrd", "rsu.rrd", "decisions.jsonl",
    "rsu_stats.json", "agent_stats.jsonl", "rsu.log", "agents.log",
)


def tripinfo_cross_check(path: Path, metrics: Metrics) -> dict[str, Any]:
    """Compare the project's distance/time of completed trips with SUMO's tripinfo."""
    if not path.exists():
        return {"available": False}
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        return {"available": False, "error": str(exc)}
    index = metrics._index()
    d_err, t_err, d_sumo, t_sumo, d_own, t_own = [], [], 0.0, 0.0, 0.0, 0.0
    for ti in root.iter("tripinfo"):
        if float(ti.get("arrival", "-1")) < 0:
            continue
        k = index.get(ti.get("id"))
        if k is None or math.isnan(metrics.arrive_t[k]):
            continue
        rl, du = float(ti.get("routeLength")), float(ti.get("duration"))
        d_sumo += rl
        t_sumo += du
        d_own += metrics.dist[k]
        t_own += metrics.time[k]
        d_err.append(abs(metrics.dist[k] - rl))
        t_err.append(abs(metrics.time[k] - du))
    n = len(d_err)
    return {
        "available": True,
        "completed_trips": n,
        "vmt_mi_project": d_own / M_PER_MILE,
        "vmt_mi_tripinfo": d_sumo / M_PER_MILE,
        "vht_h_project": t_own / 3600.0,
        "vht_h_tripinfo": t_sumo / 3600.0,
        "max_abs_distance_err_m": max(d_err) if n else None,
        "max_abs_time_err_s": max(t_err) if n else None,
    }


def sumo_warning_counts(path: Path) -> dict[str, int]:
    """Counts of SUMO's own warnings by kind (from sumo-warnings.log)."""
    kinds = {"emergency_braking": "emergency braking", "emergency_stop": "emergency stop",
             "collision": "collision with", "teleport": "teleporting"}
    out = {k: 0 for k in kinds}
    out["total"] = 0
    if not path.exists():
        return out
    with open(path, errors="replace") as fh:
        for line in fh:
            if not line.startswith("Warning"):
                continue
            out["total"] += 1
            for k, pat in kinds.items():
                if pat in line:
                    out[k] += 1
    return out


def demand_section(world: World, metrics: Metrics, t_end: float) -> dict[str, Any]:
    d = world.demand
    sched = d.t
    due = sched < t_end
    departed = ~np.isnan(metrics.depart_t)
    delay = metrics.depart_t[departed] - sched[departed]
    waiting = due & ~departed
    latent = float(delay.sum() + (t_end - sched[waiting]).sum())
    return {
        "generated_main": int(np.count_nonzero(d.origin == 0)),
        "generated_ramp": int(np.count_nonzero(d.origin == 1)),
        "departed": int(departed.sum()),
        "waiting_at_end": int(waiting.sum()),
        "mean_insert_delay_s": float(delay.mean()) if delay.size else 0.0,
        "max_insert_delay_s": float(delay.max()) if delay.size else 0.0,
        "latent_delay_h": latent / 3600.0,
        "note": "insertion waits (SUMO delays an unsafe insertion) are not part of VHT; latent_delay_h sums them",
    }


def _write_csv(path: Path, rows: list[dict], columns: tuple[str, ...]) -> None:
    """The header always (a run stopped before its first row leaves a readable, empty table)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        w.writerows(rows)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _clean_json(o):
    """NaN/inf are not JSON: write them as null."""
    if isinstance(o, dict):
        return {k: _clean_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean_json(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def format_table(summary: dict) -> str:
    """A short table like the paper's Table II/III."""
    r = summary["run"]
    m = summary["metrics"]
    s = summary["safety"]
    rp = summary["ramp"]
    dm = summary.get("demand", {})
    head = (f"{r['scenario']} / {r['strategy']} / seed {r['seed']} / {r['simulated_s']:g} s simulated"
            f" in {r['wall_s']:.1f} s{'  [PARTIAL: interrupted]' if r.get('partial') else ''}")

    def f(x, fmt="{:8.2f}"):
        return fmt.format(x) if isinstance(x, (int, float)) and x is not None and math.isfinite(x) else "     n/a"

    lines = [head, f"{'':10s}{'Mobility (mph)':>16s}{'Fuel (mpg)':>12s}{'VMT (mi)':>10s}{'VHT (h)':>9s}{'SUMO mpg':>10s}{'veh':>6s}"]
    for key, label in (("overall", "Overall"), ("mainline", "Mainline"), ("ramp", "Ramp")):
        g = m[key]
        lines.append(f"{label:10s}{f(g['mobility_mph']):>16s}{f(g['fuel_mpg']):>12s}{f(g['vmt_mi']):>10s}"
                     f"{f(g['vht_h'], '{:7.2f}'):>9s}{f(g['sumo_fuel_mpg']):>10s}{g['vehicles']:>6d}")
    mg = s["min_gap_m"]
    # the zone test covers every vehicle; under control is the paper's constraint on the controlled strings
    gaps = f"Gap_min episodes {s['gap_violations']} in the zones"
    if "control" in summary:  # (the RSU's strategies)
        gaps += (f", {s['gap_violations_controlled']} under RSU control ({s['gap_violation_controlled_s']:.1f} s; "
                 f"{s['gap_inherited_controlled']} short when control began)")
    lines.append(f"safety: {s['collisions']} collisions, {gaps}, "
                 f"min gap {mg:.1f} m, {s['ttc_events']} TTC<{s['definitions']['ttc_threshold_s']:g}s events, "
                 f"{s['teleports']} teleports" if mg is not None else
                 f"safety: {s['collisions']} collisions, {gaps}, {s['teleports']} teleports")
    lines.append(f"ramp: throughput {rp['throughput_veh_h']:.0f} veh/h, max queue {rp['queue_max_veh']} veh "
                 f"({rp['queue_max_m']:.0f} m); insertion: mean delay {dm.get('mean_insert_delay_s', 0):.1f} s, "
                 f"{dm.get('waiting_at_end', 0)} waiting at end")
    return "\n".join(lines)


class _Terminate(Exception):
    pass


def _describe(exc: BaseException) -> str:
    """An error for summary.json: its type and its message (`RunFailure: pool worker w0 exited ...`)."""
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def run_scenario(
    scenario: Scenario,
    strategy: str,
    seed: int,
    out_dir: Path,
    *,
    duration_s: float | None = None,
    step_s: float = 0.1,
    options: dict[str, Any] | None = None,
    run_id: str | None = None,
    progress: bool | None = None,
    record: bool = False,
    sumo_extra: tuple[str, ...] = (),
    config_extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run one scenario with one strategy; write the run directory; return summary.json's dict.

    duration_s (default: the scenario's total) truncates the demand schedule (use
    Scenario.with_duration(..., scale=True) first to scale the phases instead).
    A KeyboardInterrupt or SIGTERM stops the run cleanly: everything finished is written and
    summary['run']['partial'] is True.
    """
    cls = load_strategy(strategy)
    opts = resolve_options(cls, strategy, options or {})
    duration = float(duration_s if duration_s is not None else scenario.total_s)
    if not duration > 0:
        raise UserError("--duration", "a positive number of seconds", duration_s)
    if not step_ok(step_s):
        raise UserError("--step", STEP_RULE, step_s)
    cls.check_run(opts, scenario, step_s)
    n_steps = int(round(duration / step_s))
    out_dir = Path(out_dir)
    preflight(scenario, sumo_extra)  # (a refused scenario leaves no directory behind)
    writable_dir(out_dir)  # before anything of a previous run is removed
    try:
        for name in OUTPUT_FILES:
            (out_dir / name).unlink(missing_ok=True)
        for old in [*out_dir.glob("rsu_stats.restart*.json"), *out_dir.glob("rsu_stats*.json.tmp"),
                    *out_dir.glob("rsu.restart*.rrd")]:
            old.unlink()  # (rsu.process.stats_file / recording_file of a restart; a killed RSU's unfinished write)
    except OSError as exc:
        raise UserError("--out", "a directory that can be created and written", f"{out_dir}: {exc.strerror}") from None
    run_id = run_id or f"{scenario.name}-{strategy}-seed{seed}-{uuid.uuid4().hex[:8]}"
    ctx = RunContext(scenario, int(seed), out_dir, run_id, strategy, duration, float(step_s), opts, record=record)
    config = {
        "run": {"scenario": scenario.name, "scenario_source": scenario.source, "strategy": strategy, "seed": int(seed),
                "duration_s": duration, "step_s": float(step_s), "run_id": run_id, "record": record,
                **(config_extra or {})},
        "strategy_options": opts,
        "scenario": scenario.to_dict(),
    }
    (out_dir / "config.toml").write_text(tomlw.dumps(config))

    if progress is None:
        progress = sys.stderr.isatty()
    wall0 = time.perf_counter()
    partial = False
    stopped_by: str | None = None  # the signal that stopped the run early
    error: BaseException | None = None
    world = World(scenario, seed, step_s, out_dir, list(sumo_extra), duration_s=duration)
    metrics = Metrics(scenario, world.network, world.demand, world.dt)
    strat = cls()
    recorder = None
    old_term, old_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    # The signals taken. A handler's exception raised while this thread runs a callback that catches
    # everything (Zenoh runs a local subscriber's callback on the publishing thread) is lost there:
    # the step loop raises it again.
    stop: list[type[BaseException]] = []

    def _raising(exc: type[BaseException]):
        def handler(signum, frame):
            stop.append(exc)
            raise exc()
        return handler

    bar = None
    extra: dict[str, Any] = {}
    try:
        signal.signal(signal.SIGTERM, _raising(_Terminate))
        if old_int is signal.default_int_handler:  # (a caller that ignores Ctrl-C keeps ignoring it)
            signal.signal(signal.SIGINT, _raising(KeyboardInterrupt))
        if record:
            recorder = _make_recorder(ctx, world)
        strat.start(world, ctx)
        if progress:
            from tqdm import tqdm  # noqa: PLC0415

            bar = tqdm(total=n_steps, unit="step", desc=f"{scenario.name}/{strategy}", mininterval=0.5, leave=False)
        for k in range(n_steps):
            if stop:
                raise stop[0]()
            strat.before_step(world)
            ev = world.step()
            metrics.update(world.frame, ev, getattr(strat, "under_control", None))
            strat.after_step(world, ev)
            if recorder is not None:
                recorder.log_step(world, strat)
            if bar is not None and k % 10 == 9:
                bar.update(10)
    except (KeyboardInterrupt, _Terminate) as exc:
        partial = True
        stopped_by = "SIGTERM" if isinstance(exc, _Terminate) else "SIGINT"
    except BaseException as exc:  # still write what we have, then re-raise
        partial = True
        error = exc
    finally:
        # a second Ctrl-C or a SIGTERM while the run is being wound up must not lose its files
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if bar is not None:
            bar.close()
        try:
            extra = strat.finish(world) or {}
        except Exception as exc:  # a failing finish must not lose the run's data
            extra = {"strategy_finish_error": repr(exc)}
            if error is None:
                error = exc
        world_error = None
        try:
            world.close()
        except Exception as exc:  # nor a failing parquet close the summary and the CSVs
            world_error = exc
            error = error or exc
    try:
        wall = time.perf_counter() - wall0
        summary = metrics.summary()
        summary["safety"]["sumo_warnings"] = sumo_warning_counts(out_dir / SUMO_ERROR_LOG_FILE)
        summary["demand"] = demand_section(world, metrics, metrics.t)
        summary["cross_check"] = tripinfo_cross_check(out_dir / TRIPINFO_FILE, metrics)
        summary["run"] = {
            "scenario": scenario.name,
            "strategy": strategy,
            "seed": int(seed),
            "duration_s": duration,
            "simulated_s": round(metrics.t, 6),  # (a sum of steps: 7.300000000000001)
            "step_s": float(step_s),
            "steps": metrics.steps,
            "wall_s": wall,
            "wall_per_sim_s": wall / metrics.t if metrics.t > 0 else None,
            "partial": partial,
            "stopped_by": stopped_by,
            "run_id": run_id,
            "sumo_version": sumo_version(),
            "out_dir": str(out_dir),
        }
        for key, section in extra.items():  # a strategy adds sections, and keys to the runner's own
            if isinstance(section, dict) and isinstance(summary.get(key), dict):
                for k, v in section.items():
                    summary[key].setdefault(k, v)
            else:
                summary.setdefault(key, section)
        if recorder is not None:
            try:
                try:
                    if hasattr(recorder, "log_summary"):
                        recorder.log_summary(summary)
                finally:
                    recorder.close()
            except Exception as exc:  # the recording failed: the run's own files are still written
                error = error or exc
                summary["run"]["recording_error"] = str(exc)
        if error is not None:
            summary["run"]["error"] = _describe(error)
        if world_error is not None and world_error is not error:  # (trajectories.parquet may be incomplete)
            summary["run"]["world_close_error"] = _describe(world_error)
        (out_dir / "summary.json").write_text(json.dumps(_clean_json(summary), indent=2, default=_json_default) + "\n")
        _write_csv(out_dir / "vehicles.csv", metrics.vehicle_rows(), VEHICLE_COLUMNS)
        _write_csv(out_dir / "timeseries.csv", metrics.timeseries_rows(), TIMESERIES_COLUMNS)
    finally:
        for sig, handler in ((signal.SIGINT, old_int), (signal.SIGTERM, old_term)):
            if handler is not None:  # (None: installed outside Python, cannot be put back)
                signal.signal(sig, handler)
    if error is not None:
        raise error
    return summary


def _make_recorder(ctx: RunContext, world: World):
    """The harness's part of the run's Rerun recording (recording.rrd), written by a separate
    writer process (sim_harness.run_recording): the harness itself never imports rerun."""
    from .run_recording import RunRecorder  # noqa: PLC0415  (only when recording)

    return RunRecorder(ctx, world)
