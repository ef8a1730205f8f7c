"""`ecoramp study STUDY.toml [--out DIR] [--workers N] [--resume]`: where the no-delay assumption breaks.

The paper assumes "no communication delay or package loss". A study sweeps the V2X impairment
(one-way latency and jitter per direction, loss model, loss rate, burst length), the agents'
command timeout and fallback on/off, crossed with strategies and seeds; it runs every run in
its own process (libsumo is a per-process singleton), a bounded number at a time, and writes

    study.toml, study.json   the study file as given and the resolved plan (every run and its key)
    runs/<scenario>_<strategy>_s<seed>_<key>/   one `ecoramp run` directory per run, plus run.json (its
                             resolved config and the code fingerprint), worker.log, failed.json if it failed
    journal.jsonl            one line per run start / end (the resume test counts these)
    results.parquet/.csv     one row per run: configuration, status, per-run metrics
    aggregate.parquet/.csv   mean and 95 % CI across seeds (Student t) per configuration
    critical.csv             critical value per swept axis and series (see `critical_values`)
    plots/*.png              each metric against each swept latency / loss axis, CI bands
    report.md                the critical latency and loss, the aggregate table, the plots

A run is keyed by a stable hash of its resolved configuration (scenario after shortening,
strategy, seed, duration, step, every strategy option with its default); with --resume a run
whose summary.json exists with run.partial = false is kept and skipped (whatever code produced
it: report.md warns when runs of different code fingerprints are mixed). A crashed run is
recorded as failed with its error and the others go on; --resume retries it. Ctrl-C or SIGTERM
stops the running runs cleanly (each worker has its own session and gets one SIGINT from the
study; its RSU and agents stop too) and writes the outputs so far.

Study file (see studies/quick.toml for a commented example):

    [study]    name, description, scenario = NAME|PATH or scenarios = [..] (built-in names or
               paths relative to the file), duration_s, scale_phases, step_s, seeds = [..], strategies = [..],
               workers, run_timeout_s, degradation_pct (5: the "5 % worse than ideal" rule)
    [options]  fixed options of the impaired strategies (any `ecoramp run --opt` key of
               optimal_control, e.g. placement = "pooled"); the sweeps override them
    [sweep] or [[sweep]]   one grid, or several whose runs are united (deduplicated):
               every key a list of values; a grid is the cartesian product of its keys.
               Keys: uplink_/downlink_ + latency_ms, jitter_ms, jitter_dist, loss,
               loss_rate, burst_len; the same six without prefix set both directions;
               cmd_timeout_s, fallback, policy.

Baseline strategies (no_control, ramp_metering, alinea) have no radio link: they ignore the
sweep and run once per seed. For every impaired run the study adds the ideal run of the same
strategy, seed and control settings (all link keys at their ideal defaults): the reference of
the "5 % worse than ideal" rule. A loss rate of 0 means loss model "none" (burst length 1) and
a jitter of 0 means the default jitter distribution, so equal runs are run once.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from messages.errors import SEED_MAX, UserError, is_seed, read_utf8, writable_dir
from messages.impairment import JITTER_DISTS, LOSS_MODELS
from messages.schema import CMD_VALIDITY_MAX_S

from .interrupts import signals_held
from .sumo import STEP_MIN_S, STEP_RULE, step_ok, whole_steps

# part of every run key: bump when the meaning of a resolved config changes, or what a run of it does
# (2: under RSU control includes fallback steps -- metric and lane discipline -- so impaired runs differ)
PLAN_VERSION = 2
CI_LEVEL = 0.95  # two-sided confidence level of the aggregate's intervals
DEGRADATION_PCT = 5.0  # %: "mobility or fuel more than 5 % worse than the ideal run" (issue 7)
STOP_GRACE_S = 30.0  # s (wall): a stopped run writes its partial results, then SIGKILL
POLL_S = 0.2  # s (wall) between checks of the running workers

LINKS = ("uplink", "downlink")
LINK_KEYS = ("latency_ms", "jitter_ms", "jitter_dist", "loss", "loss_rate", "burst_len")
CONTROL_KEYS = ("cmd_timeout_s", "fallback", "policy")
LINK_OPTIONS = tuple(f"{ln}_{k}" for ln in LINKS for k in LINK_KEYS)  # the strategy's per-link option keys
SWEEP_KEYS = (*LINK_KEYS, *LINK_OPTIONS, *CONTROL_KEYS)
POLICIES = ("optimal", "fcfs")
LINK_DEFAULTS = {"latency_ms": 0.0, "jitter_ms": 0.0, "jitter_dist": "normal", "loss": "none",
                 "loss_rate": 0.0, "burst_len": 1.0}
# axes along which a larger value is a worse link: critical values are computed along these
LATENCY_AXES = ("latency_ms", "uplink_latency_ms", "downlink_latency_ms")
LOSS_AXES = ("loss_rate", "uplink_loss_rate", "downlink_loss_rate")
CRITICAL_AXES = (*LATENCY_AXES, *LOSS_AXES, "jitter_ms", "uplink_jitter_ms", "downlink_jitter_ms",
                 "burst_len", "uplink_burst_len", "downlink_burst_len")
PLOT_AXES = (*CRITICAL_AXES, "cmd_timeout_s")

# key -> (kind, test, expected)   kind: num | bool | str
_VALUE_RULES: dict[str, tuple[str, Any, str]] = {
    "latency_ms": ("num", lambda v: v >= 0, "a list of numbers >= 0"),
    "jitter_ms": ("num", lambda v: v >= 0, "a list of numbers >= 0"),
    "loss_rate": ("num", lambda v: 0 <= v < 1, "a list of numbers in [0, 1)"),
    "burst_len": ("num", lambda v: v >= 1, "a list of numbers >= 1"),
    "jitter_dist": ("str", lambda v: v in JITTER_DISTS, "a list of " + ", ".join(repr(x) for x in JITTER_DISTS)),
    "loss": ("str", lambda v: v in LOSS_MODELS, "a list of " + ", ".join(repr(x) for x in LOSS_MODELS)),
    "cmd_timeout_s": ("num", lambda v: 0 < v <= CMD_VALIDITY_MAX_S, f"a list of numbers in (0, {CMD_VALIDITY_MAX_S:g}]"),
    "fallback": ("bool", lambda v: True, "a list of booleans (true, false)"),
    "policy": ("str", lambda v: v in POLICIES, "a list of " + ", ".join(repr(x) for x in POLICIES)),
}

# per-run metrics: column -> (summary.json path or derived, help); order = column order
METRICS: dict[str, str] = {
    "mobility_mph": "overall mobility VMT/VHT (mph)",
    "fuel_mpg": "overall fuel economy, eq. (8) (mpg)",
    "main_mobility_mph": "mainline mobility (mph)",
    "main_fuel_mpg": "mainline fuel economy (mpg)",
    "ramp_mobility_mph": "ramp mobility (mph)",
    "ramp_fuel_mpg": "ramp fuel economy (mpg)",
    "vmt_mi": "vehicle-miles travelled",
    "vht_h": "vehicle-hours travelled",
    "collisions": "vehicle pairs SUMO reported colliding",
    "gap_violations": "Gap_min episodes, any follower in the control/merging zones",
    "gap_violations_controlled": "Gap_min episodes of followers under RSU control (the paper's constraint)",
    "gap_violation_s": "follower-seconds below Gap_min in the control/merging zones (s)",
    "gap_violation_controlled_s": "follower-seconds below Gap_min under RSU control (s)",
    "gap_inherited_controlled": "followers whose RSU control began below Gap_min (not counted as episodes)",
    "min_gap_m": "smallest bumper-to-bumper gap (m)",
    "min_time_headway_s": "smallest time headway gap/v (s)",
    "ttc_events": "episodes of time-to-collision < 1.5 s",
    "cmd_age_p50_ms": "command age when applied, median (ms)",
    "cmd_age_p99_ms": "command age when applied, 99th percentile (ms)",
    "aoi_p50_ms": "BSM age of information at the RSU, median (ms)",
    "aoi_p99_ms": "BSM age of information at the RSU, 99th percentile (ms)",
    "bsm_delivered_ratio": "BSMs delivered / BSMs sent (those still in flight at the run's end count as not delivered)",
    "cmd_delivered_ratio": "commands delivered / commands sent (also those to vehicles that left, and in flight at the end)",
    "cmd_late": "commands that arrived after their validity",
    "fallback_share": "fallback steps / (commanded + fallback + autonomous) vehicle-steps",
    "rsu_compute_p99_ms": "RSU decision wall time, 99th percentile (ms; depends on the machine's load)",
    "rsu_over_period": "RSU decisions longer than the control period (late in realtime; machine load)",
    "mobility_vs_ideal_pct": "overall mobility change vs the ideal run, same strategy and seed (%)",
    "fuel_vs_ideal_pct": "overall mpg change vs the ideal run, same strategy and seed (%)",
    "wall_s": "wall time of the run (s)",
}
PLOT_METRICS = ("mobility_mph", "fuel_mpg", "mobility_vs_ideal_pct", "fuel_vs_ideal_pct", "gap_violations_controlled",
                "gap_violation_controlled_s", "gap_violation_s", "collisions", "min_time_headway_s",
                "cmd_age_p50_ms", "cmd_age_p99_ms", "aoi_p50_ms", "aoi_p99_ms", "bsm_delivered_ratio",
                "cmd_delivered_ratio", "fallback_share")
# report.md's Aggregate table: metric -> column header (one mapping, so the two cannot part)
REPORT_HEADS = {
    "mobility_mph": "mobility mph", "fuel_mpg": "mpg", "mobility_vs_ideal_pct": "Δ mobility vs ideal %",
    "fuel_vs_ideal_pct": "Δ mpg vs ideal %", "gap_violations_controlled": "Gap_min episodes (ctrl)",
    "gap_violation_controlled_s": "Gap_min s (ctrl)", "gap_violation_s": "Gap_min s (zones)",
    "collisions": "collisions", "min_time_headway_s": "min headway s", "cmd_age_p50_ms": "cmd age p50 ms",
    "cmd_age_p99_ms": "cmd age p99 ms", "aoi_p50_ms": "AoI p50 ms", "aoi_p99_ms": "AoI p99 ms",
    "bsm_delivered_ratio": "BSM delivered", "cmd_delivered_ratio": "cmd delivered", "fallback_share": "fallback share",
}
REPORT_METRICS = tuple(REPORT_HEADS)
PARAM_COLUMNS = (*LINK_OPTIONS, *CONTROL_KEYS, "placement", "clock")
SYMMETRIC_COLUMNS = ("latency_ms", "jitter_ms", "loss_rate", "burst_len")  # set when both links agree
CRITERIA = ("gap", "collision", "mobility", "fuel")  # the critical-value rule (issue 7)
EXCESS = ("gap_excess", "collision_excess")  # worse than the ideal run of the same seed (controller aside)
RELATIVE = (*EXCESS, "mobility", "fuel")  # the rule "beyond what the ideal run already shows"
CRITERIA_TEXT = {"gap": "Gap_min violated", "collision": "collision", "mobility": "mobility", "fuel": "fuel",
                 "gap_excess": "more Gap_min violations than ideal", "collision_excess": "more collisions than ideal"}


# ============================================================================ study file


@dataclass(frozen=True)
class Grid:
    """One [sweep] table: keys (study names, file order) and their value lists."""

    name: str
    where: str  # "sweep" or "sweep[i]" (for error messages)
    values: dict[str, list]

    @property
    def axes(self) -> list[str]:
        """Numeric keys with more than one value: what the plots put on the x axis."""
        return [k for k, v in self.values.items() if k in PLOT_AXES and len(v) > 1]

    @property
    def critical_axes(self) -> list[str]:
        """The link axes critical values are stated along: those with more than one value, else (a
        one-point sweep, e.g. `loss_rate = [0.3]`, compared with the ideal runs alone) its keys set
        off their ideal value."""
        multi = [k for k in self.axes if k in CRITICAL_AXES]
        return multi or [k for k, v in self.values.items()
                         if k in CRITICAL_AXES and v[0] != LINK_DEFAULTS[_base_key(k)]]


@dataclass
class Study:
    path: Path
    name: str
    description: str
    scenario_specs: list[str]  # as written in the file
    scenarios: list[Any]  # sim_harness.scenario.Scenario, shortened; crossed with strategies and seeds
    duration_s: float
    scale_phases: bool
    step_s: float
    seeds: list[int]
    strategies: list[str]
    impaired: list[str]  # strategies with a radio link (OPTIONS has uplink_latency_ms)
    options: dict[str, Any]  # [options], expanded to per-link names
    options_where: dict[str, str]  # option key -> field it came from
    grids: list[Grid]
    workers: int | None
    run_timeout_s: float
    degradation_pct: float
    text: str


def _expected_list(where: str, raw: Any, key: str) -> list:
    kind, test, expected = _VALUE_RULES[key]
    if not isinstance(raw, list) or not raw:
        raise UserError(where, expected, raw)
    out = []
    for v in raw:
        if kind == "num":
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and test(v)
            v = float(v) if ok else v
        elif kind == "bool":
            ok = isinstance(v, bool)
        else:
            ok = isinstance(v, str) and test(v)
        if not ok:
            raise UserError(where, expected, v)
        if v in out:
            raise UserError(where, f"{expected} without repeats", v)
        out.append(v)
    return out


def _base_key(key: str) -> str:
    for ln in LINKS:
        if key.startswith(ln + "_"):
            return key[len(ln) + 1:]
    return key


def _expand(key: str) -> list[str]:
    """Study key -> strategy option keys (a key without link prefix sets both links)."""
    return [f"{ln}_{key}" for ln in LINKS] if key in LINK_KEYS else [key]


def _number(where: str, v: Any, lo: float, hi: float | None = None, *, lo_open: bool = False) -> float:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > lo if lo_open else v >= lo) \
        and (hi is None or v <= hi)
    if not ok:
        rng = f"{'>' if lo_open else '>='} {lo:g}" + (f" and <= {hi:g}" if hi is not None else "")
        raise UserError(where, f"a number {rng}", v)
    return float(v)


def parse_study(text: str, path: Path) -> Study:
    """Parse and validate a study file's text (errors name the field: `sweep.loss_rate`)."""
    from .scenario import load_scenario  # noqa: PLC0415
    from .strategies import STRATEGIES, load_strategy  # noqa: PLC0415
    from .world import preflight  # noqa: PLC0415

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(str(path), "a valid TOML study file", str(exc)) from None
    for key in data:
        if key not in ("study", "options", "sweep"):
            raise UserError(key, "one of the tables [study], [options], [sweep]", key)
    st = data.get("study")
    if not isinstance(st, dict):
        raise UserError("study", "a [study] table (scenario, seeds, strategies, ...)", st)
    allowed = {"name", "description", "scenario", "scenarios", "duration_s", "scale_phases", "step_s", "seeds", "strategies",
               "workers", "run_timeout_s", "degradation_pct"}
    for key in st:
        if key not in allowed:
            raise UserError(f"study.{key}", f"one of {', '.join(sorted(allowed))}", key)
    name = st.get("name", path.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise UserError("study.name", "a name of letters, digits, '_', '.', '-'", name)
    desc = st.get("description", "")
    if not isinstance(desc, str):
        raise UserError("study.description", "a string", desc)
    if ("scenario" in st) == ("scenarios" in st):
        raise UserError("study.scenario", "either scenario = NAME|PATH or scenarios = [NAME|PATH, ...]",
                        st.get("scenario", st.get("scenarios")))
    specs = [st["scenario"]] if "scenario" in st else st["scenarios"]
    fld = "study.scenario" if "scenario" in st else "study.scenarios"
    if not isinstance(specs, list) or not specs or not all(isinstance(x, str) and x for x in specs):
        raise UserError(fld, "a built-in scenario name (scenario1, scenario2) or a path to a .toml file"
                        + (" (a non-empty list of them)" if fld.endswith("s") else ""), st.get("scenario", st.get("scenarios")))
    scale = st.get("scale_phases", False)
    if not isinstance(scale, bool):
        raise UserError("study.scale_phases", "true or false", scale)
    step = _number("study.step_s", st.get("step_s", 0.1), STEP_MIN_S, 1.0)
    if not step_ok(step):
        raise UserError("study.step_s", STEP_RULE, step)
    if "duration_s" not in st and scale:
        raise UserError("study.scale_phases", "to be used with study.duration_s", scale)
    duration = _number("study.duration_s", st["duration_s"], step) if "duration_s" in st else None
    if duration is not None and not whole_steps(duration, step):
        raise UserError("study.duration_s", f"a whole number of steps ({step:g} s)", duration)
    scenarios = []
    for spec in specs:
        if spec.endswith(".toml") and not Path(spec).is_absolute():
            spec = str((path.parent / spec).resolve())  # relative to the study file
        sc = load_scenario(spec, field_name=fld)
        if duration is not None:
            sc = sc.with_duration(duration, scale=scale)
        elif scenarios and sc.total_s != scenarios[0].total_s:
            raise UserError("study.duration_s", "a duration (the scenarios' own lengths differ)", None)
        if any(x.name == sc.name for x in scenarios):
            raise UserError(fld, "scenarios with distinct names", sc.name)
        preflight(sc)  # what only SUMO judges, before any run starts
        scenarios.append(sc)
    if duration is None:
        duration = scenarios[0].total_s
    seeds = st.get("seeds")
    if (not isinstance(seeds, list) or not seeds
            or not all(is_seed(s) for s in seeds)):
        raise UserError("study.seeds", f"a non-empty list of integers 0 .. {SEED_MAX}", seeds)
    if len(set(seeds)) != len(seeds):
        raise UserError("study.seeds", "a list without repeats", seeds)
    strategies = st.get("strategies")
    if not isinstance(strategies, list) or not strategies or not all(isinstance(s, str) for s in strategies):
        raise UserError("study.strategies", f"a non-empty list of {', '.join(STRATEGIES)}", strategies)
    impaired = []
    for s in strategies:
        if s not in STRATEGIES:
            raise UserError("study.strategies", f"a list of {', '.join(STRATEGIES)}", s)
        if strategies.count(s) > 1:
            raise UserError("study.strategies", "a list without repeats", s)
        cls = load_strategy(s)
        if "uplink_latency_ms" in getattr(cls, "OPTIONS", {}):
            impaired.append(s)
    workers = st.get("workers")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise UserError("study.workers", "an integer >= 1", workers)
    timeout = _number("study.run_timeout_s", st.get("run_timeout_s", 0.0), 0.0)
    degr = _number("study.degradation_pct", st.get("degradation_pct", DEGRADATION_PCT), 0.0, 100.0, lo_open=True)

    options, options_where = _parse_options(data.get("options", {}), impaired)
    grids = _parse_grids(data.get("sweep"))
    if grids and not impaired:
        raise UserError("sweep", "a study with an impaired strategy (optimal_control, optimal_control_inproc) in "
                        "study.strategies; baselines have no radio link", [g.name for g in grids])
    study = Study(path=path, name=name, description=desc, scenario_specs=list(specs), scenarios=scenarios, duration_s=duration,
                  scale_phases=scale, step_s=step, seeds=list(seeds), strategies=list(strategies), impaired=impaired,
                  options=options, options_where=options_where, grids=grids, workers=workers,
                  run_timeout_s=timeout, degradation_pct=degr, text=text)
    plan(study)  # every combination must be a valid run: fail here, not after hours
    return study


def _parse_options(raw: Any, impaired: list[str]) -> tuple[dict[str, Any], dict[str, str]]:
    from .strategies import convert_option, load_strategy  # noqa: PLC0415

    if not isinstance(raw, dict):
        raise UserError("options", "a table of strategy options", raw)
    if raw and not impaired:
        raise UserError("options", "a study with an impaired strategy in study.strategies", sorted(raw))
    kinds: dict[str, type] = {}
    for s in impaired:
        kinds.update({k: spec[0] for k, spec in load_strategy(s).OPTIONS.items()})
    out, where = {}, {}
    for key, value in raw.items():
        if key in LINK_KEYS:
            targets = _expand(key)
        elif key in kinds:
            targets = [key]
        else:
            raise UserError(f"options.{key}", f"an option of {', '.join(impaired)} "
                            f"({', '.join(sorted(set(kinds) | set(LINK_KEYS)))})", key)
        if isinstance(value, (dict, list)):
            raise UserError(f"options.{key}", "a single value (sweep lists go in [sweep])", value)
        try:  # typed TOML (the string forms are for `ecoramp run --opt` only)
            convert_option(key, kinds[targets[0]], value, typed=True)
        except UserError as exc:
            raise UserError(f"options.{key}", exc.expected, exc.got) from None
        for t in targets:
            out[t] = value
            where[t] = f"options.{key}"
    return out, where


def _parse_grids(raw: Any) -> list[Grid]:
    if raw is None:
        return []
    tables = [("sweep", raw)] if isinstance(raw, dict) else None
    if isinstance(raw, list) and raw and all(isinstance(t, dict) for t in raw):
        tables = [(f"sweep[{i}]", t) for i, t in enumerate(raw)]
    if tables is None:
        raise UserError("sweep", "a [sweep] table or [[sweep]] tables", raw)
    grids, names = [], set()
    for where, table in tables:
        name = table.get("name", where.replace("[", "").replace("]", ""))
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise UserError(f"{where}.name", "a name of letters, digits, '_', '.', '-'", name)
        if name in names:
            raise UserError(f"{where}.name", "a name not used by another sweep", name)
        names.add(name)
        values: dict[str, list] = {}
        for key, val in table.items():
            if key == "name":
                continue
            if key not in SWEEP_KEYS:
                raise UserError(f"{where}.{key}", f"one of {', '.join(SWEEP_KEYS)}", key)
            values[key] = _expected_list(f"{where}.{key}", val, _base_key(key))
        for k in LINK_KEYS:
            both = [f"{ln}_{k}" for ln in LINKS if f"{ln}_{k}" in values]
            if k in values and both:
                raise UserError(f"{where}.{both[0]}", f"not together with {where}.{k} (which sets both links)", both[0])
        if not values:
            raise UserError(where, "at least one swept key", table)
        grids.append(Grid(name, where, values))
    return grids


def load_study(path: str | Path) -> Study:
    p = Path(path)
    if p.suffix != ".toml" or not p.is_file():
        raise UserError("STUDY", "a path to an existing .toml study file", str(path))
    return parse_study(read_utf8(p, str(p), "TOML"), p)


# ============================================================================ plan


@dataclass
class RunSpec:
    """One run of the study: a resolved configuration and its key."""

    key: str
    scenario: Any  # Scenario (shortened)
    strategy: str
    seed: int
    options: dict[str, Any]  # every strategy option, resolved (defaults included)
    impaired_strategy: bool
    ideal: bool  # an impaired strategy with every link key at its ideal default
    ideal_key: str | None = None  # the ideal run of the same strategy/seed/control settings
    points: list[tuple[str, dict]] = field(default_factory=list)  # (grid name, study-key combo)

    @property
    def label(self) -> str:
        return f"{self.scenario.name}_{self.strategy}_s{self.seed}_{self.key[:12]}"


def _normalize(opts: dict[str, Any], where: dict[str, str]) -> None:
    """Equal runs get equal configs: a loss rate of 0 is loss model "none" with burst length 1, and a
    jitter of 0 has no distribution (every jitter_dist then gives delay = latency). The names it
    replaces are checked first: a misspelt one must not pass because its run did not need it."""
    for ln in LINKS:
        for key, allowed in (("loss", LOSS_MODELS), ("jitter_dist", JITTER_DISTS)):
            v = opts.get(f"{ln}_{key}")
            if v is not None and v not in allowed:
                raise UserError(where.get(f"{ln}_{key}", f"options.{ln}_{key}"), f"one of {', '.join(allowed)}", v)
        if opts.get(f"{ln}_loss_rate", 0.0) == 0.0:
            opts[f"{ln}_loss"] = "none"
            opts[f"{ln}_burst_len"] = 1.0
        if opts.get(f"{ln}_jitter_ms", 0.0) == 0.0:
            opts[f"{ln}_jitter_dist"] = "normal"


def _check_links(opts: dict[str, Any], where: dict[str, str]) -> None:
    """The link rules of messages.impairment, in the study's units (ms) and field names."""
    for ln in LINKS:
        g = lambda k: opts.get(f"{ln}_{k}", LINK_DEFAULTS[k])  # noqa: E731
        w = lambda k: where.get(f"{ln}_{k}", f"options.{ln}_{k}")  # noqa: E731
        if g("latency_ms") > 60_000 or g("jitter_ms") > 60_000:
            k = "latency_ms" if g("latency_ms") > 60_000 else "jitter_ms"
            raise UserError(w(k), "values <= 60000 ms", g(k))
        if g("jitter_dist") == "uniform" and g("jitter_ms") > g("latency_ms"):
            raise UserError(w("jitter_ms"), f"<= latency_ms ({g('latency_ms'):g}) for uniform jitter "
                            "(delay = latency +- jitter)", g("jitter_ms"))
        if g("loss") == "none" and g("loss_rate") > 0:
            raise UserError(w("loss_rate"), "0 with loss model 'none' (set loss to 'bernoulli' or 'gilbert_elliott')",
                            g("loss_rate"))
        if g("loss") != "gilbert_elliott" and g("burst_len") != 1.0:
            raise UserError(w("burst_len"), "1 unless loss is 'gilbert_elliott' (Bernoulli loss has no burst "
                            "parameter: sweep each loss model in its own [[sweep]])", g("burst_len"))
        if g("loss") == "gilbert_elliott":
            b = g("burst_len")
            if g("loss_rate") > b / (b + 1.0):
                raise UserError(w("loss_rate"), f"<= burst_len/(burst_len+1) = {b / (b + 1):.4g} for Gilbert-Elliott "
                                f"with burst_len {b:g}", g("loss_rate"))


_IMPAIRMENT_FIELDS = {"latency_s": "latency_ms", "jitter_s": "jitter_ms"}  # messages.impairment -> study


def _resolve(strategy: str, raw: dict[str, Any], where: dict[str, str], scenario, step_s: float) -> dict[str, Any]:
    """Resolved options of one run of `scenario` at step `step_s` (UserError names the study field that set a
    bad value)."""
    from .closed_loop import impairment_from_options  # noqa: PLC0415
    from .strategies import load_strategy, resolve_options  # noqa: PLC0415

    cls = load_strategy(strategy)
    own = {k: v for k, v in raw.items() if k in cls.OPTIONS}
    _check_links(own, where)
    try:
        opts = resolve_options(cls, strategy, own)
        if "uplink_latency_ms" in cls.OPTIONS:
            impairment_from_options(opts)
        cls.check_run(opts, scenario, step_s)  # (as run_scenario does: here, before the first run)
    except UserError as exc:
        # "--opt cmd_timeout_s" (strategies) or "--opt.uplink.latency_s" (messages.impairment)
        m = re.match(r"--opt[ .](\w+)(?:\.(\w+))?", exc.field)
        key = m.group(1) if m else ""
        if m and m.group(2):
            key = f"{m.group(1)}_{_IMPAIRMENT_FIELDS.get(m.group(2), m.group(2))}"
        raise UserError(where.get(key, f"options.{key}" if key else exc.field), exc.expected, exc.got) from None
    return opts


def run_key(study: Study, scenario, strategy: str, seed: int, options: dict[str, Any]) -> str:
    """Stable hash of a run's resolved configuration (what --resume matches)."""
    cfg = {"plan_version": PLAN_VERSION, "scenario": scenario.to_dict(), "strategy": strategy, "seed": seed,
           "duration_s": study.duration_s, "step_s": study.step_s, "options": options}
    blob = json.dumps(cfg, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def plan(study: Study) -> list[RunSpec]:
    """Every run of the study, deduplicated, in run order: per seed and scenario, baselines, ideal runs,
    grid points (so an early stop still covers every configuration of the first seeds)."""
    from .strategies import load_strategy  # noqa: PLC0415

    runs: dict[str, RunSpec] = {}
    order: list[tuple[int, int, int, str]] = []  # (seed index, scenario index, class, key)

    def add(strategy: str, seed_i: int, raw: dict, where: dict, cls_rank: int) -> RunSpec:
        seed = study.seeds[seed_i]
        opts = _resolve(strategy, raw, where, sc, study.step_s)
        key = run_key(study, sc, strategy, seed, opts)
        if key not in runs:
            impaired = strategy in study.impaired
            defaults = load_strategy(strategy).OPTIONS
            ideal = impaired and all(opts[k] == defaults[k][1] for k in LINK_OPTIONS)
            runs[key] = RunSpec(key, sc, strategy, seed, opts, impaired, ideal)
            order.append((seed_i, sc_i, cls_rank, key))
        return runs[key]

    for si, (sc_i, sc) in itertools.product(range(len(study.seeds)), enumerate(study.scenarios)):
        for s in study.strategies:
            if s not in study.impaired:
                add(s, si, {}, {}, 0)
        for s in study.impaired:
            points = []
            for g in study.grids:
                keys = list(g.values)
                for combo_vals in itertools.product(*(g.values[k] for k in keys)):
                    combo = dict(zip(keys, combo_vals))
                    raw, where = dict(study.options), dict(study.options_where)
                    for k, v in combo.items():
                        for t in _expand(k):
                            raw[t] = v
                            where[t] = f"{g.where}.{k}"
                    _normalize(raw, where)
                    points.append((g.name, combo, raw, where))
            if not study.grids:
                base = dict(study.options)
                _normalize(base, study.options_where)
                points.append(("", {}, base, dict(study.options_where)))
            for gname, combo, raw, where in points:
                ideal_raw = {k: v for k, v in raw.items() if k not in LINK_OPTIONS}
                ideal = add(s, si, ideal_raw, where, 1)
                run = add(s, si, raw, where, 2)
                run.ideal_key = ideal.key
                ideal.ideal_key = ideal.key
                if gname:
                    run.points.append((gname, combo))
    return [runs[k] for *_, k in sorted(order, key=lambda t: t[:3])]


# ============================================================================ execution


def _finished(run_dir: Path) -> bool:
    """A run is finished when its summary.json exists with run.partial false."""
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return s.get("run", {}).get("partial") is False and not s.get("run", {}).get("error")


def code_fingerprint() -> str:
    """Hash of the project's Python sources that shape a run (every package except this study's own
    bookkeeping), computed afresh at each launch: code can change while a study runs. --resume keeps
    finished runs whatever their code; report.md says when versions mix."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    skip = {Path("sim_harness/study.py"), Path("sim_harness/report.py")}
    for pkg in ("messages", "rsu", "vehicle_agent", "sim_harness"):
        for f in sorted((root / pkg).rglob("*.py")):
            rel = f.relative_to(root)
            if rel not in skip:
                h.update(str(rel).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class _Journal:
    def __init__(self, path: Path):
        self.path = path

    def write(self, event: str, run: RunSpec, **extra) -> None:
        rec = {"t": datetime.now(timezone.utc).isoformat(timespec="milliseconds"), "event": event, "key": run.key,
               "run": run.label, **extra}
        with open(self.path, "a") as fh:
            fh.write(json.dumps(rec) + "\n")


@dataclass
class _Child:
    run: RunSpec
    proc: subprocess.Popen
    t0: float
    log: Any
    terminated: str = ""  # why the parent stopped it: timeout | interrupt


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # one run = its own cores
        env[var] = "1"
    return env


def _write_run_json(study: Study, run: RunSpec, run_dir: Path) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("failed.json", "summary.json"):  # of an earlier, unfinished attempt
        (run_dir / stale).unlink(missing_ok=True)
    (run_dir / "run.json").write_text(json.dumps({
        "key": run.key, "study": study.name, "scenario": run.scenario.to_dict(),
        "scenario_source": run.scenario.source, "strategy": run.strategy, "seed": run.seed,
        "duration_s": study.duration_s, "step_s": study.step_s, "scale_phases": study.scale_phases,
        "options": run.options, "code": code_fingerprint(),
    }, indent=1, default=str))


def _outcome(child: _Child, run_dir: Path, timeout_s: float = 0.0) -> tuple[str, str]:
    """(status, error) of a run whose worker has exited."""
    if _finished(run_dir):
        return "ok", ""
    if child.terminated == "interrupt":
        return "pending", "interrupted"
    err = ""
    try:
        err = json.loads((run_dir / "failed.json").read_text()).get("error", "")
    except (OSError, ValueError):
        pass
    if not err:
        try:
            r = json.loads((run_dir / "summary.json").read_text())["run"]
            if r.get("partial"):
                err = f"stopped before the end (run.partial) at t = {r.get('simulated_s', 0):.1f} s"
        except (OSError, ValueError, KeyError):
            pass
    if child.terminated == "timeout":
        err = f"timeout: still running after run_timeout_s = {timeout_s:g} s; {err}".rstrip("; ")
    if not err:
        rc = child.proc.returncode
        sig = ""
        if rc is not None and rc < 0:
            try:
                sig = f" ({signal.Signals(-rc).name})"
            except ValueError:
                pass
        tail = ""
        try:
            lines = [ln for ln in (run_dir / "worker.log").read_text(errors="replace").splitlines() if ln.strip()]
            tail = lines[-1][:300] if lines else ""
        except OSError:
            pass
        err = f"worker exited with code {rc}{sig}" + (f": {tail}" if tail else "")
    if not (run_dir / "failed.json").exists():
        (run_dir / "failed.json").write_text(json.dumps({"error": err, "returncode": child.proc.returncode}) + "\n")
    return "failed", err


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def execute(study: Study, runs: list[RunSpec], out: Path, *, workers: int, resume: bool,
            progress: str = "bar") -> tuple[dict[str, tuple[str, str]], bool]:
    """Run what is not finished, `workers` at a time. Returns ({key: (status, error)}, interrupted).
    progress: "bar" (tqdm, one bar for the whole study), "lines" (one line per finished run: logs), "off".
    A KeyboardInterrupt stops it cleanly (`main` makes SIGTERM raise one too)."""
    journal = _Journal(out / "journal.jsonl")
    status: dict[str, tuple[str, str]] = {}
    todo: list[RunSpec] = []
    for run in runs:
        d = out / "runs" / run.label
        if resume and _finished(d):
            status[run.key] = ("ok", "")
            journal.write("skipped", run, reason="finished")
        else:
            status[run.key] = ("pending", "")
            todo.append(run)
    print(f"study {study.name}: {len(runs)} runs, {len(runs) - len(todo)} already finished, {len(todo)} to run "
          f"on {workers} worker{'s' if workers > 1 else ''} -> {out}", flush=True)
    from tqdm import tqdm  # noqa: PLC0415

    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), unit="run", desc=f"study {study.name}",
               disable=progress != "bar", dynamic_ncols=True, smoothing=0.0)
    counts = {"ok": len(runs) - len(todo), "failed": 0}
    running: list[_Child] = []
    interrupted = False

    queue = list(todo)
    try:
        while queue or running:
            while queue and len(running) < workers:
                run = queue.pop(0)
                d = out / "runs" / run.label
                _write_run_json(study, run, d)
                # a Ctrl-C between Popen and `running` would leave a run, in its own session, we never knew of
                with signals_held():
                    log = open(d / "worker.log", "ab")
                    try:
                        proc = subprocess.Popen([sys.executable, "-m", "sim_harness.study", "--run-dir", str(d)],
                                                stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                                                env=_child_env(), start_new_session=True)
                    except BaseException:
                        log.close()
                        raise
                    running.append(_Child(run, proc, time.monotonic(), log))
                journal.write("start", run, pid=proc.pid)
            time.sleep(POLL_S)
            for ch in list(running):
                if (study.run_timeout_s > 0 and not ch.terminated and ch.proc.poll() is None
                        and time.monotonic() - ch.t0 > study.run_timeout_s):
                    ch.terminated = "timeout"
                    _stop(ch)
                if ch.proc.poll() is None:
                    continue
                running.remove(ch)
                _close(ch)
                d = out / "runs" / ch.run.label
                st, err = _outcome(ch, d, study.run_timeout_s)
                status[ch.run.key] = (st, err)
                counts[st] = counts.get(st, 0) + 1
                journal.write(st, ch.run, wall_s=round(time.monotonic() - ch.t0, 3), rc=ch.proc.returncode,
                              error=err or None)
                bar.set_postfix(ok=counts["ok"], failed=counts["failed"], refresh=False)
                bar.update(1)
                if st == "failed":
                    bar.write(f"study {study.name}: run {ch.run.label} failed: {err}", file=sys.stderr)
                elif progress == "lines":
                    print(f"study {study.name}: [{sum(counts.values())}/{len(runs)}] {ch.run.label} {st} "
                          f"({time.monotonic() - ch.t0:.0f} s)", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        interrupted = True
        for ch in running:
            ch.terminated = "interrupt"
        _stop_all(running)
        for ch in running:
            _close(ch)
            d = out / "runs" / ch.run.label
            st, err = _outcome(ch, d)
            status[ch.run.key] = (st, err)
            journal.write("interrupted" if st == "pending" else st, ch.run, error=err or None)
    finally:
        bar.close()
    for run in runs:  # a run that finished while the study was being stopped is finished
        if status[run.key][0] == "pending" and _finished(out / "runs" / run.label):
            status[run.key] = ("ok", "")
    return status, interrupted


def _interrupt(proc: subprocess.Popen) -> None:
    """SIGINT, exactly once per worker (it has its own session, so a terminal's Ctrl-C reaches only us):
    the run stops cleanly (partial results, its RSU and agents stopped); SIGINT arriving while the run
    is being wound up is ignored by the runner, so a run that was ending still finishes."""
    if proc.poll() is None:
        try:
            proc.send_signal(signal.SIGINT)
        except ProcessLookupError:
            pass


def _kill(proc: subprocess.Popen) -> None:
    """SIGKILL the worker's whole process group (its RSU and agents too), then reap it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait()


def _stop(ch: _Child) -> None:
    """Stop one run (timeout) without blocking the study: SIGINT now, SIGKILL after STOP_GRACE_S."""
    _interrupt(ch.proc)
    threading.Thread(target=_reap_later, args=(ch.proc,), daemon=True).start()


def _reap_later(proc: subprocess.Popen) -> None:
    try:
        proc.wait(timeout=STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        _kill(proc)


def _stop_all(children: list[_Child]) -> None:
    for ch in children:
        _interrupt(ch.proc)
    deadline = time.monotonic() + STOP_GRACE_S
    for ch in children:
        try:
            ch.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _kill(ch.proc)


def _close(ch: _Child) -> None:
    try:
        if ch.proc.stdin:
            ch.proc.stdin.close()
    except OSError:
        pass
    ch.log.close()


# ============================================================================ worker (one run per process)


def _lifeline() -> None:
    """The parent holds our stdin: when it dies (even by SIGKILL) we stop cleanly, as on Ctrl-C."""
    try:  # the raw fd, not sys.stdin: a daemon thread blocked on a buffered reader aborts interpreter shutdown
        while os.read(0, 65536):
            pass
    except OSError:
        pass
    os.kill(os.getpid(), signal.SIGINT)


def worker_main(argv: list[str]) -> int:
    """`python -m sim_harness.study --run-dir DIR`: run DIR/run.json with run_scenario."""
    ap = argparse.ArgumentParser(prog="python -m sim_harness.study")
    ap.add_argument("--run-dir", required=True)
    args = ap.parse_args(argv)
    d = Path(args.run_dir)
    interrupted = threading.Event()

    def on_sigint(signum, frame):  # even if our parent ignored SIGINT: it stops us
        interrupted.set()
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_sigint)
    threading.Thread(target=_lifeline, daemon=True).start()
    try:
        from .runner import run_scenario  # noqa: PLC0415
        from .scenario import scenario_from_dict  # noqa: PLC0415

        # raised inside one of importlib's callbacks, a KeyboardInterrupt is only printed ("Exception
        # ignored") and the import goes on: the study's stop would be lost and the run would run on
        if interrupted.is_set():
            return 130

        spec = json.loads((d / "run.json").read_text())
        scenario = scenario_from_dict(spec["scenario"], source=spec.get("scenario_source", ""))
        summary = run_scenario(
            scenario, spec["strategy"], int(spec["seed"]), d, duration_s=float(spec["duration_s"]),
            step_s=float(spec["step_s"]), options=spec["options"], run_id=f"{spec['study']}-{d.name}",
            progress=False, config_extra={"study": spec["study"], "study_key": spec["key"],
                                          "scale_phases": bool(spec.get("scale_phases"))},
        )
    except KeyboardInterrupt:  # stopped before the run began (run_scenario stops cleanly on its own)
        return 130
    except BaseException as exc:  # noqa: BLE001 -- any failure is this run's, recorded for the study
        (d / "failed.json").write_text(json.dumps({"error": f"{type(exc).__name__}: {exc}".splitlines()[0][:500],
                                                   "traceback": traceback.format_exc()}) + "\n")
        traceback.print_exc()
        return 1
    return 3 if summary["run"]["partial"] else 0


# ============================================================================ results


def _num_or_none(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return None
    return float(x)


def run_metrics(summary: dict) -> dict[str, float | None]:
    """The per-run metrics of issue 7 from one summary.json (None where not applicable)."""
    m, sf = summary.get("metrics", {}), summary.get("safety", {})
    v2x, ctl, r = summary.get("v2x", {}), summary.get("control", {}), summary.get("run", {})

    def ratio(a, b):
        a, b = _num_or_none(v2x.get(a)), _num_or_none(v2x.get(b))
        return a / b if a is not None and b else None

    steps = sum(int(ctl.get(k) or 0) for k in ("commanded_steps", "fallback_steps", "autonomous_steps"))
    cm = ctl.get("compute_ms") or {}
    g = lambda sec, k: _num_or_none(m.get(sec, {}).get(k))  # noqa: E731
    return {
        "mobility_mph": g("overall", "mobility_mph"), "fuel_mpg": g("overall", "fuel_mpg"),
        "main_mobility_mph": g("mainline", "mobility_mph"), "main_fuel_mpg": g("mainline", "fuel_mpg"),
        "ramp_mobility_mph": g("ramp", "mobility_mph"), "ramp_fuel_mpg": g("ramp", "fuel_mpg"),
        "vmt_mi": g("overall", "vmt_mi"), "vht_h": g("overall", "vht_h"),
        "collisions": _num_or_none(sf.get("collisions")),
        "gap_violations": _num_or_none(sf.get("gap_violations")),
        "gap_violations_controlled": _num_or_none(sf.get("gap_violations_controlled")),
        "gap_violation_s": _num_or_none(sf.get("gap_violation_s")),
        "gap_violation_controlled_s": _num_or_none(sf.get("gap_violation_controlled_s")),
        "gap_inherited_controlled": _num_or_none(sf.get("gap_inherited_controlled")),
        "min_gap_m": _num_or_none(sf.get("min_gap_m")),
        "min_time_headway_s": _num_or_none(sf.get("min_time_headway_s")),
        "ttc_events": _num_or_none(sf.get("ttc_events")),
        "cmd_age_p50_ms": _num_or_none(v2x.get("cmd_age_p50_ms")),
        "cmd_age_p99_ms": _num_or_none(v2x.get("cmd_age_p99_ms")),
        "aoi_p50_ms": _num_or_none(v2x.get("aoi_p50_ms")),
        "aoi_p99_ms": _num_or_none(v2x.get("aoi_p99_ms")),
        "bsm_delivered_ratio": ratio("bsm_delivered", "bsm_sent"),
        "cmd_delivered_ratio": ratio("cmd_delivered", "cmd_sent"),
        "cmd_late": _num_or_none(v2x.get("cmd_late")),
        "fallback_share": (int(ctl.get("fallback_steps") or 0) / steps) if steps else None,
        "rsu_compute_p99_ms": _num_or_none(cm.get("p99")),
        "rsu_over_period": _num_or_none(cm.get("over_period")),
        "mobility_vs_ideal_pct": None, "fuel_vs_ideal_pct": None,
        "wall_s": _num_or_none(r.get("wall_s")),
    }


def _params(run: RunSpec) -> dict[str, Any]:
    p = {c: run.options.get(c) if run.impaired_strategy else None for c in PARAM_COLUMNS}
    for k in SYMMETRIC_COLUMNS:
        up, down = p[f"uplink_{k}"], p[f"downlink_{k}"]
        p[k] = up if up is not None and up == down else None
    return p


def pct_change(x: float | None, ref: float | None) -> float | None:
    """100 (x - ref) / ref: negative is worse for mobility and mpg."""
    if x is None or ref is None or ref == 0:
        return None
    return 100.0 * (x - ref) / ref


def build_rows(study: Study, runs: list[RunSpec], status: dict[str, tuple[str, str]], out: Path) -> list[dict]:
    """One row per run: configuration, status, metrics, change vs ideal and the critical flags."""
    rows, by_key = [], {}
    for run in runs:
        st, err = status.get(run.key, ("pending", ""))
        d = out / "runs" / run.label
        met = dict.fromkeys(METRICS)
        try:
            code = json.loads((d / "run.json").read_text()).get("code")
        except (OSError, ValueError):
            code = None
        if st == "ok":
            try:
                met = run_metrics(json.loads((d / "summary.json").read_text()))
            except (OSError, ValueError) as exc:
                st, err = "failed", f"unreadable summary.json: {exc}"
        row = {"key": run.key, "run_dir": str(Path("runs") / run.label), "status": st, "error": err or None,
               "strategy": run.strategy, "seed": run.seed, "scenario": run.scenario.name,
               "duration_s": study.duration_s, "step_s": study.step_s, "ideal": run.ideal if run.impaired_strategy else None,
               "ideal_key": run.ideal_key, "sweeps": ";".join(sorted({g for g, _ in run.points})) or None,
               "code": code, **_params(run), **met}
        rows.append(row)
        by_key[run.key] = row
    lim = study.degradation_pct
    for row in rows:
        ref = by_key.get(row["ideal_key"]) if row["ideal_key"] else None
        ok = row["status"] == "ok"
        ref_ok = ref is not None and ref["status"] == "ok"
        if ok and ref_ok:
            row["mobility_vs_ideal_pct"] = pct_change(row["mobility_mph"], ref["mobility_mph"])
            row["fuel_vs_ideal_pct"] = pct_change(row["fuel_mpg"], ref["fuel_mpg"])
        flag = lambda c: bool(c) if ok else None  # noqa: E731
        row["crit_gap"] = flag((row["gap_violations_controlled"] or 0) > 0)
        row["crit_collision"] = flag((row["collisions"] or 0) > 0)
        mv, fv = row["mobility_vs_ideal_pct"], row["fuel_vs_ideal_pct"]
        row["crit_mobility"] = (mv < -lim) if mv is not None else None
        row["crit_fuel"] = (fv < -lim) if fv is not None else None
        for c, met in (("gap_excess", "gap_violations_controlled"), ("collision_excess", "collisions")):
            row[f"crit_{c}"] = ((row[met] or 0) > (ref[met] or 0)) if ok and ref_ok else None
        row["crit_any"] = (any(bool(row[f"crit_{c}"]) for c in CRITERIA) if ok else None)
    return rows


def _schema():
    import pyarrow as pa  # noqa: PLC0415

    f64, i64, s, b = pa.float64(), pa.int64(), pa.string(), pa.bool_()
    cols = [("key", s), ("run_dir", s), ("status", s), ("error", s), ("strategy", s), ("seed", i64), ("scenario", s),
            ("duration_s", f64), ("step_s", f64), ("ideal", b), ("ideal_key", s), ("sweeps", s), ("code", s)]
    for c in PARAM_COLUMNS:
        k = _base_key(c)
        cols.append((c, b if k == "fallback" else s if k in ("jitter_dist", "loss", "policy", "placement", "clock") else f64))
    cols += [(c, f64) for c in SYMMETRIC_COLUMNS]
    cols += [(c, f64) for c in METRICS]
    cols += [(f"crit_{c}", b) for c in (*CRITERIA, *EXCESS, "any")]
    return pa.schema(cols)


def write_table(rows: list[dict], base: Path, schema=None) -> None:
    """rows -> base.parquet and base.csv (pyarrow; no pandas needed)."""
    import pyarrow as pa  # noqa: PLC0415
    import pyarrow.csv as pacsv  # noqa: PLC0415
    import pyarrow.parquet as pq  # noqa: PLC0415

    if schema is None:
        table = pa.Table.from_pylist(rows)
    else:
        table = pa.Table.from_pylist([{c: r.get(c) for c in schema.names} for r in rows], schema=schema)
    pq.write_table(table, base.with_suffix(".parquet"))
    pacsv.write_csv(table, base.with_suffix(".csv"))


# ============================================================================ statistics


def mean_ci(values, level: float = CI_LEVEL) -> tuple[float, float, float, int]:
    """(mean, low, high, n) of the finite values: Student-t interval mean +- t_{(1+level)/2, n-1} s/sqrt(n).

    n = 1 gives (x, nan, nan, 1): one seed has no spread to estimate."""
    from scipy import stats  # noqa: PLC0415

    x = np.asarray([v for v in values if v is not None], float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, math.nan, 0
    mean = float(x.mean())
    if n == 1:
        return mean, math.nan, math.nan, 1
    half = float(stats.t.ppf(0.5 + level / 2.0, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half, n


def config_columns() -> list[str]:
    return ["scenario", "strategy", *PARAM_COLUMNS]


def config_label(row: dict) -> str:
    """Short text of a run's configuration beyond its strategy: only what differs from the defaults."""
    if row.get("uplink_latency_ms") is None:
        return "(no radio link)"
    parts = []
    for k, name in (("latency_ms", "latency"), ("jitter_ms", "jitter"), ("loss_rate", "loss"), ("burst_len", "burst")):
        up, down = row.get(f"uplink_{k}"), row.get(f"downlink_{k}")
        if up == down:
            if up != LINK_DEFAULTS[k]:
                parts.append(f"{name} {_fmt(up, k)}")
        else:
            parts.append(f"{name} up {_fmt(up, k)} / down {_fmt(down, k)}")
    for k in ("jitter_dist", "loss"):
        up, down = row.get(f"uplink_{k}"), row.get(f"downlink_{k}")
        vals = {up, down} - {LINK_DEFAULTS[k]}
        if vals:
            parts.append("/".join(sorted(str(v) for v in {up, down})))
    if not parts:
        parts.append("ideal link")
    parts.append(f"timeout {row.get('cmd_timeout_s'):g} s")
    parts.append("fallback " + ("on" if row.get("fallback") else "off"))
    if row.get("policy") not in (None, "optimal"):
        parts.append(f"policy {row['policy']}")
    return ", ".join(parts)


def _fmt(v, k: str) -> str:
    if v is None:
        return "-"
    if k.endswith("_ms"):
        return f"{v:g} ms"
    if k == "loss_rate":
        return f"{100 * v:g} %"
    return f"{v:g}"


def aggregate(rows: list[dict]) -> list[dict]:
    """Mean and 95 % CI across seeds of every metric, per configuration (finished runs only)."""
    cols = config_columns()
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["status"] == "ok":
            groups.setdefault(tuple(r.get(c) for c in cols), []).append(r)
    out = []
    for key, members in groups.items():
        agg = dict(zip(cols, key))
        for k in SYMMETRIC_COLUMNS:
            agg[k] = members[0].get(k)
        agg["config"] = config_label(members[0])
        agg["ideal"] = members[0].get("ideal")
        agg["n_seeds"] = len(members)
        agg["seeds"] = ",".join(str(m["seed"]) for m in sorted(members, key=lambda m: m["seed"]))
        for met in METRICS:
            mean, lo, hi, n = mean_ci([m.get(met) for m in members])
            agg[f"{met}_mean"] = None if math.isnan(mean) else mean
            agg[f"{met}_ci_low"] = None if math.isnan(lo) else lo
            agg[f"{met}_ci_high"] = None if math.isnan(hi) else hi
            agg[f"{met}_n"] = n
        out.append(agg)
    rank = {s: i for i, s in enumerate(dict.fromkeys(r["strategy"] for r in rows))}
    out.sort(key=lambda a: (a["scenario"], rank[a["strategy"]], not a["ideal"],
                            tuple((a.get(c) is None, a.get(c) if a.get(c) is not None else 0) for c in cols[2:])))
    return out


def _agg_schema(aggs: list[dict]):
    import pyarrow as pa  # noqa: PLC0415

    base = {f.name: f.type for f in _schema()}
    cols = [(c, base[c]) for c in config_columns()] + [(c, pa.float64()) for c in SYMMETRIC_COLUMNS]
    cols += [("config", pa.string()), ("ideal", pa.bool_()), ("n_seeds", pa.int64()), ("seeds", pa.string())]
    for met in METRICS:
        cols += [(f"{met}_mean", pa.float64()), (f"{met}_ci_low", pa.float64()), (f"{met}_ci_high", pa.float64()),
                 (f"{met}_n", pa.int64())]
    return pa.schema(cols)


# ============================================================================ critical values


def _crit_schema():
    import pyarrow as pa  # noqa: PLC0415

    f64, s = pa.float64(), pa.string()
    cols = [("scenario", s), ("grid", s), ("axis", s), ("strategy", s), ("series", s), ("fixed", s),
            ("fallback", pa.bool_()), ("tested", s),
            ("tested_max", f64), ("critical", f64), ("trigger", s), ("critical_vs_ideal", f64), ("trigger_vs_ideal", s)]
    cols += [(f"first_{c}", f64) for c in (*CRITERIA, *EXCESS)] + [("unfinished_runs", pa.int64())]
    return pa.schema(cols)


@dataclass
class Series:
    """Points of one grid along one axis, everything else fixed: x -> the rows (one per seed)."""

    scenario: str
    grid: str
    axis: str
    strategy: str
    fixed: dict[str, Any]  # the grid's other keys (study names) and their values
    fallback: bool | None
    points: dict[float, list[dict]]

    @property
    def label(self) -> str:
        parts = [f"{k}={_short(v)}" for k, v in self.fixed.items() if k != "fallback"]
        parts.append("fallback " + ("on" if self.fallback else "off"))
        return f"{self.strategy}: " + ", ".join(parts)


def _short(v) -> str:
    return ("on" if v else "off") if isinstance(v, bool) else f"{v:g}" if isinstance(v, float) else str(v)


def series_of(study: Study, runs: list[RunSpec], rows: list[dict], critical: bool = False) -> list[Series]:
    """Every (grid, axis, strategy, other keys) series along the plots' axes, or (critical) along
    the axes of critical values (Grid.critical_axes)."""
    row_of = {r["key"]: r for r in rows}
    out: dict[tuple, Series] = {}
    for g in study.grids:
        for axis in g.critical_axes if critical else g.axes:
            for run in runs:
                for gname, combo in run.points:
                    if gname != g.name:
                        continue
                    fixed = {k: v for k, v in combo.items() if k != axis}
                    fb = combo.get("fallback", run.options.get("fallback"))
                    sk = (run.scenario.name, g.name, axis, run.strategy, json.dumps(fixed, sort_keys=True, default=str))
                    s = out.setdefault(sk, Series(run.scenario.name, g.name, axis, run.strategy, fixed, fb, {}))
                    s.points.setdefault(float(combo[axis]), []).append(row_of[run.key])
    return list(out.values())


def mean_change_vs_ideal(point_rows: list[dict], row_of: dict[str, dict], metric: str) -> tuple[float | None, int]:
    """(100 (mean x - mean x_ideal) / mean x_ideal, seeds) over the seeds where both the run and its ideal
    run (same strategy, seed and control settings) finished: the means are over the same seed set."""
    pairs = []
    for r in point_rows:
        ref = row_of.get(r["ideal_key"] or "")
        if r["status"] == "ok" and ref is not None and ref["status"] == "ok" \
                and r[metric] is not None and ref[metric] is not None:
            pairs.append((r[metric], ref[metric]))
    if not pairs:
        return None, 0
    x, ref = np.array(pairs, float).T
    return pct_change(float(x.mean()), float(ref.mean())), len(pairs)


def critical_values(study: Study, runs: list[RunSpec], rows: list[dict]) -> list[dict]:
    """Per series along each latency / jitter / loss / burst axis (same strategy, fallback setting and
    other swept keys), the smallest swept value at which any seed violates Gap_min under RSU control or
    has a collision, or the mean mobility or mean mpg across seeds is more than degradation_pct below
    the mean of the ideal runs of the same seeds. None: not reached within the sweep."""
    row_of = {r["key"]: r for r in rows}
    lim = study.degradation_pct
    res = []
    for s in series_of(study, runs, rows, critical=True):
        xs = sorted(s.points)
        first: dict[str, float | None] = dict.fromkeys((*CRITERIA, *EXCESS))
        why: dict[float, dict[str, str]] = {}
        for x in xs:
            ok = [r for r in s.points[x] if r["status"] == "ok"]
            hit = {c: sum(bool(r[f"crit_{c}"]) for r in ok) for c in ("gap", "collision", *EXCESS)}
            txt = {c: f"{CRITERIA_TEXT[c]} ({hit[c]}/{len(ok)} seeds)" for c in hit if hit[c]}
            for c, met in (("mobility", "mobility_mph"), ("fuel", "fuel_mpg")):
                chg, n = mean_change_vs_ideal(s.points[x], row_of, met)
                if chg is not None and chg < -lim:
                    txt[c] = f"mean {CRITERIA_TEXT[c]} {chg:+.1f} % vs ideal ({n} seeds)"
            for c in first:
                if first[c] is None and c in txt:
                    first[c] = x
            why[x] = txt

        def smallest(criteria):
            hits = [first[c] for c in criteria if first[c] is not None]
            x = min(hits) if hits else None
            return x, ("; ".join(why[x][c] for c in criteria if c in why[x]) if x is not None else "")

        crit, trig = smallest(CRITERIA)
        done = [x for x in xs if any(r["status"] == "ok" for r in s.points[x])]  # values with a finished run
        if crit is not None and any(r["ideal"] for r in s.points[crit]):
            trig += " -- already with ideal communication"
        rel, rel_trig = smallest(RELATIVE)
        res.append({
            "scenario": s.scenario, "grid": s.grid, "axis": s.axis, "strategy": s.strategy, "series": s.label,
            "fixed": ", ".join(f"{k}={_short(v)}" for k, v in s.fixed.items() if k != "fallback"), "fallback": s.fallback,
            "tested": ", ".join(f"{x:g}" for x in done), "tested_max": done[-1] if done else None,
            "critical": crit, "trigger": trig, "critical_vs_ideal": rel, "trigger_vs_ideal": rel_trig,
            **{f"first_{c}": first[c] for c in first},
            "unfinished_runs": sum(1 for x in xs for r in s.points[x] if r["status"] != "ok"),
        })
    return res


# ============================================================================ plots


def _plot_axis_label(axis: str) -> str:
    base = _base_key(axis)
    link = axis[: -len(base) - 1] if axis != base else "both links"
    unit = {"latency_ms": "one-way latency (ms)", "jitter_ms": "jitter (ms)", "loss_rate": "loss rate (%)",
            "burst_len": "mean burst length (messages)", "cmd_timeout_s": "command timeout (s)"}[base]
    return unit if base == "cmd_timeout_s" else f"{unit}, {link}"


def make_plots(study: Study, runs: list[RunSpec], rows: list[dict], out: Path) -> list[Path]:
    """One PNG per metric and swept axis (mean and 95 % CI band across seeds), and an overview per axis."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    pdir = out / "plots"
    if pdir.exists():
        shutil.rmtree(pdir)
    pdir.mkdir()
    files = []
    series = series_of(study, runs, rows)
    baselines: dict[str, dict[str, list[dict]]] = {}
    for r in rows:
        if r["status"] == "ok" and r["uplink_latency_ms"] is None:
            baselines.setdefault(r["scenario"], {}).setdefault(r["strategy"], []).append(r)
    groups: dict[tuple[str, str, str], list[Series]] = {}
    for s in series:
        groups.setdefault((s.scenario, s.grid, s.axis), []).append(s)
    for (scen, grid, axis), ss in groups.items():
        scale = 100.0 if _base_key(axis) == "loss_rate" else 1.0
        ncol = 4
        nrow = math.ceil(len(PLOT_METRICS) / ncol)
        ofig, oaxes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.1 * nrow), squeeze=False)
        for mi, met in enumerate(PLOT_METRICS):
            fig, ax = plt.subplots(figsize=(6.4, 4.2))
            for target in (ax, oaxes[mi // ncol][mi % ncol]):
                _draw(target, ss, met, scale, baselines.get(scen, {}), study.degradation_pct)
                target.set_title(METRICS[met] if target is ax else met, fontsize=10 if target is ax else 9)
                target.set_xlabel(_plot_axis_label(axis), fontsize=9 if target is ax else 8)
                target.grid(True, alpha=0.3)
            if ax.get_legend_handles_labels()[0]:  # (an interrupted study may have nothing to plot yet)
                ax.legend(fontsize=7, loc="best")
            fig.suptitle(f"study {study.name} / sweep '{grid}' ({scen}, {study.duration_s:g} s, "
                         f"{len(study.seeds)} seeds, mean and 95 % CI)", fontsize=9)
            fig.tight_layout()
            f = pdir / f"{scen}__{grid}__{met}__vs_{axis}.png"
            fig.savefig(f, dpi=100)
            plt.close(fig)
            files.append(f)
        for k in range(len(PLOT_METRICS), nrow * ncol):
            oaxes[k // ncol][k % ncol].axis("off")
        h, lab = oaxes[0][0].get_legend_handles_labels()
        ofig.legend(h, lab, loc="lower center", ncol=min(4, max(1, len(lab))), fontsize=8)
        ofig.suptitle(f"study {study.name} / {scen} / sweep '{grid}': metrics vs {_plot_axis_label(axis)} "
                      f"(mean and 95 % CI across {len(study.seeds)} seeds)", fontsize=11)
        ofig.tight_layout(rect=(0, 0.06, 1, 0.97))
        f = pdir / f"{scen}__{grid}__overview__vs_{axis}.png"
        ofig.savefig(f, dpi=80)
        plt.close(ofig)
        files.append(f)
    return files


def _draw(ax, ss: list[Series], met: str, scale: float, baselines: dict, degr: float) -> None:
    for i, s in enumerate(ss):
        xs = sorted(s.points)
        stats_ = [mean_ci([r[met] for r in s.points[x] if r["status"] == "ok"]) for x in xs]
        x = np.array([xv * scale for xv, st in zip(xs, stats_) if st[3] > 0])
        m = np.array([st[0] for st in stats_ if st[3] > 0])
        lo = np.array([st[1] for st in stats_ if st[3] > 0])
        hi = np.array([st[2] for st in stats_ if st[3] > 0])
        if not x.size:
            continue
        color = f"C{i % 10}"
        ax.plot(x, m, "o-", color=color, ms=4, lw=1.5, label=s.label)
        band = np.isfinite(lo) & np.isfinite(hi)
        if not met.endswith("_pct"):  # display only: a t band of a count or ratio may cross its bounds
            lo = np.maximum(lo, 0.0)
            if met.endswith("_ratio") or met == "fallback_share":
                hi = np.minimum(hi, 1.0)
        if band.any():
            ax.fill_between(x[band], lo[band], hi[band], color=color, alpha=0.2, lw=0)
        if met in ("mobility_mph", "fuel_mpg"):
            ideal = [r[met] for xv in xs for r in s.points[xv] if r["ideal"] and r["status"] == "ok"]
            if ideal:
                ax.axhline(float(np.mean(ideal)) * (1 - degr / 100.0), color=color, ls=":", lw=1,
                           label=f"ideal -{degr:g} %" if i == 0 else None)
    if met.endswith("_vs_ideal_pct"):
        ax.axhline(-degr, color="red", ls=":", lw=1, label=f"-{degr:g} % (critical)")
    if met in ("mobility_mph", "fuel_mpg"):
        for j, (strat, rs) in enumerate(sorted(baselines.items())):
            vals = [r[met] for r in rs if r[met] is not None]
            if vals:
                ax.axhline(float(np.mean(vals)), color="0.4", ls=("--", "-.", (0, (1, 1)))[j % 3], lw=1,
                           label=f"{strat} (mean)")


# ============================================================================ report.md


def _pm(agg: dict, met: str, digits: int = 2) -> str:
    m, lo, hi = agg.get(f"{met}_mean"), agg.get(f"{met}_ci_low"), agg.get(f"{met}_ci_high")
    if m is None:
        return "n/a"
    if met.endswith("_ratio") or met == "fallback_share":
        f = lambda v: f"{100 * v:.{max(digits - 1, 0)}f}"  # noqa: E731
        suffix = " %"
    else:
        f = lambda v: f"{v:.{digits}f}"  # noqa: E731
        suffix = ""
    if lo is None or hi is None:
        return f"{f(m)}{suffix}"
    return f"{f(m)} ± {f((hi - lo) / 2)}{suffix}"


def _git_rev() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return f"{rev}{' (uncommitted changes)' if dirty else ''}" if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def axis_value(axis: str, v: float | None) -> str:
    """A value on an axis in its unit: loss rates in %, latencies and jitters in ms."""
    if v is None:
        return "-"
    if _base_key(axis) == "loss_rate":
        return f"{100 * v:g} %"
    return f"{v:g} ms" if axis.endswith("_ms") else f"{v:g}"


def _crit_text(c: dict) -> str:
    failed = f"; {c['unfinished_runs']} run(s) of this series failed or not run" if c["unfinished_runs"] else ""
    if c["critical"] is None and c["tested_max"] is None:
        return f"not tested: no run of this series finished ({c['unfinished_runs']} failed or not run)"
    if c["critical"] is None:
        return f"not reached within the sweep (tested up to {axis_value(c['axis'], c['tested_max'])}{failed})"
    text = f"**{axis_value(c['axis'], c['critical'])}** ({c['trigger']}{failed})"
    if c["trigger"].endswith("already with ideal communication"):  # then say what the link itself breaks
        rel = c.get("critical_vs_ideal")
        text += ("; beyond what the ideal run already shows: " +
                 (f"**{axis_value(c['axis'], rel)}** ({c['trigger_vs_ideal']})" if rel is not None
                  else "not reached within the sweep"))
    return text


def _mixed_code(rows: list[dict]) -> list[str]:
    codes: dict[str, int] = {}
    for r in rows:
        if r["status"] == "ok":
            codes[r["code"] or "unknown"] = codes.get(r["code"] or "unknown", 0) + 1
    now = code_fingerprint()
    if len(codes) <= 1 and (not codes or now in codes):
        return []
    parts = ", ".join(f"{n} with {c}" for c, n in sorted(codes.items(), key=lambda kv: -kv[1]))
    return [f"- **Runs from different code versions** ({parts}; current: {now}): the code changed during the "
            "study or --resume kept older runs; delete those run directories or use a new --out to rerun them."]


def write_report(study: Study, runs: list[RunSpec], rows: list[dict], aggs: list[dict], crits: list[dict],
                 plots: list[Path], out: Path, *, wall_s: float, interrupted: bool) -> str:
    n = {st: sum(r["status"] == st for r in rows) for st in ("ok", "failed", "pending")}
    L = [f"# Study `{study.name}`", ""]
    if study.description:
        L += [study.description, ""]
    L += [
        *(f"- scenario `{sc.name}` ({spec}): {study.duration_s:g} s simulated"
          f"{' (phases scaled to fit)' if study.scale_phases else ''}, step {study.step_s:g} s; phases: "
          + "; ".join(f"{p.duration_s:g} s at mainline {p.main_pcu_h_ln:g} pcu/h/ln, ramp {p.ramp_pcu_h:g} pcu/h"
                      for p in sc.phases)
          for spec, sc in zip(study.scenario_specs, study.scenarios)),
        f"- seeds: {', '.join(map(str, study.seeds))}; strategies: {', '.join(study.strategies)}",
        f"- fixed options: {', '.join(f'{k}={v}' for k, v in sorted(study.options.items())) or 'none'}",
        f"- runs: {len(rows)} ({n['ok']} finished, {n['failed']} failed, {n['pending']} not run)"
        f"{' -- INTERRUPTED: rerun with --resume' if interrupted else ''}; this invocation took {wall_s:.0f} s wall",
        f"- code: git {_git_rev()}, source fingerprint {code_fingerprint()}; generated "
        f"{datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        *_mixed_code(rows),
        "",
        "## Critical latency and loss",
        "",
        f"Critical value: the smallest swept value at which, in any seed, Gap_min is violated under RSU control "
        f"(`gap_violations_controlled > 0`) or a collision occurs, or the mean overall mobility or mean mpg across "
        f"seeds is more than {study.degradation_pct:g} % below the mean of the ideal runs of the same seeds (same "
        f"strategy, command timeout and fallback setting; every link ideal). Stated per sweep axis, with fallback "
        f"and without.",
        "",
    ]
    heads = [c for c in crits if c["axis"] in LATENCY_AXES + LOSS_AXES]
    if not heads:
        L += ["No latency or loss axis was swept.", ""]
    for kind, axes in (("latency", LATENCY_AXES), ("loss", LOSS_AXES)):
        for c in (c for c in heads if c["axis"] in axes):
            fb = "with fallback" if c["fallback"] else "without fallback"
            L.append(f"- **Critical {kind} {fb}** ({c['scenario']}, {c['strategy']}, sweep `{c['grid']}` along "
                     f"{c['axis']}{', ' + c['fixed'] if c['fixed'] else ''}): {_crit_text(c)}")
    if heads:
        L.append("")
    if crits:
        L += ["| scenario | sweep | axis | series | tested | critical | Gap_min | collision | mobility | fuel | beyond ideal |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in crits:
            g = lambda k: axis_value(c["axis"], c[f"first_{k}"])  # noqa: E731
            tested = ", ".join(axis_value(c["axis"], float(x)) for x in c["tested"].split(", ")) if c["tested"] else ""
            L.append(f"| {c['scenario']} | {c['grid']} | {c['axis']} | {c['series']} | {tested} | "
                     f"{axis_value(c['axis'], c['critical'])} | "
                     f"{g('gap')} | {g('collision')} | {g('mobility')} | {g('fuel')} | "
                     f"{axis_value(c['axis'], c['critical_vs_ideal'])} |")
        L += ["", "Columns after `critical`: the first value at which each criterion alone trips (- = never). "
              "`beyond ideal`: the same rule, but counting only Gap_min violations and collisions beyond those of "
              "the ideal run of the same seed: it separates what the link breaks from what the controller does "
              "anyway with perfect communication.", ""]
    L += ["## Aggregate (mean ± half-width of the 95 % CI across seeds, Student t)", "",
          "Percentile columns (p50, p99) are the mean of each seed's own percentile, not a percentile of the pooled "
          "runs. Command age counts commanded steps only: with fallback on, a command older than the timeout is not "
          "applied, so its p99 stops at `cmd_timeout_s`, and it is n/a when no command is ever fresh.", ""]
    heads_m = list(REPORT_HEADS.values())
    L += ["| scenario | strategy | configuration | n | " + " | ".join(heads_m) + " |", "|---" * (4 + len(heads_m)) + "|"]
    for a in aggs:
        vals = [_pm(a, m, 1 if m in ("cmd_age_p50_ms", "cmd_age_p99_ms", "aoi_p50_ms", "aoi_p99_ms") else 2)
                for m in REPORT_METRICS]
        L.append(f"| {a['scenario']} | {a['strategy']} | {a['config']} | {a['n_seeds']} | " + " | ".join(vals) + " |")
    L += ["", "Seeds differ in their demand, so the spread of absolute mobility and mpg across seeds is wide; the "
          "Δ columns average each run's change vs the ideal run of its own seed; the critical values compare the "
          "seed mean with the mean of the same seeds' ideal runs. "
          "One seed gives no interval (mean only). `aggregate.csv` has every metric with its CI bounds; "
          "`results.csv` has every run.", ""]
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        L += ["## Failed runs", "", "| run | strategy | seed | configuration | error |", "|---|---|---|---|---|"]
        for r in failed:
            L.append(f"| {r['run_dir']} | {r['strategy']} | {r['seed']} | {config_label(r)} | "
                     f"{(r['error'] or '').replace('|', '/')[:300]} |")
        L.append("")
    ov = [p for p in plots if "__overview__" in p.name]
    if ov:
        L += ["## Plots", ""]
        for p in ov:
            L += [f"![{p.stem}](plots/{p.name})", ""]
        L += [f"Per-metric plots: `plots/<scenario>__<sweep>__<metric>__vs_<axis>.png` ({len(plots) - len(ov)} files).", ""]
    L += ["## Definitions", ""]
    L += [f"- `{k}`: {v}" for k, v in METRICS.items() if k in REPORT_METRICS or k.endswith("_vs_ideal_pct")]
    L += ["- impairment is applied in simulated time by the receiver's seeded link model (messages/impairment.py); "
          "lockstep runs are deterministic, so seeds vary the demand (and the link draws), not the timing.",
          "- baselines (no_control, ramp_metering, alinea) have no radio link: run once per seed, shown as "
          "dashed reference lines in the mobility and fuel plots; CI bands of counts and ratios are clipped to "
          "their range in the plots (the tables keep the t interval).", ""]
    text = "\n".join(L)
    (out / "report.md").write_text(text)
    return text


def write_outputs(study: Study, runs: list[RunSpec], status: dict, out: Path, *, wall_s: float,
                  interrupted: bool) -> str:
    rows = build_rows(study, runs, status, out)
    write_table(rows, out / "results", _schema())
    aggs = aggregate(rows)
    write_table(aggs, out / "aggregate", _agg_schema(aggs))
    crits = critical_values(study, runs, rows)
    if crits:
        write_table(crits, out / "critical", _crit_schema())
    plots = make_plots(study, runs, rows, out)
    return write_report(study, runs, rows, aggs, crits, plots, out, wall_s=wall_s, interrupted=interrupted)


# ============================================================================ CLI


def _write_plan(study: Study, runs: list[RunSpec], out: Path) -> None:
    (out / "study.toml").write_text(study.text)
    (out / "study.json").write_text(json.dumps({
        "name": study.name, "source": str(study.path), "scenarios": [sc.name for sc in study.scenarios],
        "duration_s": study.duration_s, "step_s": study.step_s, "seeds": study.seeds, "strategies": study.strategies,
        "runs": [{"key": r.key, "dir": str(Path("runs") / r.label), "strategy": r.strategy, "seed": r.seed,
                  "ideal": r.ideal, "ideal_key": r.ideal_key, "points": r.points, "options": r.options} for r in runs],
    }, indent=1, default=str) + "\n")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "study",
        help="sweep V2X latency / loss / timeout / fallback over strategies and seeds; tables, plots, report",
        description="Run a latency/loss study (a TOML file, see studies/quick.toml): every run in its own "
        "process, a bounded number in parallel; writes results.parquet/.csv, aggregate.parquet/.csv (95 % CI), "
        "plots/*.png and report.md with the critical latency and loss.",
    )
    p.add_argument("study", metavar="STUDY.toml", help="the study file")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default runs/study-NAME)")
    p.add_argument("--workers", default=None, metavar="N",
                   help="parallel runs (default: the study's workers, else 2; never more than the CPU cores)")
    p.add_argument("--resume", action="store_true", help="keep finished runs of DIR and run only the rest")
    p.add_argument("--dry-run", action="store_true", help="print the plan (runs per strategy) and exit")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on a terminal (elsewhere: no line per finished run)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    runs = plan(study)
    cores = _cores()
    # an optimal_control run keeps ~1.4 cores busy (harness + SUMO, RSU, agent pool): never more runs than cores
    workers = min(study.workers or 2, cores)  # a study file written for a bigger machine still runs here
    if args.workers is not None:
        try:
            workers = int(args.workers)
        except ValueError:
            workers = 0
        if workers < 1:
            raise UserError("--workers", "an integer >= 1", args.workers)
        if workers > cores:
            raise UserError("--workers", f"at most {cores} (the CPU cores available; each run needs about one)",
                            workers)
    if args.out is not None and not args.out.strip():
        raise UserError("--out", "a directory path (omit --out for runs/study-NAME)", args.out)
    out = Path(args.out) if args.out is not None else Path("runs") / f"study-{study.name}"
    if args.dry_run:
        per = {}
        for r in runs:
            per[r.strategy] = per.get(r.strategy, 0) + 1
        print(f"study {study.name}: {len(runs)} runs ({', '.join(f'{k} {v}' for k, v in per.items())}), "
              f"{study.duration_s:g} s each, {workers} workers -> {out}")
        return 0
    if out.exists() and not out.is_dir():
        raise UserError("--out", "a directory", str(out))
    if out.is_dir() and any(out.iterdir()) and not args.resume:
        raise UserError("--out", "a new or empty directory (pass --resume to continue the study in it)", str(out))
    writable_dir(out)
    _write_plan(study, runs, out)
    progress = "off" if args.no_progress else "bar" if sys.stderr.isatty() else "lines"
    t0 = time.monotonic()
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)  # SIGTERM stops the study like Ctrl-C
    try:
        status, interrupted = execute(study, runs, out, workers=workers, resume=args.resume, progress=progress)
        text = None
        while text is None:  # tables, plots and report are one set: a Ctrl-C waits until they are written
            try:
                with signals_held():
                    text = write_outputs(study, runs, status, out, wall_s=time.monotonic() - t0,
                                         interrupted=interrupted)
            except KeyboardInterrupt:
                interrupted = True
    finally:
        signal.signal(signal.SIGTERM, old_term)
    n_ok = sum(st == "ok" for st, _ in status.values())
    n_fail = sum(st == "failed" for st, _ in status.values())
    crit_lines = [ln for ln in text.splitlines() if ln.startswith("- **Critical")]
    print(f"study {study.name}: {n_ok}/{len(runs)} runs finished, {n_fail} failed -> {out / 'report.md'}")
    for ln in crit_lines:
        print(ln.replace("**", ""))
    if interrupted:
        if n_ok == len(runs):
            print("ecoramp: study interrupted once its runs had finished; its outputs are complete", file=sys.stderr)
        else:
            print(f"ecoramp: study interrupted; finished runs are kept: rerun with --resume --out {out}", file=sys.stderr)
        return 130
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(worker_main(sys.argv[1:]))
