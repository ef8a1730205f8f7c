"""The ramp level as one object: `RampController.step(t, obs) -> ControlOutput`.

Pure: observations and time in, commands and events out; no I/O, no wall clock (the search
time in `Decision.elapsed_ms` is informational only and never steers a decision).

Per step:
1. Update the vehicle table; a vehicle absent from `obs` for longer than `drop_after_s` is
   dropped (VehicleDropped) and its group replanned (see below); shorter gaps are bridged
   by a constant-speed extrapolation.
2. Release groups whose members have all passed the merging area (GroupReleased).
3. Find the ramp leader (zones.ramp_leader); when it passes the ramp buffer's downstream
   boundary, form a group (GroupFormed): the ramp vehicles in the buffer behind it, the
   mainline lane-0 vehicles in the eq. 4 buffer, and choose the merge order (Decision).
4. Inflow regulation: hold the ramp leader back while its IDM ETA to the trigger point is
   earlier than last decision + t_proper (mode "hold").
5. Receding-horizon control of every live group (mode "track"), with the constraint
   handling of rsu/receding.py.
6. Same-lane safety filter on every command (rsu/safety.py): u = min(u, u_safe) against
   each vehicle that is, or may become within the step, the commanded vehicle's same-lane
   leader -- member or not (the LQ string sees only its members and one predecessor) --
   and a floor on tracker braking from the commanded followers (SafetyFilterActive,
   stats filter_*).

Safe admission (`safe_admission`): a ramp vehicle joins a group, and a hold starts, only
with safety.barrier_relative >= 0 to its same-lane leader (a vehicle closing too fast to
settle at Gap_min is left to the next decision; the ramp leader's decision waits for it, at
most until half-way through the control zone). Mainline vehicles are the group's slots: a
lost one (gap still >= Gap_min but closing too fast) ends the mainline list, a gap already
short is taken and reopened by the filter. v_i0, which defines a member's Gap_min, is its
speed when its control began (the hold, for a held ramp leader). The price: a ramp leader
queued closer than Gap_min (a queue that the group did not absorb) is not held, and may reach
the trigger before t_proper (README, "Inflow regulation waits for a safe gap").

Merge-order tail rule (`main_tail`): when a non-member follows the group's last mainline
vehicle in lane 0 within (N + 1) reference slots, the chosen order must end with a mainline
member: the slots behind the last mainline member are not the group's to give.

Replanning after a drop: if no remaining member has reached the merge point the merge-order
search runs again on the remaining members; otherwise the chosen order minus the dropped
vehicle is kept (the merged vehicles' order can no longer change) and only the gains are
recomputed. Either way a Decision with reason "replan" is emitted.

The group's predecessor is the nearest vehicle ahead of the group's most downstream member
in the merge stream (mainline lane 0 and the ramp) that is not a member; it is predicted at
constant speed, always checked as a constraint, and enters the LQ cost when close
(TrackerConfig.lead_range_s).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Literal

import numpy as np

from . import params
from .errors import ParameterError
from .inflow import IdmParams, default_q_suggested, hold_accel, idm_accel, idm_eta, t_proper
from .merge_order import PatternCache, SearchConfig, SearchResult, Veh, Weights, eta_to_merge, gap_reference, predict_order, rollout_positions, search
from .receding import GroupTracker, Member, Pred, TrackerConfig, keeps_gap_min, lead_in_range
from .safety import SAFETY_BRAKE, SAFETY_MARGIN_M, SAFETY_RATE, SAFETY_RECOVERY, accel_bound, accel_bound_relative, barrier_relative, leader_accel_floor
from .zones import Zones, main_buffer_end, main_buffer_length, mainline_density, ramp_leader

WARM_MIN_VEHICLES = 8  # -  warm-up from this group size: below it (<= 35 orders) a cold search takes < 10 ms

__all__ = [
    "VehicleObs",
    "Command",
    "ControlOutput",
    "ControlConfig",
    "RampController",
    "LeaderChanged",
    "GroupFormed",
    "Decision",
    "GroupReleased",
    "VehicleDropped",
    "InflowHold",
    "SafetyFilterActive",
]


@dataclass(frozen=True)
class VehicleObs:
    """What the RSU believes about one vehicle (from its BSM)."""

    vid: str
    origin: Literal["main", "ramp"]
    s: float  # m, path coordinate (0 at the merge point)
    v: float  # m/s
    a: float  # m/s^2
    lane: int  # 0 = mainline rightmost lane (the merge lane); -1 = the acceleration lane, if known
    t: float  # s, sim time the observation refers to
    length: float = params.VEHICLE_LENGTH  # m


@dataclass(frozen=True)
class Command:
    vid: str
    accel: float  # m/s^2
    mode: Literal["track", "hold"]
    group_id: int  # -1 for a hold (the ramp leader is in no group yet)


@dataclass
class ControlOutput:
    commands: dict[str, Command]
    released: list[str]
    events: list[object]


@dataclass(frozen=True)
class LeaderChanged:
    t: float
    vid: str | None
    previous: str | None


@dataclass(frozen=True)
class GroupFormed:
    t: float
    group_id: int
    main: tuple[str, ...]
    ramp: tuple[str, ...]
    predecessor: str | None
    main_buffer: tuple[float, float]  # m, [start, end] of the eq. 4 buffer used


@dataclass(frozen=True)
class Decision:
    t: float
    group_id: int
    reason: str  # "trigger" | "replan"
    policy: str
    orders: tuple[tuple[str, ...], ...]
    fuel_ml: tuple[float, ...]
    chosen: tuple[str, ...]
    chosen_fuel_ml: float
    elapsed_ms: float
    cache_hit: bool
    predicted_t: np.ndarray  # (K+1,) s, relative to t
    predicted_s: dict[str, np.ndarray]  # vid -> (K+1,) m
    predicted_v: dict[str, np.ndarray]  # vid -> (K+1,) m/s
    score_ml: tuple[float, ...]  # per order, what the choice minimised (merge_order.search)
    chosen_score_ml: float
    # per order: allowed (the main-tail rule) and, if order_checks tried it, its plan kept Gap_min
    feasible: tuple[bool, ...]


@dataclass(frozen=True)
class GroupReleased:
    t: float
    group_id: int
    members: tuple[str, ...]


@dataclass(frozen=True)
class VehicleDropped:
    t: float
    vid: str
    group_id: int | None
    absent_s: float


@dataclass(frozen=True)
class InflowHold:
    """The ramp leader starts being held back (its IDM ETA is earlier than t_target)."""

    t: float
    vid: str
    eta_s: float  # s, IDM-predicted arrival at the trigger (absolute sim time)
    t_target: float  # s, last decision + t_proper


@dataclass(frozen=True)
class SafetyFilterActive:
    """The same-lane safety filter (rsu/safety.py) starts lowering a vehicle's command."""

    t: float
    vid: str
    leader: str  # the binding same-lane (or about-to-be same-lane) leader
    gap_m: float  # m, bumper to bumper, now
    gap_min_m: float  # m, headway x v_i0 (without the margin)
    accel_nominal: float  # m/s^2, the LQ / hold command
    accel_safe: float  # m/s^2, what is sent


_SECTIONS = {"weights": Weights, "zones": Zones, "idm": IdmParams}


@dataclass(frozen=True)
class ControlConfig:
    dt: float = params.DT  # s
    horizon_s: float = params.HORIZON_S  # s
    weights: Weights = field(default_factory=Weights)
    zones: Zones = field(default_factory=Zones)
    idm: IdmParams = field(default_factory=IdmParams)
    v_desired: float = params.V_DESIRED  # m/s
    acc_min: float = params.ACC_MIN  # m/s^2
    acc_max: float = params.ACC_MAX  # m/s^2
    gap_headway: float = params.GAP_HEADWAY  # s
    gap_ref_margin: float = params.GAP_REF_MARGIN  # -
    terminal: str = "dare"  # "dare" | "q"
    policy: str = "optimal"  # "optimal" | "fcfs"
    max_main: int = 6
    max_ramp: int = 6
    drop_after_s: float = 0.5  # s
    capacity: float = params.MERGE_CAPACITY  # veh/s/lane
    q_suggested_min: float = params.Q_SUGGESTED_MIN  # veh/s
    a_nominal: float = params.A_NOMINAL  # m/s^2
    cross_enforce_s: float = 0.0  # m
    check_horizon_s: float = 12.0  # s
    check_period_s: float = 1.0  # s
    window_min_s: float = 2.0  # s
    window_max_s: float = 20.0  # s
    lead_range_s: float = 5.0  # s
    cache_entries: int = 64
    gap_ref_speed: float = params.GAP_REF_SPEED  # m/s  gap reference uses max(v_i0, this), see params
    progress_weight: float = params.PROGRESS_WEIGHT  # -  order score: fuel + this x cruise fuel of the distance shortfall
    main_tail: bool = True  # merge orders end with a mainline member when non-members follow it
    order_checks: int = 0  # -  cheapest orders checked for Gap_min before the choice (0: fuel alone, the paper)
    safety_filter: bool = True  # u = min(u_LQ, u_safe) against every same-lane leader (rsu/safety.py)
    safety_margin_m: float = SAFETY_MARGIN_M  # m
    safety_brake: float = SAFETY_BRAKE  # m/s^2
    safety_rate: float = SAFETY_RATE  # 1/s
    safety_recovery: float = SAFETY_RECOVERY  # m/s
    safe_admission: bool = True  # join a group / start a hold only with barrier h >= 0 (rsu/safety.py)
    cross_lookahead_s: float = 3.0  # s  the filter counts the other stream's vehicles this early

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.search_config().validate()
        self.zones.validate()
        for name in ("v0", "T", "a", "b", "delta"):
            if not getattr(self.idm, name) > 0:
                raise ParameterError(f"idm.{name}", "a number > 0", getattr(self.idm, name))
        if not self.idm.s0 >= 0:
            raise ParameterError("idm.s0", "a distance >= 0 m", self.idm.s0)
        if self.policy not in ("optimal", "fcfs"):
            raise ParameterError("policy", "one of optimal|fcfs", self.policy)
        for name, hi in (("max_main", 12), ("max_ramp", 12)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
                raise ParameterError(name, f"an integer in [0, {hi}]", v)
        if self.max_ramp < 1:
            raise ParameterError("max_ramp", "an integer in [1, 12]", self.max_ramp)
        if self.max_main + self.max_ramp > 14:
            raise ParameterError("max_main + max_ramp", "at most 14 (C(14,7) = 3432 orders)", self.max_main + self.max_ramp)
        positive = ("drop_after_s", "capacity", "q_suggested_min", "a_nominal", "check_horizon_s", "check_period_s",
                    "window_min_s", "window_max_s", "lead_range_s", "safety_brake", "safety_rate", "safety_recovery")
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ParameterError(name, "a finite number > 0", v)
        if self.window_max_s < self.window_min_s:
            raise ParameterError("window_max_s", f"a window >= window_min_s ({self.window_min_s:g} s)", self.window_max_s)
        for name in ("gap_ref_speed", "safety_margin_m", "cross_lookahead_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ParameterError(name, "a finite number >= 0", v)
        if self.safety_rate * self.dt > 1.0:
            raise ParameterError("safety_rate", f"a rate <= 1/dt ({1.0 / self.dt:g} 1/s)", self.safety_rate)
        for name in ("main_tail", "safety_filter", "safe_admission"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, "true or false", getattr(self, name))
        if isinstance(self.order_checks, bool) or not isinstance(self.order_checks, int) or self.order_checks < 0:
            raise ParameterError("order_checks", "an integer >= 0", self.order_checks)
        if not (isinstance(self.cache_entries, int) and self.cache_entries >= 1):
            raise ParameterError("cache_entries", "an integer >= 1", self.cache_entries)

    def search_config(self) -> SearchConfig:
        return SearchConfig(
            dt=self.dt, horizon_s=self.horizon_s, weights=self.weights, v_desired=self.v_desired,
            gap_headway=self.gap_headway, gap_ref_margin=self.gap_ref_margin, acc_min=self.acc_min,
            acc_max=self.acc_max, terminal=self.terminal, a_nominal=self.a_nominal,
            gap_ref_speed=self.gap_ref_speed, progress_weight=self.progress_weight,
        )

    def tracker_config(self) -> TrackerConfig:
        return TrackerConfig(
            search=self.search_config(), cross_enforce_s=self.cross_enforce_s,
            check_horizon_s=self.check_horizon_s, check_period_s=self.check_period_s,
            window_min_s=self.window_min_s, window_max_s=self.window_max_s, lead_range_s=self.lead_range_s,
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> ControlConfig:
        """Build from a (TOML/JSON) mapping; unknown keys and bad values name the field."""
        if not isinstance(d, Mapping):
            raise ParameterError("control", "a table of settings", type(d).__name__)
        known = {f.name: f for f in fields(cls)}
        kw: dict[str, object] = {}
        for key, val in d.items():
            if key not in known:
                raise ParameterError(str(key), "one of " + ", ".join(sorted(known)), key)
            if key in _SECTIONS:
                kw[key] = _section(key, _SECTIONS[key], val)
            else:
                kw[key] = _coerce(key, known[key].default, val)
        return cls(**kw)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _section(name: str, typ: type, val: object) -> object:
    if not isinstance(val, Mapping):
        raise ParameterError(name, "a table of settings", type(val).__name__)
    known = {f.name: f for f in fields(typ)}
    kw = {}
    for key, v in val.items():
        if key not in known:
            raise ParameterError(f"{name}.{key}", "one of " + ", ".join(sorted(known)), key)
        kw[key] = _coerce(f"{name}.{key}", known[key].default, v)
    obj = typ(**kw)
    if hasattr(obj, "validate"):
        obj.validate(f"{name}." if name == "zones" else name)
    return obj


def _coerce(name: str, default: object, val: object) -> object:
    if isinstance(default, bool):
        if not isinstance(val, bool):
            raise ParameterError(name, "true or false", val)
        return val
    if isinstance(default, int):
        if isinstance(val, bool) or not isinstance(val, int):
            raise ParameterError(name, "an integer", val)
        return val
    if isinstance(default, float) or default is None:
        if val is None and default is None:
            return None
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ParameterError(name, "a number", val)
        if not math.isfinite(float(val)):
            raise ParameterError(name, "a finite number", val)
        return float(val)
    if isinstance(default, str):
        if not isinstance(val, str):
            raise ParameterError(name, "a string", val)
        return val
    return val


@dataclass
class _Group:
    gid: int
    members: list[Member]
    tracker: GroupTracker
    formed_t: float


class RampController:
    """Ramp-level data collection, merge-order decisions, inflow regulation, RH control."""

    def __init__(self, cfg: ControlConfig | None = None) -> None:
        cfg = ControlConfig() if cfg is None else cfg
        if not isinstance(cfg, ControlConfig):
            raise ParameterError("cfg", "a ControlConfig", type(cfg).__name__)
        cfg.validate()
        self.cfg = cfg
        self._scfg = cfg.search_config()
        self._tcfg = cfg.tracker_config()
        self._cache = PatternCache(cfg.cache_entries)
        self._known: dict[str, VehicleObs] = {}
        self._seen: dict[str, float] = {}
        self._groups: dict[int, _Group] = {}
        self._member_of: dict[str, int] = {}
        self._next_gid = 1
        self._leader: str | None = None
        self._holding: str | None = None
        self._last_decision_t: float | None = None
        self._last_n_ramp = 0
        self._q_main = 0.0
        self._q_sug: float | None = None
        self._t_last: float | None = None
        self._ctrl_v0: dict[str, float] = {}  # speed when the vehicle's current control began
        self._filtering: set[str] = set()  # vehicles whose command the safety filter lowers
        self._stats = {
            "steps": 0, "groups": 0, "decisions": 0, "replans": 0, "released": 0, "dropped": 0,
            "resolves": 0, "unsatisfiable": 0, "violations_now": 0, "hold_steps": 0, "rejected_obs": 0,
            "search_ms_max": 0.0, "search_ms_sum": 0.0,
            "filter_steps": 0, "filter_episodes": 0, "filter_saturated": 0, "main_tail_rule": 0,
            "order_gap_skips": 0, "order_gap_none": 0,
        }

    # -- inputs ----------------------------------------------------------------------------
    def set_demand(self, q_main_per_lane: float, q_suggested: float | None = None) -> None:
        """Mainline flow per lane and (optionally) the corridor's suggested ramp inflow, veh/s."""
        if isinstance(q_main_per_lane, bool) or not isinstance(q_main_per_lane, (int, float)) \
                or not math.isfinite(q_main_per_lane) or q_main_per_lane < 0:
            raise ParameterError("q_main_per_lane", "a flow >= 0 veh/s", q_main_per_lane)
        if q_suggested is not None and (not isinstance(q_suggested, (int, float)) or not math.isfinite(q_suggested)
                                        or q_suggested <= 0):
            raise ParameterError("q_suggested", "a flow > 0 veh/s or None (default rule)", q_suggested)
        self._q_main = float(q_main_per_lane)
        self._q_sug = None if q_suggested is None else float(q_suggested)

    @property
    def q_suggested(self) -> float:
        """q_suggested in force: the given one, else max(q_min, capacity - q_main)."""
        if self._q_sug is not None:
            return self._q_sug
        return default_q_suggested(self._q_main, self.cfg.capacity, self.cfg.q_suggested_min)

    # -- the step --------------------------------------------------------------------------
    def step(self, t: float, obs: Mapping[str, VehicleObs]) -> ControlOutput:
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            raise ParameterError("t", "a finite sim time in s", t)
        if self._t_last is not None and t < self._t_last:
            raise ParameterError("t", f"a time >= the previous step ({self._t_last:g} s)", t)
        self._t_last = t
        self._stats["steps"] += 1
        events: list[object] = []
        released: list[str] = []
        commands: dict[str, Command] = {}
        self._ingest(t, obs, events)
        self._release(t, events, released)
        self._update_leader(t, events)
        lead = self._known.get(self._leader) if self._leader else None
        if lead is not None and lead.s >= self.cfg.zones.trigger_s and self._may_form(lead):
            self._form_group(t, lead, events)
            self._update_leader(t, events)
        self._inflow(t, commands, events)
        for g in list(self._groups.values()):
            self._track(t, g, commands, events)
        self._ctrl_v0 = {vid: self._ctrl_v0.get(vid, self._known[vid].v) for vid in commands}
        if self.cfg.safety_filter:
            self._safety(t, commands, events)
        return ControlOutput(commands=commands, released=released, events=events)

    def warm_up(self, min_vehicles: int = WARM_MIN_VEHICLES, stop: Callable[[], bool] = lambda: False) -> int:
        """Fill the gain cache for the group sizes of at least `min_vehicles` (both predecessor cases),
        the largest first, in at most half the cache, until `stop()` says so; returns the sizes filled.

        Pure memoisation (the decisions do not change): it moves the cold cost of a large group's
        first search (README, "RSU decision time") to start-up, where a realtime RSU can afford it and
        a control period cannot. The largest end up the most recently used, so the LRU evicts them last.
        """
        c = self.cfg
        if c.terminal != "dare":  # the search and prediction read the cache only with the DARE terminal
            return 0
        sizes = [(m, r, lead) for m in range(c.max_main + 1) for r in range(1, c.max_ramp + 1)
                 for lead in (False, True) if m + r >= min_vehicles]
        sizes.sort(key=lambda x: (-math.comb(x[0] + x[1], x[1]), x))
        done = []
        for size in sizes[: c.cache_entries // 2]:
            if stop():
                break
            self._cache.get(*size, self._scfg)
            done.append(size)
        for size in reversed(done):  # re-touch, smallest first
            self._cache.get(*size, self._scfg)
        return len(done)

    def stats(self) -> dict:
        s = dict(self._stats)
        s["groups_live"] = len(self._groups)
        s["controlled"] = len(self._member_of)
        s["search_ms_mean"] = s["search_ms_sum"] / s["decisions"] if s["decisions"] else 0.0
        s["cache_entries"] = len(self._cache)
        s["cache_mb"] = self._cache.nbytes() / 1e6
        s["q_suggested"] = self.q_suggested
        s["leader"] = self._leader
        return s

    # -- 1. vehicle table ------------------------------------------------------------------
    def _ingest(self, t: float, obs: Mapping[str, VehicleObs], events: list[object]) -> None:
        for vid, o in obs.items():
            if not _valid_obs(o):
                self._stats["rejected_obs"] += 1
                continue
            self._known[vid] = o
            self._seen[vid] = t
        for vid in list(self._known):
            if vid in obs and vid in self._seen and self._seen[vid] == t:
                continue
            absent = t - self._seen[vid]
            if absent > self.cfg.drop_after_s:
                self._drop(t, vid, absent, events)
            else:  # bridge a short loss: constant speed from the last observation
                o = self._known[vid]
                dt = t - o.t
                if dt > 0:
                    self._known[vid] = replace(o, s=o.s + o.v * dt, t=t)

    def _drop(self, t: float, vid: str, absent: float, events: list[object]) -> None:
        gid = self._member_of.pop(vid, None)
        self._known.pop(vid, None)
        self._seen.pop(vid, None)
        self._stats["dropped"] += 1
        events.append(VehicleDropped(t, vid, gid, absent))
        if vid == self._leader:
            self._leader = None
        if gid is not None:
            g = self._groups[gid]
            g.members = [m for m in g.members if m.vid != vid]
            if not g.members:
                del self._groups[gid]
                events.append(GroupReleased(t, gid, ()))
                return
            self._replan(t, g, events)

    # -- 2. release ------------------------------------------------------------------------
    def _release(self, t: float, events: list[object], released: list[str]) -> None:
        L = self.cfg.zones.merge_length
        for gid in list(self._groups):
            g = self._groups[gid]
            if all(self._known[m.vid].s >= L for m in g.members):
                ids = tuple(m.vid for m in g.members)
                for vid in ids:
                    self._member_of.pop(vid, None)
                released.extend(ids)
                del self._groups[gid]
                self._stats["released"] += 1
                events.append(GroupReleased(t, gid, ids))

    # -- 3. leader and decisions -----------------------------------------------------------
    def _update_leader(self, t: float, events: list[object]) -> None:
        ramp = [(o.vid, o.s) for o in self._known.values() if o.origin == "ramp"]
        ctrl_ramp = [self._known[v].s for v in self._member_of if self._known[v].origin == "ramp"]
        last = min(ctrl_ramp) if ctrl_ramp else None
        new = ramp_leader(ramp, set(self._member_of), last)
        if new != self._leader:
            events.append(LeaderChanged(t, new, self._leader))
            if self._holding == self._leader:
                self._holding = None
            self._leader = new

    def _form_group(self, t: float, lead: VehicleObs, events: list[object]) -> None:
        cfg, z = self.cfg, self.cfg.zones
        lo = z.trigger_s - z.ramp_buffer_len
        ramp = sorted(
            (o for o in self._known.values()
             if o.origin == "ramp" and o.vid not in self._member_of and lo <= o.s <= lead.s),
            key=lambda o: -o.s,
        )[: cfg.max_ramp]
        streams = self._streams() if cfg.safe_admission else None
        if streams is not None:
            ramp = ramp[:1] + _admitted(ramp[1:], lambda o: self._barrier_now(o, streams) >= 0.0)
        main_all = [o for o in self._known.values() if o.origin == "main" and o.lane == 0]
        q_sug = self.q_suggested
        free = [o for o in main_all if o.vid not in self._member_of]
        v_main = float(np.mean([o.v for o in main_all])) if main_all else cfg.v_desired
        d = mainline_density([o.s for o in main_all], z.density_window_m)
        if d is None:
            d = self._q_main / max(v_main, params.V_FLOW_FLOOR)
        L_main = main_buffer_length(self._q_main, q_sug, len(ramp), d, z.main_buffer_max_m)
        s_end = main_buffer_end(z, lead.s, lead.v, v_main, cfg.v_desired, cfg.a_nominal)
        main = sorted((o for o in free if s_end - L_main <= o.s <= s_end), key=lambda o: -o.s)[: cfg.max_main]
        if streams is not None:  # mainline vehicles make the slots: skip a lost one rather than none
            ok = [self._admissible_main(o, streams) for o in main]
            first = ok.index(True) if True in ok else len(main)
            main = _admitted(main[first:], lambda o: self._admissible_main(o, streams))
        gid = self._next_gid
        self._next_gid += 1
        members_obs = main + ramp
        pred = self._predecessor({o.vid for o in members_obs}, max(o.s for o in members_obs))
        events.append(GroupFormed(t, gid, tuple(o.vid for o in main), tuple(o.vid for o in ramp),
                                  None if pred is None else pred.vid, (s_end - L_main, s_end)))
        v0 = {o.vid: self._ctrl_v0.get(o.vid, o.v) for o in members_obs}  # held: since the hold began
        members = self._decide(t, gid, main, ramp, v0, pred, "trigger", events)
        tracker = GroupTracker(gid, members, self._tcfg)
        self._groups[gid] = _Group(gid, members, tracker, t)
        for m in members:
            self._member_of[m.vid] = gid
        self._stats["groups"] += 1
        self._last_decision_t = t
        self._last_n_ramp = len(ramp)

    def _decide(
        self, t: float, gid: int, main: list[VehicleObs], ramp: list[VehicleObs], v0: Mapping[str, float],
        pred: VehicleObs | None, reason: str, events: list[object],
    ) -> list[Member]:
        vm = [Veh(o.vid, "main", o.s, o.v, o.length, v0[o.vid]) for o in main]
        vr = [Veh(o.vid, "ramp", o.s, o.v, o.length, v0[o.vid]) for o in ramp]
        vp = self._scored_predecessor(pred, main + ramp, v0)
        tail = self.cfg.main_tail and self._tail_followed(main, len(ramp), {o.vid for o in main + ramp})
        res = search(vm, vr, vp, self._scfg, self._cache, self.cfg.policy, main_tail=tail)
        if res.allowed is not None and not bool(np.all(res.allowed)):
            self._stats["main_tail_rule"] += 1
        res, traj, feasible = self._feasible(res, vm, vr, vp, _tracked_pred(pred))
        order = res.order
        ms = res.elapsed_s * 1e3
        self._stats["decisions"] += 1
        if reason == "replan":
            self._stats["replans"] += 1
        self._stats["search_ms_max"] = max(self._stats["search_ms_max"], ms)
        self._stats["search_ms_sum"] += ms
        events.append(Decision(
            t, gid, reason, res.policy, tuple(res.orders), tuple(float(f) for f in res.fuel_ml), order,
            float(res.fuel_ml[res.chosen]), ms, res.cache_hit, traj["t"],
            {vid: traj["s"][:, i] for i, vid in enumerate(order)},
            {vid: traj["v"][:, i] for i, vid in enumerate(order)},
            tuple(float(f) for f in res.score_ml), float(res.score_ml[res.chosen]), feasible,
        ))
        by = {o.vid: o for o in main + ramp}
        return [Member(vid, by[vid].origin, by[vid].length, v0[vid]) for vid in order]

    def _feasible(
        self, res: SearchResult, vm: list[Veh], vr: list[Veh], vp: Veh | None, pred: Pred | None
    ) -> tuple[SearchResult, dict, tuple[bool, ...]]:
        """Eq. 3 holds Gap_min as a hard constraint, and fuel alone favours orders that cut gaps:
        take the cheapest allowed order whose predicted plan keeps Gap_min over the tracker's check
        horizon (receding.keeps_gap_min), trying at most `order_checks` of them in score order;
        if none does, the cheapest (the tracker re-solves it). Returns the result with that choice,
        the chosen order's predicted trajectory and, per order, whether it is allowed and (if
        checked) kept Gap_min.

        vp: the predecessor as scored (in the plan's cost only within the lead range); pred: as the
        tracker checks it (always, at constant speed)."""
        chosen = res.chosen
        feasible = [True] * len(res.patterns) if res.allowed is None else [bool(a) for a in res.allowed]
        if self.cfg.order_checks > 0 and res.policy == "optimal" and len(res.patterns) > 1:
            score = res.score_ml if res.allowed is None else np.where(res.allowed, res.score_ml, np.inf)
            # patterns are sorted (enumerate_patterns): a stable sort breaks ties as the search does
            ranked = [chosen] + [i for i in np.argsort(score, kind="stable").tolist()
                                 if i != chosen and np.isfinite(score[i])]
            ranked = ranked[: self.cfg.order_checks]
            steps = int(round(self._tcfg.check_horizon_s / self._scfg.dt))
            S = rollout_positions([res.patterns[i] for i in ranked], vm, vr, vp, self._scfg, steps, self._cache)
            pred_s = None if pred is None else pred.s + pred.v * self._scfg.dt * np.arange(S.shape[0])
            by = {x.vid: x for x in vm + vr}
            for j, i in enumerate(ranked):
                members = [Member(v, by[v].origin, by[v].length, by[v].v_gap) for v in res.orders[i]]
                if not keeps_gap_min(S[:, :, j], members, pred, pred_s, self._tcfg):
                    feasible[i] = False
                else:
                    if i != chosen:
                        self._stats["order_gap_skips"] += 1
                        res = replace(res, chosen=i)
                    break
            else:
                self._stats["order_gap_none"] += 1
        return res, predict_order(res.pattern, vm, vr, vp, self._scfg, self._cache), tuple(feasible)

    def _may_form(self, lead: VehicleObs) -> bool:
        """Safe admission of the ramp leader: wait (it drives on its own) while its barrier to
        the ramp vehicle ahead is negative, at most until half-way through the control zone."""
        if not self.cfg.safe_admission or lead.s >= 0.5 * self.cfg.zones.trigger_s:
            return True
        return self._barrier_now(lead, self._streams()) >= 0.0

    def _admissible_main(self, o: VehicleObs, streams) -> bool:
        """A mainline vehicle joins if its gap is safe (barrier_relative >= 0) or already short
        (< Gap_min: it is taken with its deficit, which the filter then reopens); not if it is
        about to become short whatever it does (closing too fast: neither)."""
        if self._barrier_now(o, streams) >= 0.0:
            return True
        g_min = self.cfg.gap_headway * o.v
        return any(self._known[lid].s - self._known[lid].length - o.s < g_min for lid in self._leaders(o, streams))

    def _streams(self) -> tuple[list[tuple[float, str]], list[tuple[float, str]]]:
        """Sorted (s, vid) lists: mainline vehicles in lane 0; ramp vehicles on the ramp path
        (lane 0, or -1 = the acceleration lane) -- both may be, or become, merge-lane leaders."""
        k = self._known.items()
        return (sorted((o.s, vid) for vid, o in k if o.origin == "main" and o.lane == 0),
                sorted((o.s, vid) for vid, o in k if o.origin == "ramp" and o.lane in (0, -1)))

    def _leaders(self, o: VehicleObs, streams, behind: frozenset[str] = frozenset()) -> list[str]:
        """The vehicles that are, or may become within a step, o's same-lane leader (see _safety)."""
        main0, ramp0 = streams
        # the other stream counts from `cross_lookahead_s` before the merging area: a lane change
        # may happen at its first metre, and the gap must be there by then
        x = self.cfg.cross_enforce_s - self.cfg.cross_lookahead_s * o.v
        if o.origin == "main":
            c = [_next_ahead(main0, o.s, -math.inf, o.vid, behind), _next_ahead(ramp0, o.s, x, o.vid, behind)]
        else:
            c = [_next_ahead(ramp0, o.s, -math.inf, o.vid, behind)]
            if o.s >= x:
                c.append(_next_ahead(main0, o.s, -math.inf, o.vid, behind))
        return [v for v in c if v is not None]

    def _barrier_now(self, o: VehicleObs, streams) -> float:
        """Admission test: min over o's leaders of safety.barrier_relative (m); +inf if none."""
        cfg = self.cfg
        g_star = cfg.gap_headway * self._ctrl_v0.get(o.vid, o.v) + cfg.safety_margin_m
        h = math.inf
        for lid in self._leaders(o, streams):
            lo_ = self._known[lid]
            h = min(h, barrier_relative(lo_.s - lo_.length - o.s, o.v, lo_.v, g_star, cfg.safety_brake))
        return h

    def _tail_followed(self, main: list[VehicleObs], n_ramp: int, members: set[str]) -> bool:
        """A non-member follows the group's last mainline vehicle in the merge lane closely
        enough to take the slots behind it: (n_ramp + 1) x (gap reference at v_desired + L)."""
        if not main or n_ramp == 0:
            return False
        last = min(main, key=lambda o: o.s)
        ref = float(gap_reference(np.array([self.cfg.v_desired]), self._scfg)[0]) + last.length
        lo = last.s - (n_ramp + 1) * ref
        return any(o.origin == "main" and o.lane == 0 and vid not in members and lo <= o.s < last.s
                   for vid, o in self._known.items())

    def _replan(self, t: float, g: _Group, events: list[object]) -> None:
        obs = {m.vid: self._known[m.vid] for m in g.members}
        v0 = {m.vid: m.v0 for m in g.members}
        pred = self._predecessor(set(obs), max(o.s for o in obs.values()))
        if all(o.s < 0.0 for o in obs.values()):
            main = sorted((o for o in obs.values() if o.origin == "main"), key=lambda o: -o.s)
            ramp = sorted((o for o in obs.values() if o.origin == "ramp"), key=lambda o: -o.s)
            members = self._decide(t, g.gid, main, ramp, v0, pred, "replan", events)
        else:
            members = list(g.members)
            self._stats["decisions"] += 1
            self._stats["replans"] += 1
            vm = [Veh(m.vid, "main", obs[m.vid].s, obs[m.vid].v, m.length, m.v0) for m in members if m.origin == "main"]
            vr = [Veh(m.vid, "ramp", obs[m.vid].s, obs[m.vid].v, m.length, m.v0) for m in members if m.origin == "ramp"]
            vp = self._scored_predecessor(pred, list(obs.values()), v0)
            pat = "".join("m" if m.origin == "main" else "r" for m in members)
            traj = predict_order(pat, vm, vr, vp, self._scfg, self._cache)
            order = tuple(m.vid for m in members)
            events.append(Decision(t, g.gid, "replan", "kept", (order,), (float(traj["fuel_ml"]),), order,
                                   float(traj["fuel_ml"]), 0.0, True, traj["t"],
                                   {vid: traj["s"][:, i] for i, vid in enumerate(order)},
                                   {vid: traj["v"][:, i] for i, vid in enumerate(order)},
                                   (float(traj["score_ml"]),), float(traj["score_ml"]), (True,)))
        g.members = members
        g.tracker = GroupTracker(g.gid, members, self._tcfg)

    def _scored_predecessor(self, pred: VehicleObs | None, members: list[VehicleObs], v0: Mapping[str, float]) -> Veh | None:
        """The predecessor as the merge-order search scores it: only within the tracker's lead range
        (receding.lead_in_range), as the tracker then drives the group; beyond it the group's front
        tracks v_desired in both (a far predecessor would have the plan close a gap of hundreds of m)."""
        if pred is None:
            return None
        front = max(members, key=lambda o: o.s)
        if not lead_in_range(pred.s - pred.length - front.s, v0[front.vid], self._tcfg):
            return None
        return Veh(pred.vid, pred.origin, pred.s, pred.v, pred.length)

    def _predecessor(self, members: set[str], front_s: float) -> VehicleObs | None:
        """Nearest non-member ahead in merge-arrival (ETA) order, in the merge stream.

        Positions on the ramp and on the mainline are not comparable before the merge, so
        "ahead" means an earlier kinematic ETA to the merge point (every vehicle, of either lane,
        accelerating at a_nominal up to v_desired, or cruising above it) than every member's; a vehicle behind a member of
        its own stream (e.g. a ramp vehicle left to the next group) is never the predecessor.
        """
        cfg = self.cfg
        eta = {}
        for vid, o in self._known.items():
            if o.origin == "main" and o.lane != 0:
                continue
            eta[vid] = eta_to_merge(o.s, o.v, cfg.v_desired, cfg.a_nominal)
        front = min(eta[v] for v in members if v in eta)
        # never a vehicle physically behind a member of its own stream (lanes keep their order)
        rear = {org: max((self._known[v].s for v in members if self._known[v].origin == org), default=math.inf)
                for org in ("main", "ramp")}
        best, best_eta = None, -math.inf
        for vid, e in eta.items():
            if vid in members or e >= front or self._known[vid].s < rear[self._known[vid].origin]:
                continue
            if e > best_eta:
                best, best_eta = self._known[vid], e
        return best

    # -- 4. inflow -------------------------------------------------------------------------
    def _inflow(self, t: float, commands: dict[str, Command], events: list[object]) -> None:
        lead = self._known.get(self._leader) if self._leader else None
        if lead is None or self._last_decision_t is None or self._last_n_ramp == 0:
            self._holding = None
            return
        z = self.cfg.zones
        t_target = self._last_decision_t + t_proper(self._last_n_ramp, self.q_suggested)
        tau = t_target - t
        if tau <= 0 or lead.s >= z.trigger_s:
            self._holding = None
            return
        ahead = [o for o in self._known.values() if o.origin == "ramp" and o.s > lead.s]
        pred = min(ahead, key=lambda o: o.s) if ahead else None
        leader_state = None if pred is None else (pred.s, pred.v, pred.length)
        eta = t + idm_eta(lead.s, lead.v, z.trigger_s, leader_state, self.cfg.idm)
        if eta >= t_target:
            self._holding = None
            return
        if self._holding != lead.vid and self.cfg.safe_admission and self._barrier_now(lead, self._streams()) < 0.0:
            return  # safe admission: the hold starts once the leader's gap is safe (it follows on its own)
        gap = None if pred is None else pred.s - pred.length - lead.s
        a_idm = idm_accel(lead.v, gap, lead.v - (pred.v if pred else 0.0), self.cfg.idm)
        a = hold_accel(lead.s, lead.v, z.trigger_s, tau, a_idm, self.cfg.acc_min, self.cfg.acc_max)
        if self._holding != lead.vid:
            events.append(InflowHold(t, lead.vid, eta, t_target))
            self._holding = lead.vid
        self._stats["hold_steps"] += 1
        commands[lead.vid] = Command(lead.vid, float(a), "hold", -1)

    # -- 5. motion control -----------------------------------------------------------------
    def _track(self, t: float, g: _Group, commands: dict[str, Command], events: list[object]) -> None:
        obs = [self._known[m.vid] for m in g.members]
        s = np.array([o.s for o in obs])
        v = np.array([o.v for o in obs])
        u, ev = g.tracker.step(t, s, v, _tracked_pred(self._predecessor({m.vid for m in g.members}, float(s.max()))))
        for e in ev:
            name = type(e).__name__
            key = {"Resolved": "resolves", "Unsatisfiable": "unsatisfiable", "ConstraintViolation": "violations_now"}[name]
            self._stats[key] += 1
        events.extend(ev)
        for m, a in zip(g.members, u):
            commands[m.vid] = Command(m.vid, float(a), "track", g.gid)


    # -- 6. same-lane safety filter (rsu/safety.py) -----------------------------------------
    def _safety(self, t: float, commands: dict[str, Command], events: list[object]) -> None:
        """u = clip(min(max(u, floor), u_safe)) for every command (rsu/safety.py).

        Leaders considered for follower f (the nearest ahead in each stream, lane 0 only):
        mainline f: mainline vehicles, and ramp vehicles at s >= x (they may be in the merge
        lane already, or soon); ramp f: ramp vehicles, and mainline vehicles once f itself is at
        s >= x; x = cross_enforce_s - cross_lookahead_s x v_f. Members of f's group ordered after f are not its
        leaders (the plan puts them behind f). Uncommanded leaders keep min(a, 0).
        u_safe comes from f's leaders, front to back, so that a commanded leader enters its
        follower's bound with its final acceleration; the floor from f's commanded
        followers (leader_accel_floor) only limits braking asked for by the tracker.
        """
        cfg = self.cfg
        known = self._known
        streams = self._streams()
        gamma = cfg.safety_rate * cfg.dt
        ahead: dict[str, list[str]] = {}
        floor_from_followers: dict[str, float] = {}
        for vid in commands:
            o = known[vid]
            ahead[vid] = self._leaders(o, streams, self._ordered_after(vid))
            g_star = cfg.gap_headway * self._ctrl_v0[vid] + cfg.safety_margin_m
            a_f_min = max(cfg.acc_min, -o.v / cfg.dt)
            for lid in ahead[vid]:
                if lid in commands:
                    lo_ = known[lid]
                    fl = leader_accel_floor(lo_.s - lo_.length - o.s, o.v, lo_.v, a_f_min, g_star, cfg.dt,
                                            cfg.safety_brake, gamma, cfg.safety_recovery)
                    floor_from_followers[lid] = max(floor_from_followers.get(lid, -math.inf), fl)
        final: dict[str, float] = {}
        active: set[str] = set()
        for vid in sorted(commands, key=lambda v: (-known[v].s, v)):
            o, c = known[vid], commands[vid]
            g_min = cfg.gap_headway * self._ctrl_v0[vid]
            g_star = g_min + cfg.safety_margin_m
            u_safe, who = math.inf, None
            for lid in ahead[vid]:
                lo_ = known[lid]
                a_l = final[lid] if lid in final else min(lo_.a, 0.0)
                gap = lo_.s - lo_.length - o.s
                args = (gap, o.v, lo_.v, a_l, g_star, cfg.dt, cfg.safety_brake, gamma, cfg.safety_recovery)
                b = min(accel_bound(*args), accel_bound_relative(*args))
                if b < u_safe:
                    u_safe, who = b, lid
            if o.origin == "ramp" and o.lane == -1 and 0.0 <= o.s < cfg.zones.merge_length:
                # known to be in the acceleration lane: its end is a standing obstacle (G* = margin).
                # A BSM's lane is the through lane (>= 0, the acceleration lane maps to 0), so on the
                # wire this never fires: there the world's lane-end hand-over stops the vehicle (README,
                # "What the plan does not know"). An observation source that knows the lane sets -1.
                args = (cfg.zones.merge_length - o.s, o.v, 0.0, 0.0, cfg.safety_margin_m, cfg.dt, cfg.safety_brake,
                        gamma, cfg.safety_recovery)
                b = min(accel_bound(*args), accel_bound_relative(*args))
                if b < u_safe:
                    u_safe, who = b, "(lane end)"
            lo = max(cfg.acc_min, -o.v / cfg.dt)
            u_nom = c.accel
            u = max(u_nom, min(floor_from_followers.get(vid, -math.inf), cfg.acc_max))
            if u_safe < u:
                u = max(lo, u_safe)
                if u_safe < lo:
                    self._stats["filter_saturated"] += 1
            if u != u_nom:
                active.add(vid)
                self._stats["filter_steps"] += 1
                if vid not in self._filtering:
                    self._stats["filter_episodes"] += 1
                    ref = who if who is not None else "(follower)"
                    if who in known:
                        gap = known[who].s - known[who].length - o.s
                    else:
                        gap = cfg.zones.merge_length - o.s if who == "(lane end)" else math.nan
                    events.append(SafetyFilterActive(t, vid, ref, float(gap), float(g_min), float(u_nom), float(u)))
                commands[vid] = replace(c, accel=float(u))
            final[vid] = u
        self._filtering = active

    def _ordered_after(self, vid: str) -> frozenset[str]:
        gid = self._member_of.get(vid)
        if gid is None:
            return frozenset()
        ids = [m.vid for m in self._groups[gid].members]
        return frozenset(ids[ids.index(vid) + 1:])


def _tracked_pred(p: VehicleObs | None) -> Pred | None:
    """The predecessor as the group's tracker sees it; a ramp vehicle past the merge point is in
    the mainline's lane."""
    if p is None:
        return None
    return Pred(p.vid, "main" if p.origin == "ramp" and p.s >= 0 else p.origin, p.s, p.v, p.length)


def _admitted(xs: list[VehicleObs], safe) -> list[VehicleObs]:
    """The leading run of xs (downstream first) whose members are all safe to take under control."""
    out = []
    for o in xs:
        if not safe(o):
            break
        out.append(o)
    return out


def _next_ahead(stream: list[tuple[float, str]], s: float, s_min: float, vid: str, skip: frozenset[str]) -> str | None:
    """Nearest vehicle of a sorted (s, vid) stream strictly ahead of s and at s >= s_min."""
    for s_j, v_j in stream[bisect.bisect_left(stream, (max(s, s_min), "")):]:
        if s_j > s and v_j != vid and v_j not in skip:
            return v_j
    return None


def _valid_obs(o: object) -> bool:
    if not isinstance(o, VehicleObs):
        return False
    if o.origin not in ("main", "ramp"):
        return False
    vals = (o.s, o.v, o.a, o.t, o.length)
    if not all(map(_finite_number, vals)):
        return False
    return o.v >= 0 and o.length >= 0 and isinstance(o.lane, int)


def _finite_number(x: object) -> bool:
    if x.__class__ is float:  # what decoded BSMs carry: one check, not three
        return math.isfinite(x)
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
