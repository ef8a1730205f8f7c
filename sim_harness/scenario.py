"""Scenario definition: network, Table I demand phases, vehicle model, zones, baselines.

A scenario is a TOML file. `scenario1` and `scenario2` ship in `sim_harness/scenarios/`;
any other path to a .toml file works too. Every omitted field takes the default below; an
unknown or malformed field raises `UserError` naming it (e.g. `phases[1].main_pcu_h_ln`).

Flows are pcu/h per mainline lane and pcu/h on the (single-lane) ramp; every vehicle is a
passenger-car CAV, so 1 pcu = 1 vehicle.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from messages.errors import UserError, read_utf8
from messages.j2735 import LENGTH_MAX, WIDTH_MAX

from .network import NetworkParams

BUILTIN = ("scenario1", "scenario2")

MERGE_CAPACITY_PCU_H_LN = 1800.0  # pcu/h/ln: merge capacity observed in the paper (Sec. IV)
GAP_MIN_HEADWAY_S = 2.0  # s: paper's Gap_min = 2 s x v_i0 (Sec. IV)
CAR_FOLLOW_MODELS = ("Krauss", "IDM")


def _num(where: str, v: Any, lo: float | None = None, hi: float | None = None, *, strict_lo: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(where, "a finite number", v)
    if lo is not None and (v <= lo if strict_lo else v < lo):
        raise UserError(where, f"a number {'>' if strict_lo else '>='} {lo:g}", v)
    if hi is not None and v > hi:
        raise UserError(where, f"a number <= {hi:g}", v)
    return float(v)


@dataclass(frozen=True)
class Phase:
    """One demand phase (Table I): duration and inflows."""

    duration_s: float
    main_pcu_h_ln: float  # per mainline lane
    ramp_pcu_h: float


@dataclass(frozen=True)
class DemandParams:
    """Arrival process. Per mainline lane and on the ramp, headways are shifted negative
    exponential: h = min_headway_s + Exp(mean 3600/q - min_headway_s), so each stream has
    rate exactly q and no two arrivals closer than min_headway_s (HCM's shifted-exponential
    model for random arrivals). Each stream has its own generator spawned from the run seed.
    Vehicles enter at the start of their lane at depart speed; SUMO delays an insertion that
    would be unsafe (the delay is reported as `demand.mean_insert_delay_s`)."""

    min_headway_s: float = 1.0
    main_depart_speed_mps: float = 32.99  # = desired speed
    ramp_depart_speed_mps: float = 14.98  # = the paper's ramp entry speed 33.5 mph


@dataclass(frozen=True)
class VehicleParams:
    """One CAV type for every vehicle; SUMO's own car following for uncontrolled motion.

    - car_follow_model = "Krauss" (SUMO's default, safe-speed model), sigma = 0 (no
      random dawdling: automated driving). "IDM" is accepted too (uses headway_s as T,
      min_gap_m as s0, delta); with delta = 4 its free-flow branch cannot carry 1600
      veh/h/ln near v0 (equilibrium flow at 30 m/s ~ 1200 veh/h), so it is not the default.
    - headway_s = 1.75 (Krauss tau), min_gap_m = 2.5 (SUMO default), length_m = 5.0: lane
      capacity at the desired speed 32.99 / (32.99 * 1.75 + 2.5 + 5.0) * 3600 = 1820 veh/h,
      matching the paper's observed merge capacity of 1800 pcu/h/ln.
    - accel_mps2 = 2.499, decel_mps2 = 2.987: the paper's Acc_max 8.2 ft/s^2 and Acc_min
      -9.8 ft/s^2; also the bounds `World.set_accel` clamps commands to.
    - emergency_decel_mps2 = 9.0: SUMO's passenger-car default.
    - emission_class: SUMO's default HBEFA4 petrol passenger car (second-opinion fuel).
    """

    car_follow_model: str = "Krauss"
    length_m: float = 5.0
    width_m: float = 1.8
    min_gap_m: float = 2.5
    accel_mps2: float = 2.499
    decel_mps2: float = 2.987
    emergency_decel_mps2: float = 9.0
    desired_speed_mps: float = 32.99
    headway_s: float = 1.75
    sigma: float = 0.0
    delta: float = 4.0
    emission_class: str = "HBEFA4/PC_petrol_Euro-4"


@dataclass(frozen=True)
class Zones:
    """The paper's zones (Fig. 1) as s ranges (m). The mainline buffer's length varies
    (eq. 4); `main_buffer_max_m` caps it, upstream of `main_control`."""

    ramp_buffer: tuple[float, float] = (-400.0, -250.0)
    ramp_control: tuple[float, float] = (-250.0, 0.0)
    main_control: tuple[float, float] = (-250.0, 0.0)
    main_buffer_max_m: float = 1000.0
    merging_area: tuple[float, float] = (0.0, 300.0)


@dataclass(frozen=True)
class MeteringParams:
    """Ramp meter (ramp_metering, alinea): one car per green.

    - capacity_pcu_h_ln = 1800: the paper's merge capacity; the regulated (suggested) rate
      is capacity minus the mainline per-lane flow (see `suggested_rate`).
    - min_rate_veh_h = 240, max_rate_veh_h = 900: usual bounds of a single-lane
      one-car-per-green meter (FHWA Ramp Management and Control Handbook, 2006).
    - green_max_s = 3.0: the green ends when the released car has crossed the stop line,
      at the latest after this time.
    """

    capacity_pcu_h_ln: float = MERGE_CAPACITY_PCU_H_LN
    min_rate_veh_h: float = 240.0
    max_rate_veh_h: float = 900.0
    green_max_s: float = 3.0


@dataclass(frozen=True)
class AlineaParams:
    """ALINEA (Papageorgiou, Hadj-Salem, Blosseville 1991): r(k) = r(k-1) + K_R (o* - o(k)).

    - gain_veh_h = 70: K_R in veh/h per percent occupancy, the value of the 1991 paper.
    - target_occupancy_pct: o*; 0 means "derive": the critical occupancy of the scenario's
      IDM (density at capacity x vehicle length), slightly below which ALINEA should run.
    - interval_s = 60: control period of the 1991 field tests.
    - detector_s = 400: loops on every mainline lane 100 m past the end of the acceleration
      lane (ALINEA measures downstream of the merge, where its congestion shows first).
    """

    gain_veh_h: float = 70.0
    target_occupancy_pct: float = 0.0
    interval_s: float = 60.0
    detector_s: float = 400.0


@dataclass(frozen=True)
class SafetyParams:
    """Safety surrogates (see metrics.py for the exact definitions)."""

    gap_min_headway_s: float = GAP_MIN_HEADWAY_S  # paper's Gap_min = 2 s x v_i0
    ttc_threshold_s: float = 1.5  # s: SSAM's default TTC threshold (FHWA-HRT-08-051)
    headway_threshold_s: float = 1.0  # s: field-style short time-headway check
    stop_speed_mps: float = 0.1  # m/s: SUMO's halting-speed threshold
    queue_speed_mps: float = 2.2352  # m/s: 5 mph, HCM's queued-vehicle speed


@dataclass(frozen=True)
class SumoParams:
    """SUMO options. time_to_teleport_s = -1 disables teleports (a jam is never resolved by
    moving cars away); any teleport that still happens is counted and reported."""

    time_to_teleport_s: float = -1.0
    extra_args: tuple[str, ...] = ()


@dataclass(frozen=True)
class Scenario:
    name: str
    phases: tuple[Phase, ...]
    description: str = ""
    network: NetworkParams = field(default_factory=NetworkParams)
    demand: DemandParams = field(default_factory=DemandParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    zones: Zones = field(default_factory=Zones)
    metering: MeteringParams = field(default_factory=MeteringParams)
    alinea: AlineaParams = field(default_factory=AlineaParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    sumo: SumoParams = field(default_factory=SumoParams)
    source: str = ""  # file it was read from

    @property
    def total_s(self) -> float:
        return sum(p.duration_s for p in self.phases)

    def phase_at(self, t: float) -> Phase | None:
        """The phase in force at time t (s), None after the last one."""
        t0 = 0.0
        for p in self.phases:
            if t0 <= t < t0 + p.duration_s:
                return p
            t0 += p.duration_s
        return None

    def q_main_ln(self, t: float) -> float:
        """Configured mainline inflow at t, pcu/h per lane (0 after the last phase)."""
        p = self.phase_at(t)
        return p.main_pcu_h_ln if p else 0.0

    def q_ramp(self, t: float) -> float:
        """Configured ramp inflow at t, pcu/h (0 after the last phase)."""
        p = self.phase_at(t)
        return p.ramp_pcu_h if p else 0.0

    def q_suggested(self, t: float) -> float:
        """The regulated ramp inflow rate at t (veh/h), see `suggested_rate`."""
        m = self.metering
        return suggested_rate(self.q_main_ln(t), self.q_ramp(t), m.capacity_pcu_h_ln, m.min_rate_veh_h, m.max_rate_veh_h)

    def with_duration(self, duration_s: float, scale: bool = False) -> Scenario:
        """Scenario of `duration_s`: phases scaled to fit (scale=True) or the first
        `duration_s` of the schedule (truncate; a longer duration adds a demand-free tail)."""
        if not scale:
            return self
        k = duration_s / self.total_s
        return replace(self, phases=tuple(replace(p, duration_s=p.duration_s * k) for p in self.phases))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("source")
        d["phases"] = [asdict(p) for p in self.phases]
        for z in ("ramp_buffer", "ramp_control", "main_control", "merging_area"):
            d["zones"][z] = list(d["zones"][z])
        d["sumo"]["extra_args"] = list(d["sumo"]["extra_args"])
        return d


def suggested_rate(q_main_ln: float, q_ramp: float, capacity: float, min_rate: float, max_rate: float) -> float:
    """Default regulated ramp inflow (veh/h), the rule of the paper's fair comparison:

        q_suggested = min(ramp demand, clamp(capacity - q_main_ln, min_rate, max_rate))

    i.e. the ramp may fill the merge lane up to its capacity (1800 pcu/h/ln), never below
    the meter's minimum rate, never above the meter's maximum or the ramp demand.
    """
    return float(min(q_ramp, min(max(capacity - q_main_ln, min_rate), max_rate)))


# ----------------------------------------------------------------------------- loading

_TUPLE_FIELDS = {"ramp_buffer", "ramp_control", "main_control", "merging_area"}


def _build(cls, table: Any, where: str):
    if not isinstance(table, dict):
        raise UserError(where, "a table", table)
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, value in table.items():
        if key not in known:
            raise UserError(f"{where}.{key}", f"one of {', '.join(sorted(known))}", key)
        default = getattr(cls(), key) if cls is not Phase else None
        w = f"{where}.{key}"
        if key in _TUPLE_FIELDS:
            if not isinstance(value, list) or len(value) != 2:
                raise UserError(w, "[start_s, end_s]", value)
            kwargs[key] = (_num(w + "[0]", value[0]), _num(w + "[1]", value[1]))
        elif key == "extra_args":
            if not isinstance(value, list) or not all(isinstance(a, str) for a in value):
                raise UserError(w, "a list of strings", value)
            kwargs[key] = tuple(value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise UserError(w, "a string", value)
            kwargs[key] = value
        elif isinstance(default, int) and not isinstance(default, bool) and key == "main_lanes":
            if isinstance(value, bool) or not isinstance(value, int):
                raise UserError(w, "an integer", value)
            kwargs[key] = value
        else:
            kwargs[key] = _num(w, value)
    return cls(**kwargs)


# what a BSM can carry (J2735 VehicleSize): a longer or wider vehicle could not be sent to the RSU
_VEHICLE_MAX = {"length_m": LENGTH_MAX, "width_m": WIDTH_MAX}  # m


def _validate(sc: Scenario) -> None:
    for i, p in enumerate(sc.phases):
        w = f"phases[{i}]"
        _num(w + ".duration_s", p.duration_s, 0.0, strict_lo=True)
        _num(w + ".main_pcu_h_ln", p.main_pcu_h_ln, 0.0, 3600.0 / max(sc.demand.min_headway_s, 1e-9))
        _num(w + ".ramp_pcu_h", p.ramp_pcu_h, 0.0, 3600.0 / max(sc.demand.min_headway_s, 1e-9))
        for name, q in (("main_pcu_h_ln", p.main_pcu_h_ln), ("ramp_pcu_h", p.ramp_pcu_h)):
            if q > 0 and 3600.0 / q <= sc.demand.min_headway_s:
                raise UserError(f"{w}.{name}", f"a flow below 3600/min_headway_s = {3600 / sc.demand.min_headway_s:g}", q)
    d = sc.demand
    _num("demand.min_headway_s", d.min_headway_s, 0.0, 10.0)
    v = sc.vehicle
    # SUMO refuses a departure faster than the vehicle type's maxSpeed (= desired_speed_mps)
    _num("demand.main_depart_speed_mps", d.main_depart_speed_mps, 0.0, min(sc.network.main_speed_mps, v.desired_speed_mps))
    _num("demand.ramp_depart_speed_mps", d.ramp_depart_speed_mps, 0.0, min(sc.network.ramp_speed_mps, v.desired_speed_mps))
    for name, lo in (("length_m", 1.0), ("width_m", 0.5), ("min_gap_m", 0.0), ("accel_mps2", 0.1),
                     ("decel_mps2", 0.1), ("desired_speed_mps", 1.0), ("headway_s", 0.1), ("delta", 1.0)):
        _num(f"vehicle.{name}", getattr(v, name), lo, _VEHICLE_MAX.get(name))
    _num("vehicle.emergency_decel_mps2", v.emergency_decel_mps2, v.decel_mps2)
    _num("vehicle.sigma", v.sigma, 0.0, 1.0)
    if v.car_follow_model not in CAR_FOLLOW_MODELS:
        raise UserError("vehicle.car_follow_model", " or ".join(CAR_FOLLOW_MODELS), v.car_follow_model)
    z, n = sc.zones, sc.network
    lo_r, lo_m, hi = -n.ramp_m, -n.upstream_m, n.accel_lane_m + n.downstream_m
    for name, (a, b), lo in (("ramp_buffer", z.ramp_buffer, lo_r), ("ramp_control", z.ramp_control, lo_r),
                              ("main_control", z.main_control, lo_m), ("merging_area", z.merging_area, 0.0)):
        if not (lo - 1e-9 <= a < b <= hi + 1e-9):
            raise UserError(f"zones.{name}", f"[start, end] with {lo:g} <= start < end <= {hi:g} (m, path coordinate)", [a, b])
    if z.merging_area[0] != 0.0:  # (the RSU's merging area is [0, merge_length]: s = 0 is where it starts)
        raise UserError("zones.merging_area", "[0, end]: the merging area starts at the merge point s=0", list(z.merging_area))
    if z.ramp_buffer[1] != z.ramp_control[0]:
        raise UserError("zones.ramp_buffer", f"to end where ramp_control starts ({z.ramp_control[0]:g})", list(z.ramp_buffer))
    if z.ramp_control[1] > 0 or z.main_control[1] > 0:
        raise UserError("zones.ramp_control", "control zones ending at or before the merge point s=0", list(z.ramp_control))
    _num("zones.main_buffer_max_m", z.main_buffer_max_m, 0.0, z.main_control[0] - lo_m)
    m = sc.metering
    _num("metering.capacity_pcu_h_ln", m.capacity_pcu_h_ln, 0.0, strict_lo=True)
    _num("metering.min_rate_veh_h", m.min_rate_veh_h, 0.0, strict_lo=True)
    _num("metering.max_rate_veh_h", m.max_rate_veh_h, m.min_rate_veh_h, 1800.0)
    _num("metering.green_max_s", m.green_max_s, 0.5, 10.0)
    a = sc.alinea
    _num("alinea.gain_veh_h", a.gain_veh_h, 0.0, strict_lo=True)
    _num("alinea.target_occupancy_pct", a.target_occupancy_pct, 0.0, 100.0)
    _num("alinea.interval_s", a.interval_s, 1.0)
    _num("alinea.detector_s", a.detector_s, 0.0, hi - 1.0, strict_lo=True)
    s = sc.safety
    for name in ("gap_min_headway_s", "ttc_threshold_s", "headway_threshold_s", "stop_speed_mps", "queue_speed_mps"):
        _num(f"safety.{name}", getattr(s, name), 0.0, strict_lo=True)
    t = sc.sumo.time_to_teleport_s
    if t != -1.0:
        _num("sumo.time_to_teleport_s", t, 0.0, strict_lo=True)


_SECTIONS = {
    "network": NetworkParams,
    "demand": DemandParams,
    "vehicle": VehicleParams,
    "zones": Zones,
    "metering": MeteringParams,
    "alinea": AlineaParams,
    "safety": SafetyParams,
    "sumo": SumoParams,
}


def scenario_from_dict(data: dict[str, Any], source: str = "", default_name: str = "custom") -> Scenario:
    """Build and validate a Scenario from a parsed TOML table."""
    allowed = {"name", "description", "phases", *_SECTIONS}
    for key in data:
        if key not in allowed:
            raise UserError(key, f"one of {', '.join(sorted(allowed))}", key)
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name or any(c in name for c in "/*$#?\\ "):
        raise UserError("name", "a non-empty string without / * $ # ? \\ or spaces", name)
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise UserError("description", "a string", desc)
    raw_phases = data.get("phases")
    if not isinstance(raw_phases, list) or not raw_phases:
        raise UserError("phases", "a non-empty array of tables [[phases]]", raw_phases)
    phases = []
    for i, ph in enumerate(raw_phases):
        w = f"phases[{i}]"
        if not isinstance(ph, dict):
            raise UserError(w, "a table", ph)
        for key in ("duration_s", "main_pcu_h_ln", "ramp_pcu_h"):
            if key not in ph:
                raise UserError(f"{w}.{key}", "a number (required)")
        phases.append(_build(Phase, ph, w))
    kwargs = {k: _build(cls, data[k], k) for k, cls in _SECTIONS.items() if k in data}
    sc = Scenario(name=name, description=desc, phases=tuple(phases), source=source, **kwargs)
    _validate(sc)
    return sc


def load_scenario(spec: str | Path, field_name: str = "--scenario") -> Scenario:
    """Load a built-in scenario by name or a TOML file by path."""
    spec_s = str(spec)
    if spec_s in BUILTIN:
        text = resources.files("sim_harness").joinpath("scenarios", f"{spec_s}.toml").read_text()
        source = f"builtin:{spec_s}"
        default_name = spec_s
    else:
        path = Path(spec_s)
        if path.suffix != ".toml" or not path.is_file():
            raise UserError(field_name, f"{' or '.join(BUILTIN)} or a path to an existing .toml file", spec_s)
        text = read_utf8(path, f"{field_name} {spec_s}", "TOML")
        source = str(path)
        default_name = path.stem
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{field_name} {spec_s}", "valid TOML", str(exc)) from None
    try:
        return scenario_from_dict(data, source=source, default_name=default_name)
    except UserError as exc:
        raise UserError(f"{spec_s}: {exc.field}", exc.expected, exc.got) from None
