"""The paper's metrics, computed the same way for every strategy (one module, per step).

Per vehicle, over the intervals between consecutive steps it spends in the network (a
vehicle still in the network at the end counts up to the last step; one that left during a
step is credited the rest of its route, s_end - s_last, and that step's dt):

- distance (m) from the path coordinate s, time (s), fuel from eq. (8) (`rsu.fuel`,
  mL/s at the step's speed and acceleration), SUMO's own fuel (HBEFA/PHEMlight, mg/s).
- VMT (mi), VHT (h), mobility = VMT/VHT (mph), fuel (US gal), mpg: overall, for
  mainline-origin and for ramp-origin vehicles.
- Safety, over same-lane leader/follower pairs (SUMO's leader, bumper-to-bumper gap):
  * min_gap_m: smallest gap anywhere in the network;
  * gap_violations: the paper's Gap_min = 2 s x v_i0 (v_i0: the follower's speed when it
    entered its control zone), counted as episodes (a follower going from gap >= Gap_min
    to gap < Gap_min) while the follower is between its control zone start and the end of
    the merging area; gap_violation_s is the time spent so;
  * gap_violations_controlled: the same constraint where the paper imposes it, on vehicles
    under RSU control (the strategy says which, per step: following a command, or fallen back
    while a command is stale -- after an RSU kill, the dead plan's vehicles stay so, unreleased,
    until the new RSU commands or releases them), with v_i0 their speed when their
    control began (group formation, Section II-A); a vehicle whose control began with its gap
    already short is counted once in gap_inherited_controlled, not as a violation, until its
    gap recovers;
  * ttc_events: episodes of time-to-collision gap / (v - v_leader) below 1.5 s (SSAM);
  * short_headway_s: vehicle-seconds with time headway gap / v below 1 s (v > 1 m/s);
  * collisions: distinct vehicle pairs SUMO reported colliding; stops: a speed drop
    below 0.1 m/s (SUMO's halting speed) from above it.
- Ramp: queue (ramp vehicles upstream of the merge point slower than 5 mph), sampled every
  second; throughput = ramp vehicles that crossed s = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .demand import ORIGIN_MAIN, ORIGIN_NAMES, ORIGIN_RAMP, Demand
from .network import Network
from .scenario import Scenario

M_PER_MILE = 1609.344  # m
ML_PER_GAL = 3785.411784  # mL per US gallon
GASOLINE_DENSITY_G_L = 745.0  # g/L: EN 228 gasoline is 720-775 g/L at 15 C; mid value
MIN_SPEED_HEADWAY_MPS = 1.0  # m/s: time headway is not meaningful when crawling


def _fuel_rate_fn():
    """Eq. (8) fuel-rate function of the ramp level (rsu.fuel), f(v, a) in mL/s."""
    from rsu import fuel  # noqa: PLC0415

    return fuel.fuel_rate


VEHICLE_COLUMNS = ("vid", "origin", "scheduled_depart_s", "depart_s", "arrival_s", "completed", "distance_m", "time_s",
                   "mean_speed_mps", "fuel_eq8_ml", "fuel_sumo_mg", "stops", "min_gap_m", "v_i0_mps",
                   "merge_crossing_s", "final_s")  # vehicles.csv
TIMESERIES_COLUMNS = ("t", "ramp_queue_veh", "ramp_queue_m", "n_main", "n_ramp", "mean_speed_main_mps",
                      "mean_speed_ramp_mps", "ramp_crossed")  # timeseries.csv


@dataclass
class QueueSample:
    t: float
    queue_veh: int
    queue_m: float
    n_main: int
    n_ramp: int
    mean_speed_main: float
    mean_speed_ramp: float
    ramp_crossed: int


class Metrics:
    """Accumulates per-vehicle and per-step metrics from World frames (vectorised)."""

    def __init__(self, scenario: Scenario, network: Network, demand: Demand, dt: float):
        self.sc = scenario
        self.net = network
        self.demand = demand
        self.dt = dt
        self.fuel_rate = _fuel_rate_fn()
        n = len(demand)
        self.origin = demand.origin
        self.dist = np.zeros(n)
        self.time = np.zeros(n)
        self.fuel8_ml = np.zeros(n)
        self.fuel_sumo_mg = np.zeros(n)
        self.stops = np.zeros(n, np.int64)
        self.stopped = np.zeros(n, bool)
        self.depart_t = np.full(n, np.nan)
        self.arrive_t = np.full(n, np.nan)
        self.last_s = np.full(n, np.nan)
        self.last_rate8 = np.zeros(n)
        self.last_rate_sumo = np.zeros(n)
        self.v_i0 = np.full(n, np.nan)
        self.veh_min_gap = np.full(n, np.inf)
        self.in_gap_viol = np.zeros(n, bool)
        self.in_ttc = np.zeros(n, bool)
        self.ctrl = np.zeros(n, bool)  # controlled at the current step
        self.v_ctrl0 = np.full(n, np.nan)  # speed when RSU control began
        self.in_ctrl_viol = np.zeros(n, bool)
        self.gap_violations_controlled = 0
        self.gap_violation_controlled_s = 0.0
        self.gap_inherited_controlled = 0
        self.cross_t = np.full(n, np.nan)  # time the vehicle crossed s = 0
        self.s_end = network.s_end
        z = scenario.zones
        self.control_start = np.where(demand.origin == ORIGIN_RAMP, z.ramp_control[0], z.main_control[0])
        self.check_end = z.merging_area[1]
        sf = scenario.safety
        self.gap_k = sf.gap_min_headway_s
        self.gap_violations = 0
        self.gap_violation_s = 0.0
        self.ttc_events = 0
        self.min_ttc = math.inf
        self.short_headway_s = 0.0
        self.min_headway = math.inf
        self.min_gap = math.inf
        self.collision_pairs: set[tuple[str, str]] = set()
        self.collision_vehicle_steps = 0
        self.teleports = 0
        self.steps = 0
        self.t = 0.0
        self.samples: list[QueueSample] = []
        self._sample_every = max(1, round(1.0 / dt))

    def _controlled_gaps(self, frame, i: np.ndarray, ih: np.ndarray, g: np.ndarray, controlled) -> None:
        """Gap_min on controlled followers (see the module docstring)."""
        if not controlled and not self.ctrl.any():
            return  # nobody is or was just under RSU control (baselines): nothing to check
        now = np.zeros(len(self.demand), bool)
        if controlled:
            now[[self._idx(v) for v in controlled]] = True
        began = now & ~self.ctrl
        self.ctrl = now
        v = frame.speed
        first = began[i]
        self.v_ctrl0[i[first]] = v[first]
        self.v_ctrl0[~now] = np.nan  # a later control episode takes its own v_i0
        ctl = now[ih]
        viol = ctl & (g < self.gap_k * np.nan_to_num(self.v_ctrl0[ih]))
        fresh = viol & began[ih]
        self.gap_inherited_controlled += int(np.count_nonzero(fresh))
        self.gap_violations_controlled += int(np.count_nonzero(viol & ~self.in_ctrl_viol[ih] & ~began[ih]))
        self.gap_violation_controlled_s += float(np.count_nonzero(viol)) * self.dt
        self.in_ctrl_viol[:] = False
        self.in_ctrl_viol[ih] = viol

    # ---------------------------------------------------------------- per step
    def update(self, frame, events, controlled=None) -> None:
        """Account one step: `frame` is the World's frame after the step, `events` its StepEvents,
        `controlled` the ids under RSU control during the step (None: no controlled vehicles)."""
        dt = self.dt
        sf = self.sc.safety
        self.steps += 1
        self.t = frame.t
        # vehicles that left during this step: rest of the route and the step's fuel (its time was
        # counted when the vehicle first appeared: SUMO's depart is the start of its insertion step)
        if events.arrived:
            ai = np.fromiter((self._idx(v) for v in events.arrived), np.int64, len(events.arrived))
            seen = ~np.isnan(self.last_s[ai])
            ai = ai[seen]
            self.dist[ai] += np.maximum(self.s_end - self.last_s[ai], 0.0)
            self.fuel8_ml[ai] += self.last_rate8[ai] * dt
            self.fuel_sumo_mg[ai] += self.last_rate_sumo[ai] * dt
            self.arrive_t[ai] = frame.t
            cross = ai[np.isnan(self.cross_t[ai])]
            self.cross_t[cross] = frame.t
        self.teleports += len(events.teleports)
        for a, b in events.collision_pairs:
            self.collision_pairs.add((a, b) if a < b else (b, a))
        self.collision_vehicle_steps += len(events.collisions)
        if frame.n == 0:
            self._sample(frame)
            return
        i = frame.idx
        s, v, a = frame.s, frame.speed, frame.accel
        new = np.isnan(self.depart_t[i])
        self.depart_t[i[new]] = frame.t
        old = ~new
        io = i[old]
        self.dist[io] += np.maximum(s[old] - self.last_s[io], 0.0)
        self.time[i] += dt  # a step per frame present: a trip still on the road at the end is SUMO's duration too
        rate8 = np.asarray(self.fuel_rate(v, a), dtype=float)
        rate_sumo = frame.fuel_sumo_mg_s
        self.fuel8_ml[io] += rate8[old] * dt
        self.fuel_sumo_mg[io] += rate_sumo[old] * dt
        self.last_s[i] = s
        self.last_rate8[i] = rate8
        self.last_rate_sumo[i] = rate_sumo
        # stops
        stopped = v < sf.stop_speed_mps
        self.stops[i] += (stopped & ~self.stopped[i]).astype(np.int64)
        self.stopped[i] = stopped
        # merge crossing and control-zone entry speed v_i0
        crossed = (s >= 0.0) & np.isnan(self.cross_t[i])
        self.cross_t[i[crossed]] = frame.t
        entering = (s >= self.control_start[i]) & np.isnan(self.v_i0[i])
        self.v_i0[i[entering]] = v[entering]
        # gaps (same-lane leader, bumper to bumper)
        has = frame.leader_gap >= 0.0
        if has.any():
            g = frame.leader_gap[has]
            ih = i[has]
            self.min_gap = min(self.min_gap, float(g.min()))
            np.minimum.at(self.veh_min_gap, ih, g)
            vh = v[has]
            zone = (s[has] >= self.control_start[ih]) & (s[has] <= self.check_end) & ~np.isnan(self.v_i0[ih])
            viol = zone & (g < self.gap_k * np.nan_to_num(self.v_i0[ih]))
            self.gap_violations += int(np.count_nonzero(viol & ~self.in_gap_viol[ih]))
            self.gap_violation_s += float(np.count_nonzero(viol)) * dt
            closing = vh - frame.leader_speed[has]
            with np.errstate(divide="ignore", invalid="ignore"):
                ttc = np.where(closing > 0, g / closing, np.inf)
                hw = np.where(vh > MIN_SPEED_HEADWAY_MPS, g / vh, np.inf)
            low_ttc = ttc < sf.ttc_threshold_s
            self.ttc_events += int(np.count_nonzero(low_ttc & ~self.in_ttc[ih]))
            if ttc.size:
                self.min_ttc = min(self.min_ttc, float(ttc.min()))
                self.min_headway = min(self.min_headway, float(hw.min()))
            self.short_headway_s += float(np.count_nonzero(hw < sf.headway_threshold_s)) * dt
            self.in_gap_viol[i] = False
            self.in_ttc[i] = False
            self.in_gap_viol[ih] = viol
            self.in_ttc[ih] = low_ttc
            self._controlled_gaps(frame, i, ih, g, controlled)
        else:
            self.in_gap_viol[i] = False
            self.in_ttc[i] = False
        self._sample(frame)

    def _idx(self, vid: str) -> int:
        return self._index()[vid]

    def _index(self) -> dict[str, int]:
        d = self.__dict__.get("_ix")
        if d is None:
            d = self.demand.index()
            self.__dict__["_ix"] = d
        return d

    def _sample(self, frame) -> None:
        if self.steps % self._sample_every:
            return
        if frame.n:
            ramp = frame.origin == ORIGIN_RAMP
            q = ramp & (frame.s < 0.0) & (frame.speed < self.sc.safety.queue_speed_mps)
            nq = int(np.count_nonzero(q))
            qm = float(frame.s[q].max() - frame.s[q].min() + self.sc.vehicle.length_m) if nq else 0.0
            ms = float(frame.speed[~ramp].mean()) if (~ramp).any() else math.nan
            rs = float(frame.speed[ramp].mean()) if ramp.any() else math.nan
            n_ramp = int(np.count_nonzero(ramp))
        else:
            nq, qm, ms, rs, n_ramp = 0, 0.0, math.nan, math.nan, 0
        crossed = int(np.count_nonzero(~np.isnan(self.cross_t) & (self.origin == ORIGIN_RAMP)))
        self.samples.append(QueueSample(frame.t, nq, qm, frame.n - n_ramp, n_ramp, ms, rs, crossed))

    # ---------------------------------------------------------------- results
    def group(self, mask: np.ndarray) -> dict[str, float]:
        """VMT, VHT, mobility, eq.-8 fuel and mpg, SUMO fuel and mpg for the vehicles in mask."""
        m = mask & ~np.isnan(self.depart_t)
        vmt = float(self.dist[m].sum()) / M_PER_MILE
        vht = float(self.time[m].sum()) / 3600.0
        gal = float(self.fuel8_ml[m].sum()) / ML_PER_GAL
        gal_sumo = float(self.fuel_sumo_mg[m].sum()) / 1000.0 / GASOLINE_DENSITY_G_L * 1000.0 / ML_PER_GAL
        return {
            "vehicles": int(m.sum()),
            "completed": int((m & ~np.isnan(self.arrive_t)).sum()),
            "vmt_mi": vmt,
            "vht_h": vht,
            "mobility_mph": vmt / vht if vht > 0 else math.nan,
            "fuel_gal": gal,
            "fuel_mpg": vmt / gal if gal > 0 else math.nan,
            "sumo_fuel_gal": gal_sumo,
            "sumo_fuel_mpg": vmt / gal_sumo if gal_sumo > 0 else math.nan,
            "stops": int(self.stops[m].sum()),
        }

    def summary(self) -> dict:
        """Sections metrics / safety / ramp of summary.json."""
        all_ = np.ones(len(self.demand), bool)
        metrics = {
            "overall": self.group(all_),
            "mainline": self.group(self.origin == ORIGIN_MAIN),
            "ramp": self.group(self.origin == ORIGIN_RAMP),
        }
        safety = {
            "collisions": len(self.collision_pairs),
            "collision_vehicle_steps": self.collision_vehicle_steps,
            "gap_violations": self.gap_violations,
            "gap_violation_s": self.gap_violation_s,
            "gap_violations_controlled": self.gap_violations_controlled,
            "gap_violation_controlled_s": self.gap_violation_controlled_s,
            "gap_inherited_controlled": self.gap_inherited_controlled,
            "min_gap_m": self.min_gap if math.isfinite(self.min_gap) else None,
            "ttc_events": self.ttc_events,
            "min_ttc_s": self.min_ttc if math.isfinite(self.min_ttc) else None,
            "short_headway_s": self.short_headway_s,
            "min_time_headway_s": self.min_headway if math.isfinite(self.min_headway) else None,
            "stops": int(self.stops.sum()),
            "teleports": self.teleports,
            "definitions": {
                "gap_min": f"{self.gap_k:g} s x v_i0 (speed entering the control zone), follower in [control start, {self.check_end:g} m]",
                "gap_min_controlled": f"{self.gap_k:g} s x v_i0 (speed when RSU control began), followers under RSU control",
                "ttc_threshold_s": self.sc.safety.ttc_threshold_s,
                "short_headway_threshold_s": self.sc.safety.headway_threshold_s,
            },
        }
        ramp = self.origin == ORIGIN_RAMP
        crossed = int(np.count_nonzero(~np.isnan(self.cross_t) & ramp))
        q = np.array([smp.queue_veh for smp in self.samples]) if self.samples else np.zeros(1)
        qm = np.array([smp.queue_m for smp in self.samples]) if self.samples else np.zeros(1)
        ramp_sec = {
            "throughput_veh": crossed,
            "throughput_veh_h": crossed / self.t * 3600.0 if self.t > 0 else 0.0,
            "queue_max_veh": int(q.max()),
            "queue_mean_veh": float(q.mean()),
            "queue_max_m": float(qm.max()),
            "inflow_by_phase": self.inflow_by_phase(),
        }
        return {"metrics": metrics, "safety": safety, "ramp": ramp_sec}

    def inflow_by_phase(self) -> list[dict]:
        """Per demand phase (clipped to the simulated time): ramp demand, the regulated rate
        q_suggested (Scenario.q_suggested) and the achieved inflow = ramp vehicles crossing s = 0
        (veh/h); achieved_ratio = achieved / min(demand, q_suggested)."""
        crossed = self.cross_t[(self.origin == ORIGIN_RAMP) & ~np.isnan(self.cross_t)]
        rows, t0 = [], 0.0
        for ph in self.sc.phases:
            t1 = min(t0 + ph.duration_s, self.t)
            if t1 <= t0:
                break
            mid = 0.5 * (t0 + t1)
            n = int(np.count_nonzero((crossed >= t0) & (crossed < t1)))
            achieved = n / (t1 - t0) * 3600.0
            target = min(ph.ramp_pcu_h, self.sc.q_suggested(mid))
            rows.append({"t0": t0, "t1": t1, "ramp_demand_veh_h": ph.ramp_pcu_h,
                         "q_suggested_veh_h": self.sc.q_suggested(mid), "achieved_veh_h": achieved,
                         "achieved_ratio": achieved / target if target > 0 else None})
            t0 += ph.duration_s
        return rows

    def timeseries_rows(self) -> list[dict]:
        """One row per 1 s sample (timeseries.csv, columns TIMESERIES_COLUMNS)."""
        return [{"t": round(q.t, 3), "ramp_queue_veh": q.queue_veh, "ramp_queue_m": round(q.queue_m, 2),
                 "n_main": q.n_main, "n_ramp": q.n_ramp,
                 "mean_speed_main_mps": "" if math.isnan(q.mean_speed_main) else round(q.mean_speed_main, 3),
                 "mean_speed_ramp_mps": "" if math.isnan(q.mean_speed_ramp) else round(q.mean_speed_ramp, 3),
                 "ramp_crossed": q.ramp_crossed}
                for q in self.samples]

    def vehicle_rows(self) -> list[dict]:  # (columns: VEHICLE_COLUMNS)
        """One row per vehicle that entered the network (vehicles.csv)."""
        rows = []
        for k in np.flatnonzero(~np.isnan(self.depart_t)):
            d, tm = self.dist[k], self.time[k]
            rows.append({
                "vid": self.demand.ids[k],
                "origin": ORIGIN_NAMES[int(self.origin[k])],
                "scheduled_depart_s": round(float(self.demand.t[k]), 3),
                "depart_s": round(float(self.depart_t[k]), 3),
                "arrival_s": "" if np.isnan(self.arrive_t[k]) else round(float(self.arrive_t[k]), 3),
                "completed": int(not np.isnan(self.arrive_t[k])),
                "distance_m": round(float(d), 3),
                "time_s": round(float(tm), 3),
                "mean_speed_mps": round(float(d / tm), 4) if tm > 0 else "",
                "fuel_eq8_ml": round(float(self.fuel8_ml[k]), 3),
                "fuel_sumo_mg": round(float(self.fuel_sumo_mg[k]), 1),
                "stops": int(self.stops[k]),
                "min_gap_m": round(float(self.veh_min_gap[k]), 3) if np.isfinite(self.veh_min_gap[k]) else "",
                "v_i0_mps": round(float(self.v_i0[k]), 4) if not np.isnan(self.v_i0[k]) else "",
                "merge_crossing_s": "" if np.isnan(self.cross_t[k]) else round(float(self.cross_t[k]), 3),
                "final_s": round(float(self.last_s[k]), 3),
            })
        return rows
