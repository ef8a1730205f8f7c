"""Strategy plug-ins: no_control, ramp_metering, alinea (here) and optimal_control (closed loop).

A strategy is one object per run. The runner calls `start` once, then per step
`before_step` (decide and actuate for the coming step), `World.step`, `after_step`, and
`finish` at the end (its dict is merged into summary.json). Strategies are named in
STRATEGIES as "module:Class" and imported only when chosen.

Strategy options come from `ecoramp run --opt KEY=VALUE` (repeatable). A strategy lists
the keys it accepts in its OPTIONS table {key: (type, default, help)}; unknown keys or
values of the wrong type are a UserError.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from messages.errors import UserError

from .network import E_RAMP
from .scenario import Scenario, VehicleParams

METER_YELLOW_S = 1.0  # s: yellow after each green (a car too close to stop may pass)
Q_SUGGESTED_FLOOR_VEH_H = 1.0  # veh/h: q_suggested 0 (mainline at capacity) would close the ramp for good

STRATEGIES: dict[str, str] = {
    "no_control": "sim_harness.strategies:NoControl",
    "ramp_metering": "sim_harness.strategies:RampMetering",
    "alinea": "sim_harness.strategies:Alinea",
    "optimal_control": "sim_harness.closed_loop:OptimalControlStrategy",
    # the same controllers in one process without Zenoh: a reference and a benchmark baseline
    "optimal_control_inproc": "sim_harness.inprocess:InProcessOptimalControl",
}


@dataclass
class RunContext:
    """What a strategy knows about its run besides the World."""

    scenario: Scenario
    seed: int
    out_dir: Path
    run_id: str  # also the Rerun recording id
    strategy: str
    duration_s: float
    step_s: float
    options: dict[str, Any] = field(default_factory=dict)  # validated against the strategy's OPTIONS
    record: bool = False  # the run writes a Rerun recording (strategies add their own part)

    def q_main_ln(self, t: float) -> float:
        """Mainline inflow at t (pcu/h/ln), known from the corridor level (the demand table)."""
        return self.scenario.q_main_ln(t)

    def q_ramp(self, t: float) -> float:
        """Ramp demand at t (pcu/h)."""
        return self.scenario.q_ramp(t)

    def q_suggested(self, t: float) -> float:
        """Regulated ramp inflow rate at t (veh/h): scenario.suggested_rate (the fair-comparison rule)."""
        return self.scenario.q_suggested(t)


class Strategy:
    """Base class: SUMO does everything (car following, lane changes); nothing to report."""

    name = "base"
    OPTIONS: dict[str, tuple[type, Any, str]] = {}

    @classmethod
    def check_options(cls, o: dict[str, Any]) -> None:
        """Cross-value checks of resolved options (UserError); runs before the run directory is touched."""

    @classmethod
    def check_run(cls, o: dict[str, Any], scenario, step_s: float) -> None:
        """Checks of resolved options against the run's scenario and step (UserError); before the run
        directory is touched."""

    def start(self, world, run: RunContext) -> None:
        self.run = run

    def before_step(self, world) -> None:
        pass

    def after_step(self, world, ev) -> None:
        pass

    def finish(self, world) -> dict:
        return {}


_TOML_KINDS = {bool: "a boolean (true or false, unquoted)", int: "an integer", float: "a number", str: "a string"}
_BOOL_WORDS = (("true", "false"), ("yes", "no"), ("on", "off"), ("1", "0"))  # --opt KEY=WORD, either case
_CLI_KINDS = {bool: f"a boolean ({', '.join('/'.join(w) for w in _BOOL_WORDS)})", int: "an integer",
              float: "a finite number", str: "a string"}


def convert_option(key: str, kind: type, raw: Any, typed: bool = False) -> Any:
    """An option value of type `kind`. From `--opt KEY=VALUE` (typed=False) text is parsed and a
    literal taken back as text for a str option; from a typed source (a study's TOML, typed=True)
    the value must already be of the kind: `fallback = "false"` is a string, not a boolean."""
    if isinstance(raw, kind) and not (kind in (int, float) and isinstance(raw, bool)):
        return raw
    if typed:
        if kind is float and isinstance(raw, int) and not isinstance(raw, bool):
            return float(raw)
        raise UserError(f"--opt {key}", _TOML_KINDS.get(kind, f"a {kind.__name__}"), raw)
    if kind is str and isinstance(raw, (bool, int, float)):  # --opt pool_cmd=false was read as a TOML literal
        return str(raw).lower() if isinstance(raw, bool) else str(raw)
    if kind is bool and type(raw) is int and raw in (0, 1):  # --opt fallback=1 was read as the integer 1
        return raw == 1
    if isinstance(raw, str):
        try:
            if kind is bool:
                for yes, no in _BOOL_WORDS:
                    if raw.lower() in (yes, no):
                        return raw.lower() == yes
                raise ValueError(raw)
            val = kind(raw)
            if kind is float and not math.isfinite(val):
                raise ValueError(raw)
            return val
        except ValueError:
            pass
    if kind is float and isinstance(raw, int) and not isinstance(raw, bool):
        return float(raw)
    raise UserError(f"--opt {key}", _CLI_KINDS.get(kind, f"a {kind.__name__}"), raw)


def resolve_options(cls: type, name: str, raw: dict[str, Any]) -> dict[str, Any]:
    """Defaults of cls.OPTIONS updated with the user's --opt values (checked and converted)."""
    table = getattr(cls, "OPTIONS", {}) or {}
    out = {k: spec[1] for k, spec in table.items()}
    for key, value in raw.items():
        if key not in table:
            valid = ", ".join(sorted(table)) or "none"
            raise UserError(f"--opt {key}", f"an option of strategy {name} ({valid})", key)
        out[key] = convert_option(key, table[key][0], value)
    cls.check_options(out)
    return out


def load_strategy(name: str) -> type:
    """The strategy class for `name` (imported lazily); UserError if unknown or not built."""
    if name not in STRATEGIES:
        raise UserError("--strategy", f"one of {', '.join(STRATEGIES)}", name)
    module, _, attr = STRATEGIES[name].partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            raise UserError("--strategy", f"an available strategy: {name} needs {module}, which is not built yet", name) from None
        raise
    cls = getattr(mod, attr, None)
    if cls is None:
        raise UserError("--strategy", f"an available strategy: {module} has no {attr} yet", name)
    return cls


def add_strategy_arguments(parser) -> None:
    """Hook for strategy-specific `ecoramp run` flags (lead: add groups here; values land in
    args and can be copied into RunContext.options by run_cmd.options_from_args)."""
    return None


# ----------------------------------------------------------------------------- no control


class NoControl(Strategy):
    """SUMO's own car following (Krauss/IDM) and lane changing (LC2013); meter kept green."""

    name = "no_control"


# ----------------------------------------------------------------------------- ramp meter


class RampMeter:
    """One-car-per-green meter at the ramp's stop line, driven by setRedYellowGreenState.

    Greens start every 3600/rate s. A green ends as soon as one vehicle has crossed the stop
    line (left the `ramp` edge), or after green_max_s; then METER_YELLOW_S of yellow (a car
    too close to stop with its comfortable deceleration may still pass, as at any signal)
    and red until the next cycle.
    """

    def __init__(self, world, rate_veh_h: float, green_max_s: float):
        self.world = world
        self.green_max_s = green_max_s
        self.rate = float(rate_veh_h)
        self.green = False
        self.yellow_until = -math.inf
        self.green_start = -math.inf
        self.next_green = 0.0
        self.releases: list[float] = []  # times a vehicle crossed the stop line
        self.greens: list[float] = []
        self.green_releases: list[int] = []
        self._on_ramp: set[str] = set()
        self._ramp_code = world.edge_names.index(E_RAMP)
        world.set_meter("r")

    def set_rate(self, rate_veh_h: float) -> None:
        """New rate from now on: the next green starts one new cycle after the last one."""
        self.rate = float(rate_veh_h)
        self.next_green = (self.greens[-1] if self.greens else self.world.t) + 3600.0 / self.rate

    def before_step(self, t: float) -> None:
        if self.green and t - self.green_start >= self.green_max_s - 1e-9:
            self._end_green(t)
        if self.yellow_until > -math.inf and t >= self.yellow_until - 1e-9:
            self.yellow_until = -math.inf
            self.world.set_meter("r")
        if not self.green and self.yellow_until == -math.inf and t >= self.next_green - 1e-9:
            self.green = True
            self.green_start = t
            self.greens.append(t)
            self.green_releases.append(0)
            self.next_green += 3600.0 / self.rate
            if self.next_green <= t:  # rate raised a lot: do not try to catch up
                self.next_green = t + 3600.0 / self.rate
            self.world.set_meter("G")

    def _end_green(self, t: float) -> None:
        self.green = False
        self.yellow_until = t + METER_YELLOW_S
        self.world.set_meter("y")

    def after_step(self, frame, t: float) -> None:
        """Count stop-line crossings of this step; end the green after the first one."""
        on_ramp = {frame.ids[k] for k in np.flatnonzero(frame.edge == self._ramp_code)}
        present = set(frame.ids)
        crossed = [v for v in self._on_ramp if v not in on_ramp and v in present]
        self._on_ramp = on_ramp
        if crossed:
            self.releases.extend([t] * len(crossed))
            if self.green_releases:
                self.green_releases[-1] += len(crossed)
            if self.green:
                self._end_green(t)

    def report(self) -> dict:
        rel = np.asarray(self.releases)
        gaps = np.diff(rel) if rel.size > 1 else np.zeros(0)
        return {
            "greens": len(self.greens),
            "releases": len(self.releases),
            "max_releases_per_green": int(max(self.green_releases, default=0)),
            "mean_release_interval_s": float(gaps.mean()) if gaps.size else None,
            "final_rate_veh_h": self.rate,
        }


class RampMetering(Strategy):
    """Fixed-rate one-car-per-green meter at the regulated inflow rate q_suggested(t)
    (the paper's fair comparison); `--opt rate_veh_h=R` fixes the rate instead."""

    name = "ramp_metering"
    OPTIONS = {"rate_veh_h": (float, 0.0, "fixed meter rate in veh/h (0 = q_suggested(t))")}

    def start(self, world, run: RunContext) -> None:
        super().start(world, run)
        # (run_scenario has; a RunContext built by hand may not have)
        self.check_run(run.options, run.scenario, run.step_s)
        self.fixed = float(run.options.get("rate_veh_h", 0.0))
        m = run.scenario.metering
        self.meter = RampMeter(world, self._rate(0.0), m.green_max_s)
        self.meter.next_green = 0.0
        self.rate_log: list[tuple[float, float]] = [(0.0, self.meter.rate)]

    @classmethod
    def check_run(cls, o: dict[str, Any], scenario, step_s: float) -> None:
        fixed, m = float(o.get("rate_veh_h", 0.0)), scenario.metering
        if fixed and not m.min_rate_veh_h <= fixed <= m.max_rate_veh_h:
            raise UserError("--opt rate_veh_h", f"0 (follow q_suggested) or a rate in [{m.min_rate_veh_h:g}, "
                            f"{m.max_rate_veh_h:g}] veh/h (the scenario's meter)", fixed)

    def _rate(self, t: float) -> float:
        if self.fixed:
            return self.fixed
        return max(self.run.q_suggested(t), Q_SUGGESTED_FLOOR_VEH_H)

    def before_step(self, world) -> None:
        r = self._rate(world.t)
        if r != self.meter.rate:
            self.meter.set_rate(r)
            self.rate_log.append((world.t, r))
        self.meter.before_step(world.t)

    def after_step(self, world, ev) -> None:
        self.meter.after_step(world.frame, world.t)

    def finish(self, world) -> dict:
        rep = self.meter.report()
        rep["rate_schedule"] = [{"t": t, "rate_veh_h": r} for t, r in self.rate_log]
        return {"metering": rep}


def critical_occupancy_pct(v: VehicleParams, v_max: float) -> float:
    """Occupancy (%) of a point detector at the lane's capacity under SUMO's car following.

    Krauss (sigma 0): equilibrium headway h = tau + (minGap + L)/v, highest flow at v_max,
    occupancy = (L/v)/h. IDM: flow maximised numerically over the equilibrium speed."""
    if v.car_follow_model == "IDM":
        sp = np.linspace(0.5, v_max * 0.999, 4000)
        gap = (v.min_gap_m + sp * v.headway_s) / np.sqrt(1.0 - (sp / v_max) ** v.delta)
        q = sp / (gap + v.length_m)
        k = int(np.argmax(q))
        return float(100.0 * q[k] * v.length_m / sp[k])
    return float(100.0 * v.length_m / (v_max * v.headway_s + v.min_gap_m + v.length_m))


class Alinea(Strategy):
    """ALINEA occupancy feedback: every interval, r = r_prev + K_R (o* - o_out), clamped to
    the meter's [min, max] rate; o_out = mean occupancy (%) of the downstream loops over
    the interval. Drives the same one-car-per-green meter as ramp_metering."""

    name = "alinea"
    OPTIONS = {
        "gain_veh_h": (float, 0.0, "K_R in veh/h per % occupancy (0 = scenario's alinea.gain_veh_h)"),
        "target_occupancy_pct": (float, 0.0, "o* in % (0 = scenario's, or the derived critical occupancy)"),
        "interval_s": (float, 0.0, "control period in s (0 = scenario's alinea.interval_s)"),
    }

    @classmethod
    def check_options(cls, o: dict[str, Any]) -> None:
        # the scenario's own [alinea] bounds (sim_harness.scenario), or 0 for its value; finite already (convert_option)
        for key, ok, what in (("gain_veh_h", lambda v: v > 0, "> 0"),
                              ("target_occupancy_pct", lambda v: 0 < v <= 100, "in (0, 100]"),
                              ("interval_s", lambda v: v >= 1.0, ">= 1")):
            v = o.get(key, 0.0)
            if v != 0 and not ok(v):
                raise UserError(f"--opt {key}", f"a number {what}, or 0 for the scenario's value", v)

    def start(self, world, run: RunContext) -> None:
        super().start(world, run)
        a, m = run.scenario.alinea, run.scenario.metering
        opt = run.options
        self.gain = opt.get("gain_veh_h") or a.gain_veh_h
        self.interval = opt.get("interval_s") or a.interval_s
        self.o_crit = critical_occupancy_pct(run.scenario.vehicle, world.v_max)
        self.target = opt.get("target_occupancy_pct") or a.target_occupancy_pct or self.o_crit
        self.r_min, self.r_max = m.min_rate_veh_h, m.max_rate_veh_h
        r0 = min(max(run.q_suggested(0.0), self.r_min), self.r_max)
        self.meter = RampMeter(world, r0, m.green_max_s)
        self.meter.next_green = 0.0
        self._occ_sum = 0.0
        self._occ_n = 0
        self._next_update = self.interval
        self.log: list[dict] = []

    def before_step(self, world) -> None:
        self.meter.before_step(world.t)

    def after_step(self, world, ev) -> None:
        self.meter.after_step(world.frame, world.t)
        self._occ_sum += float(world.detector_occupancy_pct().mean())
        self._occ_n += 1
        if world.t >= self._next_update - 1e-9:
            occ = self._occ_sum / max(self._occ_n, 1)
            r = self.meter.rate + self.gain * (self.target - occ)
            r = min(max(r, self.r_min), self.r_max)
            self.meter.set_rate(r)
            self.log.append({"t": world.t, "occupancy_pct": occ, "rate_veh_h": r})
            self._occ_sum, self._occ_n = 0.0, 0
            self._next_update += self.interval

    def finish(self, world) -> dict:
        rep = self.meter.report()
        rep.update({
            "gain_veh_h": self.gain,
            "target_occupancy_pct": self.target,
            "critical_occupancy_pct": self.o_crit,
            "interval_s": self.interval,
            "updates": self.log,
        })
        return {"alinea": rep}
