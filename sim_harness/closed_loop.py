"""`optimal_control`: the paper's system as real processes over Zenoh.

The harness hosts the site's Zenoh router (so an RSU crash does not take the network down) and talks
on the router's own session. It starts the RSU process, spawns one agent per CAV when it enters the
network and stops it when it leaves. Every step it sends each agent its onboard sensing, and applies
the accelerations the agents report back to SUMO (commanded: exactly, within the vehicle's limits;
fallback/autonomous: with SUMO's safety checks on). A vehicle whose agent dies is handed back to
SUMO's own driver.

Lockstep step k (deterministic: nothing depends on when a message happens to arrive):
  1. Sense(k) to every agent            -> Ack(sense, bsm seq) from every agent
  2. Tick(decide, expect=BSM seqs)      -> the RSU's commands, then its Tick(act, expect=command seqs)
                                           straight to the agents (the harness sends Tick(act) with no
                                           commands only while the RSU is down or silent)
  3. on the step's first Tick(act)      -> Action(k) from every agent (should the RSU answer after the
                                           harness gave up, an agent may act on either tick of that
                                           step; such steps count as rsu_missed_steps)
  4. apply the actions, simulationStep.
Pooled lockstep carries steps 1 and 3 in one SenseBatch / AckBatch / ActionBatch per pool worker.
Realtime: Sense(k) to every agent, sleep to the step's wall deadline, apply the latest action of
each agent (agents and RSU run on their own timers), simulationStep. Pooled realtime carries the
Senses and Actions in one SenseBatch / ActionBatch per pool worker.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import zenoh

from messages import keys
from messages.clock import LockstepClock, WallClock
from messages.codec import RejectCounter
from messages.errors import RunFailure, UserError
from messages.impairment import DELAY_MAX, ImpairmentSpec, link_models
from messages.schema import AccelCommand, Ack, AckBatch, Action, ActionBatch, Sense, SenseBatch, Tick, check_cmd_validity
from messages.session import Router, configured_endpoints, unbindable, zenoh_config
from messages.transport import Publisher, PublisherPool, Subscriber

from rsu.params import GAP_REF_MARGIN
from rsu.process import recording_file as rsu_recording_file
from rsu.process import stats_file as rsu_stats_file
from rsu.zones import DENSITY_WINDOW_M
from vehicle_agent.node import TIME_EPS as CMD_TIME_EPS

from .interrupts import signals_held
from .network import E_MAIN_ACC, through_lane
from .spawner import PLACEMENTS, AgentSpawner
from .strategies import Q_SUGGESTED_FLOOR_VEH_H, RunContext, Strategy

GUARD_S = 1.0  # s, reaction margin of the on-board collision avoidance and the lane-end hand-over
MERGE_HEADWAY_S = 0.5  # s, least time headway the merge gate accepts, to its new leader and follower
PHASE_TIMEOUT_S = 10.0  # s (wall) for the RSU to answer a lockstep step
LOCKSTEP_SILENT_S = 5.0  # s (wall); lockstep: an agent this long without answering a phase is hung (under
#   Zenoh's 10 s lease, so a hung agent is found silent before its token lapses and reads as lost)
SPAWN_TIMEOUT_S = 30.0  # s (wall) for new agents to come alive (many start at once on 2 cores)
RSU_START_TIMEOUT_S = 30.0  # s (wall)
REALTIME_START_SLACK_S = 4.0  # s (wall); start to sim t = 0: the RSU's start with its gain-cache warm-up, spawning
AGENT_STATS_FILE = "agent_stats.jsonl"
POOL_WORKERS = 2  # -  pooled worker processes by default (one per core here)
MAX_POOL_WORKERS = 64  # -  pooled worker processes (several hosts' worth)
REALTIME_SILENT_S = 1.0  # s (wall); realtime: an agent that has not answered a Sense this old is hung
SENSE_WALL_KEEP = 10_000  # steps of Sense send times kept (realtime)
CMD_LOG_WAIT_S = 2.0  # s (wall); lockstep recording: at most this for the step's commands to be seen
IMPAIR_KEYS = ("latency_ms", "jitter_ms", "jitter_dist", "loss", "loss_rate", "burst_len")


def _impairment_options() -> dict:
    opts = {}
    for link in ("uplink", "downlink"):
        opts[f"{link}_latency_ms"] = (float, 0.0, f"{link} one-way latency (ms)")
        opts[f"{link}_jitter_ms"] = (float, 0.0, f"{link} jitter (ms)")
        opts[f"{link}_jitter_dist"] = (str, "normal", "normal|uniform|exponential")
        opts[f"{link}_loss"] = (str, "none", "none|bernoulli|gilbert_elliott")
        opts[f"{link}_loss_rate"] = (float, 0.0, f"{link} mean loss rate [0, 1)")
        opts[f"{link}_burst_len"] = (float, 1.0, f"{link} mean burst length (Gilbert-Elliott)")
    return opts


def impairment_from_options(o: dict) -> ImpairmentSpec:
    d = {}
    for link in ("uplink", "downlink"):
        d[link] = {
            "latency_s": o[f"{link}_latency_ms"] / 1000.0,
            "jitter_s": o[f"{link}_jitter_ms"] / 1000.0,
            "jitter_dist": o[f"{link}_jitter_dist"],
            "loss": o[f"{link}_loss"],
            "loss_rate": o[f"{link}_loss_rate"],
            "burst_len": o[f"{link}_burst_len"],
        }
    return ImpairmentSpec.from_dict(d, prefix="--opt")


def check_control_step(o: dict, step_s: float) -> None:
    """In lockstep a command delayed on the downlink is taken in at a later step, so it is at least a step
    old when applied: a timeout below the step would make every such command stale, and control all
    fallback. (In realtime an agent acts again as soon as a command is due, at its downlink age.)"""
    delayed = o.get("downlink_latency_ms", 0.0) > 0 or o.get("downlink_jitter_ms", 0.0) > 0
    if delayed and o.get("clock", "lockstep") == "lockstep" and o["cmd_timeout_s"] < step_s:
        raise UserError("--opt cmd_timeout_s", f">= the step ({step_s:g} s) with a delayed downlink in lockstep (a "
                        "delayed command is a step old when the agent takes it in: none would be fresh)", o["cmd_timeout_s"])


def check_control_options(o: dict) -> None:
    """The option checks of optimal_control and its in-process twin (whichever keys the strategy has),
    in the user's --opt names and units; run before anything of the run is touched."""
    choices = {"clock": ("lockstep", "realtime"), "placement": PLACEMENTS, "policy": ("optimal", "fcfs")}
    for key, allowed in choices.items():
        if key in o and o[key] not in allowed:
            raise UserError(f"--opt {key}", f"one of {', '.join(allowed)}", o[key])
    if "speed" in o and not (math.isfinite(o["speed"]) and o["speed"] > 0):
        raise UserError("--opt speed", "a finite number > 0", o["speed"])
    if "cmd_timeout_s" in o:  # (the RSU's command validity)
        check_cmd_validity("--opt cmd_timeout_s", o["cmd_timeout_s"])
    if "order_checks" in o and not o["order_checks"] >= 0:
        raise UserError("--opt order_checks", "an integer >= 0 (0: the order by fuel alone)", o["order_checks"])
    if "workers" in o and not 1 <= o["workers"] <= MAX_POOL_WORKERS:
        raise UserError("--opt workers", f"an integer in [1, {MAX_POOL_WORKERS}]", o["workers"])
    if o.get("speed", 1.0) != 1.0 and o.get("clock") != "realtime":  # (it would be taken and do nothing)
        raise UserError("--opt speed", "clock=realtime as well (a lockstep run goes as fast as it can)", o["speed"])
    if o.get("workers", POOL_WORKERS) != POOL_WORKERS and o.get("placement") != "pooled":
        raise UserError("--opt workers", "placement=pooled as well (pool worker processes)", o["workers"])
    if o.get("pool_cmd") and o.get("placement") != "pooled":
        raise UserError("--opt pool_cmd", "placement=pooled (a pool command starts pool workers)", o.get("placement"))
    if o.get("pool_cmd"):  # (a program that is not there would fail only once the run had begun)
        try:
            argv = shlex.split(o["pool_cmd"])
        except ValueError as exc:
            raise UserError("--opt pool_cmd", "a shell-quoted command line", f"{o['pool_cmd']} ({exc})") from None
        if not argv or shutil.which(argv[0]) is None:
            raise UserError("--opt pool_cmd", "a command whose program exists here (on PATH, or a path to an "
                            "executable)", argv[0] if argv else o["pool_cmd"])
    for key in ("kill_agent_at", "freeze_agent_at", "kill_rsu_at", "restart_rsu_after"):  # -1: off (the default)
        if key in o and not (o[key] == -1.0 or (math.isfinite(o[key]) and o[key] >= 0)):
            raise UserError(f"--opt {key}", "a sim time >= 0 s, or -1 for off", o[key])
    if o.get("restart_rsu_after", -1.0) >= 0 and o.get("kill_rsu_at", -1.0) < 0:
        raise UserError("--opt restart_rsu_after", "kill_rsu_at >= 0 as well (it restarts a killed RSU)",
                        f"kill_rsu_at={o.get('kill_rsu_at')}")
    for key in ("kill_agent_at", "freeze_agent_at"):
        if o.get(key, -1.0) >= 0 and o.get("placement") != "process":
            raise UserError(f"--opt {key}", "placement=process (a pooled agent has no process of its own)",
                            f"placement={o.get('placement')}")
    if o.get("router_listen") or o.get("zenoh_config"):  # built, not opened: the endpoint and the file are checked
        key = "router_listen" if o.get("router_listen") else "zenoh_config"
        try:
            cfg = zenoh_config("router", listen=[o["router_listen"]] if o.get("router_listen") else None,
                               config_file=o.get("zenoh_config") or None)
        except UserError as exc:
            key = "zenoh_config" if exc.field.startswith("zenoh_config") else "router_listen"
            raise UserError(f"--opt {key}", exc.expected, exc.got) from None
        for n, ep in enumerate(configured_endpoints(cfg, "listen")):  # a probe bind: could the router listen there?
            # port 0 binds (the OS picks one), but the RSU and the agents are told the first endpoint as written
            why = "port 0: the RSU and the agents must be given the port" \
                if n == 0 and re.search(r":0+(?:[?#].*)?$", ep) else unbindable(ep)
            if why is not None:
                raise UserError(f"--opt {key}", "an endpoint the site router can listen on here, like "
                                "tcp/127.0.0.1:PORT", f"{ep} ({why})")
    if "uplink_latency_ms" not in o:
        return
    for key in (f"{ln}_{q}_ms" for ln in ("uplink", "downlink") for q in ("latency", "jitter")):
        if not 0.0 <= o[key] <= DELAY_MAX * 1000.0:  # in ms here; messages.impairment checks in s
            raise UserError(f"--opt {key}", f"a number in [0, {DELAY_MAX * 1000.0:g}] ms", o[key])
    for ln in ("uplink", "downlink"):  # (here, in ms: messages.impairment would say it in s)
        if o[f"{ln}_jitter_dist"] == "uniform" and o[f"{ln}_jitter_ms"] > o[f"{ln}_latency_ms"]:
            raise UserError(f"--opt {ln}_jitter_ms", f"<= {ln}_latency_ms ({o[f'{ln}_latency_ms']:g}) for uniform "
                            "jitter (delay = latency +- jitter)", o[f"{ln}_jitter_ms"])
    try:
        impairment_from_options(o)
    except UserError as exc:  # "--opt.uplink.loss_rate" (messages.impairment) -> "--opt uplink_loss_rate"
        m = re.fullmatch(r"--opt\.(uplink|downlink)\.(\w+)", exc.field)
        if m is None:
            raise
        raise UserError(f"--opt {m.group(1)}_{m.group(2)}", exc.expected, exc.got) from None


# merge_rsu_stats: state and distributions (whole, with their own n) are the newest RSU's; the
# start-up warm-up is the first's (a restart skips it); these are the largest of any
_RSU_LATEST = {"groups_live", "controlled", "leader", "q_suggested", "cache_entries", "cache_mb", "aoi_p50_ms",
               "aoi_p99_ms", "compute_ms", "search_ms_mean", "pending"}
_RSU_FIRST = {"warm_up_s", "warm_up_sizes"}
_RSU_MAX = {"search_ms_max", "lost_notice_ms_max"}


def merge_rsu_stats(parts: list[dict]) -> dict:
    """The figures of the RSU processes of one run (the first, then each restart), as one: counts
    add up; maxima take the largest; state and distributions are the newest process's."""
    def merge(a, b, key: str | None):
        if key in _RSU_LATEST:
            return b
        if key in _RSU_FIRST:
            return a
        if isinstance(a, dict) and isinstance(b, dict):
            return {k: merge(a[k], b[k], k) if k in a and k in b else b.get(k, a.get(k)) for k in {**a, **b}}
        if a is None or b is None:
            return b if b is not None else a
        if key in _RSU_MAX:
            return max(a, b)
        if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
            return a + b
        return b

    parts = [p for p in parts if p]
    if not parts:
        return {}
    out = parts[0]
    for p in parts[1:]:
        out = merge(out, p, None)
    ctrl = out.get("controller", {})
    if len(parts) > 1 and ctrl.get("decisions"):
        ctrl["search_ms_mean"] = ctrl.get("search_ms_sum", 0.0) / ctrl["decisions"]
    return out


def vehicle_limits(run: RunContext) -> dict:
    """The scenario's vehicle as both levels use it: desired speed (capped at the mainline's limit) and
    acceleration limits. The RSU plans with them and the agents clip to them, so a plan's braking is
    braking the car can do."""
    veh = run.scenario.vehicle
    return {"desired_speed": min(veh.desired_speed_mps, run.scenario.network.main_speed_mps),
            "acc_min": -veh.decel_mps2, "acc_max": veh.accel_mps2}


def rsu_config(run: RunContext) -> dict:
    """The RSU's configuration for a run: the scenario's zones (Fig. 1) in the ramp level's terms, its
    vehicle (desired speed, acceleration limits) and Gap_min headway, and the corridor level's inputs
    per phase -- mainline flow per lane and the suggested ramp inflow (veh/s), the same rate
    ramp_metering uses, for a fair comparison."""
    z = run.scenario.zones
    sched, t0 = [], 0.0
    for ph in run.scenario.phases:
        mid = t0 + 0.5 * ph.duration_s
        sched.append({"t0": t0, "t1": t0 + ph.duration_s, "q_main_per_lane": run.q_main_ln(mid) / 3600.0,
                      "q_suggested": max(run.q_suggested(mid), Q_SUGGESTED_FLOOR_VEH_H) / 3600.0})
        t0 += ph.duration_s
    veh = vehicle_limits(run)
    v_des = veh["desired_speed"]
    control = {
        "dt": run.step_s,
        # the scenario's vehicle and Gap_min, as the world and the metrics see them
        "v_desired": v_des, "gap_ref_speed": v_des, "idm": {"v0": v_des},
        "acc_max": veh["acc_max"], "acc_min": veh["acc_min"], "safety_brake": -veh["acc_min"],
        "gap_headway": run.scenario.safety.gap_min_headway_s,
        "policy": run.options["policy"],
        "order_checks": run.options.get("order_checks", OptimalControlStrategy.OPTIONS["order_checks"][1]),
        "zones": {
            "trigger_s": z.ramp_buffer[1],
            "ramp_buffer_len": z.ramp_buffer[1] - z.ramp_buffer[0],
            "merge_length": z.merging_area[1] - z.merging_area[0],
            "main_buffer_max_m": z.main_buffer_max_m,
            "density_window_m": min(DENSITY_WINDOW_M, run.scenario.network.upstream_m),
        },
    }
    # a command is valid as long as the agents may use it: the RSU stamps valid_until = issued_at + this
    return {"control": control, "demand": sched,
            "cmd_validity_s": run.options.get("cmd_timeout_s", OptimalControlStrategy.OPTIONS["cmd_timeout_s"][1])}


class _Inbox:
    """Replies of the current phase, filled by Zenoh callbacks, awaited by the harness."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.acks: dict[str, Ack] = {}
        self.actions: dict[str, Action] = {}
        self.rsu_answered = False  # the RSU's Tick(act) of step `deciding` has arrived
        self.deciding = -1  # the step whose Tick(act) from the RSU is awaited
        self.alive: set[str] = set()
        self.lost: dict[str, float] = {}  # vid -> wall time the DELETE was seen
        self.rsu_alive = False

    def wait(self, pred, timeout: float) -> bool:
        with self.cv:
            return self.cv.wait_for(pred, timeout)


class AgentDriven:
    """What every strategy whose vehicles are driven by agents shares: actuation and its log."""

    def _init_driving(self, world) -> None:
        # a vehicle's first row (SUMO inserted it; its agent starts after) is SUMO's, as in the recording
        world.declare_columns(mode=("str", "sumo"), cmd_accel="float", cmd_age_s=("float", -1.0))
        z = world.scenario.zones
        # lane discipline in the RSU's area: mainline buffer start to merging-area end, or further
        # downstream while a vehicle there is under control (see _apply)
        self.discipline_span = (z.main_control[0] - z.main_buffer_max_m, z.merging_area[1])
        self.controlled_now: set[str] = set()  # following a fresh RSU command this step
        # under RSU control: commanded, or fallen back for want of a fresh command (the agent's own
        # definition, vehicle_agent.core) -- the metrics' Gap_min set; a lost command must not end
        # the control episode and restart v_i0
        self.under_control: set[str] = set()
        self.v_ctrl0: dict[str, float] = {}  # speed when RSU control began (Gap_min = k x v_i0)
        # merge gate: Gap_min = k x v_i0 with the planner's reference margin, so the gap one step later still holds
        self.gap_k = world.scenario.safety.gap_min_headway_s * (1.0 + GAP_REF_MARGIN)  # s
        self.acc_end = world.network.s_accel_end  # m, s of the acceleration lane's end
        self.gated_vids: set[str] = set()  # vehicles the merge gate moved (summary: merges_gated)
        self.guard_steps = 0  # commanded steps capped by SUMO's safe speed (see _apply)
        self.orphans: set[str] = set()  # agent died: SUMO drives
        self.last_action: dict[str, Action] = {}
        self.mode_steps: dict[str, int] = defaultdict(int)
        self.cmd_ages: list[float] = []

    def _apply(self, world, acts: dict[str, Action]) -> None:
        self.controlled_now = {v for v, a in acts.items() if a.mode == "commanded"}
        self.under_control = {v for v, a in acts.items() if a.mode in ("commanded", "fallback")}
        states = world.states()
        self.v_ctrl0 = {v: self.v_ctrl0.get(v, states[v].speed) for v in self.under_control}
        lo, hi = self.discipline_span  # ... reaching as far downstream as a vehicle under control
        hi = max([hi] + [states[v].s for v in self.under_control])
        b = world.decel_max
        for vid in sorted(acts):
            a = acts[vid]
            commanded = a.mode == "commanded"
            controlled = vid in self.under_control  # (a fallback step keeps the plan's lane)
            st = states[vid]
            in_acc_lane = st.edge == E_MAIN_ACC and st.lane == 0
            # The plan knows neither the lane end nor an uncontrolled vehicle in its way: closer to
            # the end than the guard gap to a standing obstacle, an unmerged vehicle is left to SUMO's
            # safe speed and lane changer, which stop it in time; so is one closing in on an
            # uncontrolled leader faster than its own braking can absorb (collision avoidance).
            near_end = in_acc_lane and self.acc_end - st.s <= _guard_gap(st.speed, 0.0, b)
            if commanded and in_acc_lane and not near_end:
                self._merge_gate(world, vid, st, states)
            else:
                world.end_merge(vid)
            guard = (commanded and st.leader_id is not None and st.leader_id not in self.controlled_now
                     and 0.0 <= st.leader_gap < _guard_gap(st.speed, st.leader_speed, b))
            self.guard_steps += guard
            exact = commanded and not (near_end or guard)
            world.set_accel(vid, a.accel, exact=exact)
            if st.origin == "main":
                # Controlled mainline vehicles keep their lane (II-A). So do mainline vehicles in the
                # other through lanes, inside the RSU's area: a cut-in into the merge lane lands,
                # unplanned, in front of a vehicle tracking its plan (SUMO's lane changer accepts a
                # few metres ahead of a slower follower), below that follower's Gap_min.
                world.hold_lane(vid, controlled or (through_lane(st.edge, st.lane) > 0 and lo <= st.s <= hi))
            else:  # a controlled ramp vehicle changes lanes once, to merge (gate or SUMO), then keeps its lane
                world.hold_lane(vid, controlled and not in_acc_lane)
            world.annotate(vid, mode=a.mode, cmd_accel=a.accel if a.mode == "commanded" else float("nan"),
                           cmd_age_s=a.cmd_age_s)
            if self.last_action.get(vid) is not a:
                self.mode_steps[a.mode] += 1
                if a.cmd_age_s >= 0 and a.mode == "commanded":
                    self.cmd_ages.append(a.cmd_age_s)
            self.last_action[vid] = a
        for vid in sorted(self.orphans):
            world.annotate(vid, mode="sumo", cmd_accel=float("nan"), cmd_age_s=-1.0)

    def driving_counts(self) -> dict[str, int]:
        """The summary's control counters of actuation: merges, guarded and per-mode steps."""
        return {"merges_gated": len(self.gated_vids), "guard_steps": self.guard_steps,
                **{f"{m}_steps": self.mode_steps.get(m, 0) for m in ("fallback", "commanded", "autonomous")}}

    def _merge_gate(self, world, vid: str, st, states: dict) -> None:
        """A commanded ramp vehicle in the acceleration lane merges as soon as the gaps in the target
        lane keep (1 + margin) x Gap_min = k x v_i0 on both sides (II-A: the plan spaced the group
        so; v_i0 of an uncontrolled follower: its speed now), and at least MERGE_HEADWAY_S of time
        headway (Gap_min of a car that began its control crawling is a few metres). SUMO's own lane
        changer, still on, waits for its driver's secure gap (tau = 1.75 s x v), which a plan
        spaced on v_i0 does not open at freeway speed."""
        lead, follow = world.left_neighbours(vid)
        if follow is None:  # SUMO looks on this edge only: near s = 0 the follower is still upstream
            behind = [v for v, o in states.items() if o.origin == "main" and through_lane(o.edge, o.lane) == 0 and o.s < st.s]
            follow = max(behind, key=lambda v: states[v].s, default=None)
        if lead is not None:
            ld = states[lead]
            if ld.s - ld.length - st.s < max(self.gap_k * self.v_ctrl0[vid], MERGE_HEADWAY_S * st.speed):
                return
        if follow is not None:
            f = states[follow]
            if st.s - st.length - f.s < max(self.gap_k * self.v_ctrl0.get(follow, f.speed), MERGE_HEADWAY_S * f.speed):
                return
        world.merge_left(vid)
        self.gated_vids.add(vid)


def _guard_gap(v_follow: float, v_lead: float, b: float) -> float:
    """Gap (m) a follower at v_follow needs behind a leader at v_lead: GUARD_S of travel, plus the
    distance it closes while braking at b down to the leader's speed."""
    return v_follow * GUARD_S + max(0.0, v_follow - v_lead) ** 2 / (2.0 * b)


class OptimalControlStrategy(AgentDriven, Strategy):
    """The hierarchical eco-ramp merging system: RSU process + one agent per CAV over Zenoh."""

    name = "optimal_control"
    OPTIONS = {
        "clock": (str, "lockstep", "lockstep|realtime"),
        "placement": (str, "process", "process|pooled"),
        "workers": (int, POOL_WORKERS, "pooled worker processes"),
        "speed": (float, 1.0, "realtime speed factor (sim s per wall s)"),
        "policy": (str, "optimal", "merge-order policy: optimal|fcfs"),
        "order_checks": (int, 0, "take the cheapest of this many merge orders whose plan keeps Gap_min (eq. 3); "
                         "0: the cheapest by fuel alone (the paper)"),
        "cmd_timeout_s": (float, 0.3, "s without a fresh command before an agent falls back"),
        "fallback": (bool, True, "fall back to car-following on stale commands (false: keep the stale one)"),
        "zenoh_config": (str, "", "Zenoh JSON5 config file for the site router"),
        "router_listen": (str, "", "site router endpoint (default tcp/127.0.0.1:<free port>); another host's agents need a reachable one"),
        "pool_cmd": (str, "", "command that starts a pool worker (pooled), e.g. 'ssh hostB ~/ecoramp/.venv/bin/ecoramp agent'"),
        "kill_agent_at": (float, -1.0, "robustness: SIGKILL one controlled agent at this sim time (s)"),
        "freeze_agent_at": (float, -1.0, "robustness: SIGSTOP one controlled agent at this sim time (s): a hung agent"),
        "kill_rsu_at": (float, -1.0, "robustness: SIGKILL the RSU at this sim time (s)"),
        "restart_rsu_after": (float, -1.0, "robustness: restart a killed RSU after this many sim s"),
        **_impairment_options(),
    }

    # --- set-up -------------------------------------------------------------------------------
    @classmethod
    def check_options(cls, o: dict) -> None:
        check_control_options(o)

    @classmethod
    def check_run(cls, o: dict, scenario, step_s: float) -> None:
        check_control_step(o, step_s)

    def start(self, world, run: RunContext) -> None:
        super().start(world, run)
        o = run.options
        self.check_options(o)  # (resolve_options has; a RunContext built by hand may not have been)
        self.spec = impairment_from_options(o)
        self.lockstep = o["clock"] == "lockstep"
        self.site = keys.DEFAULT_SITE
        self.out = Path(run.out_dir)
        self.epoch = time.time() + REALTIME_START_SLACK_S  # realtime: sim t = 0 (lockstep clocks ignore it)
        self.clock = LockstepClock() if self.lockstep else WallClock(self.epoch, o["speed"])
        self.inbox = _Inbox()
        self._act_expect: dict[str, int] = {}  # the commands of the last decision (the RSU's Tick(act))
        self.recorder = getattr(run, "recorder", None)

        zcfg = o["zenoh_config"] or None
        self.router = Router(listen=[o["router_listen"]] if o["router_listen"] else None, config_file=zcfg).open()
        self.endpoint = self.router.endpoint
        if sys.stderr.isatty():  # for `ecoramp bus tap` and other hosts' agents while the run is live
            rt = "" if self.lockstep else f"; realtime epoch {self.epoch:.6f}, speed {o['speed']:g}"
            print(f"ecoramp: site router {self.endpoint} (site {self.site}{rt})", file=sys.stderr)
        # the harness's own traffic goes on the router's session: no loopback hop to its own router
        # (measured: each lockstep hop to or from the harness ~0.3 ms shorter in pooled placement)
        self.session = self.router.session
        s = self.session
        self.rejects = RejectCounter()
        self._subs = [
            Subscriber(s, keys.all_ack(self.site), self._on_ack, rejects=self.rejects),
            Subscriber(s, keys.all_action(self.site), self._on_action, expect=Action, rejects=self.rejects),
            Subscriber(s, keys.tick(self.site, "act"), self._on_act_tick, expect=Tick, rejects=self.rejects),
        ]
        self._alive = s.liveliness().declare_subscriber(keys.all_alive(self.site), self._on_alive, history=True)
        self._subs.append(Subscriber(s, keys.all_actions(self.site), self._on_actions, expect=ActionBatch,
                                     rejects=self.rejects))
        self._pub_tick = {ph: Publisher(s, keys.tick(self.site, ph)) for ph in ("decide", "act")}
        # lockstep: one Sense per agent, all at once; let Zenoh batch the burst (realtime keeps express)
        self._pub_sense = PublisherPool(s, lambda vid: keys.sense(self.site, vid), express=not self.lockstep)
        self._pub_senses = PublisherPool(s, lambda worker: keys.senses(self.site, worker))
        # pooled: sensing, acks (lockstep) and actions go one batch per pool worker (see PoolDriver)
        self.batched = o["placement"] == "pooled"
        self._token = s.liveliness().declare_token(keys.alive_harness(self.site))

        common = {"site": self.site, "seed": run.seed, "clock": o["clock"], "epoch": self.epoch,
                  "speed": o["speed"], "impairment": self.spec.to_dict()}
        self.rsu_conf = {**common, **rsu_config(run)}
        if run.record:  # the RSU writes its part of the recording under the same id
            self.rsu_conf["record"] = {"path": str(self.out / rsu_recording_file(0)), "run_id": run.run_id}
            self._cmd_log: list[AccelCommand] = []
            self._cmd_due: list[tuple[int, float, AccelCommand]] = []  # (intake step, delivered_t, cmd)
            self._step_s = run.step_s
            self._cmd_seen: dict[str, int] = {}  # vid -> newest command seq seen on the bus
            self._down_model = None if self.spec.downlink.ideal else link_models(self.spec, run.seed)[1]
            self._subs.append(Subscriber(s, keys.all_cmd(self.site), self._on_cmd_seen, expect=AccelCommand))
        self.agent_conf = {**common, "connect": [self.endpoint], "cmd_timeout_s": o["cmd_timeout_s"],
                           "fallback": o["fallback"], "vehicle": vehicle_limits(run),
                           "stats_file": str(self.out / AGENT_STATS_FILE)}
        (self.out / AGENT_STATS_FILE).unlink(missing_ok=True)
        self.rsu: subprocess.Popen | None = None
        self._start_rsu()
        self.spawner = AgentSpawner(o["placement"], self.agent_conf, self.out, workers=o["workers"],
                                    pool_cmd=shlex.split(o["pool_cmd"]) if o["pool_cmd"] else None)

        self._init_driving(world)
        self._known: set[str] = set()  # every vehicle ever given an agent
        self.driven: set[str] = set()  # vehicles whose agent drives them
        self.bsm_seq: dict[str, int] = {}
        self.bsm_sent = 0
        self.counters = defaultdict(int)
        self.kills: list[dict] = []
        self._sense_wall: dict[int, float] = {}  # realtime: step -> monotonic time its Senses went out
        self._rsu_killed_at: float | None = None
        # lockstep: wall s in each phase (sense: building the Senses -> all Acks in; decide: Tick(decide)
        # -> the RSU's Tick(act) seen; act: -> all Actions in); the rest (applying the actions, SUMO,
        # metrics, recording) is the harness's own
        self.phase_wall: dict[str, float] = defaultdict(float)
        self.spawner.start()  # last: close() stops what a Ctrl-C in it leaves
        self._started = True

    def _start_rsu(self, warm_up_budget_s: float | None = None, restart: int = 0) -> None:
        """Start the RSU and wait for its token; `warm_up_budget_s`: its realtime gain-cache budget
        (None: the RSU's default); `restart`: 0 for the first RSU, n for its n-th restart."""
        self.inbox.rsu_alive = False
        conf = self.rsu_conf if warm_up_budget_s is None else {**self.rsu_conf, "warm_up_budget_s": warm_up_budget_s}
        conf = {**conf, "boot": restart}  # the site's boot counter: its command seqs continue above the last's
        if "record" in conf:  # beside its predecessor's file, which the viewer opens with it
            conf["record"] = {**conf["record"], "path": str(self.out / rsu_recording_file(restart))}
        cmd = [sys.executable, "-m", "rsu.process", "--connect", self.endpoint, "--site", self.site,
               "--config-json", json.dumps(conf), "--out", str(self.out), "--lifeline"]
        self._rsu_log = open(self.out / "rsu.log", "ab")
        with signals_held():  # a Ctrl-C in Popen would leave an RSU we never knew of
            self.rsu = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=self._rsu_log, stderr=self._rsu_log,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if not self.inbox.wait(lambda: self.inbox.rsu_alive or self.rsu.poll() is not None, RSU_START_TIMEOUT_S) \
                or not self.inbox.rsu_alive:
            raise RunFailure(f"the RSU process did not start; see {self.out / 'rsu.log'}")

    # --- Zenoh callbacks ----------------------------------------------------------------------
    def _on_ack(self, key: str, msg) -> None:
        if not isinstance(msg, (Ack, AckBatch)):
            self.rejects.add("unexpected_type")
            return
        with self.inbox.cv:
            if isinstance(msg, AckBatch):
                for a in msg.acks:
                    if self._hosted_by(a.sender, msg.worker):
                        self.inbox.acks[a.sender] = a
            else:
                self.inbox.acks[msg.sender] = msg
            self.inbox.cv.notify_all()

    def _on_act_tick(self, _key: str, tick: Tick) -> None:
        with self.inbox.cv:  # the RSU's answer to this step's decide, sent to the agents
            if tick.step == self.inbox.deciding:  # a late one, of an earlier step, must not count now
                self.inbox.rsu_answered = True
                self._act_expect = tick.expect  # the commands the RSU sent this step
                self.inbox.cv.notify_all()

    def _on_action(self, _key: str, act: Action) -> None:
        with self.inbox.cv:
            self.inbox.actions[act.vid] = act
            self.inbox.cv.notify_all()

    def _on_actions(self, _key: str, batch: ActionBatch) -> None:
        with self.inbox.cv:
            for act in batch.actions:
                if self._hosted_by(act.vid, batch.worker):
                    self.inbox.actions[act.vid] = act
            self.inbox.cv.notify_all()

    def _hosted_by(self, vid: str, worker: str) -> bool:
        """A batch speaks only for the worker's own agents (as a key speaks for its own vehicle); the
        late answer of an agent stopped since (its vehicle left, or it was declared hung) is dropped."""
        host = self.spawner.worker_of(vid)
        if host == worker:
            return True
        if host is None and vid in self._known:
            return False
        self.rejects.add("wrong_worker")
        return False

    def _on_cmd_seen(self, _key: str, cmd: AccelCommand) -> None:
        with self.inbox.cv:
            self._cmd_log.append(cmd)
            self._cmd_seen[cmd.vid] = max(cmd.seq, self._cmd_seen.get(cmd.vid, -1))
            self.inbox.cv.notify_all()

    def drain_v2x(self, step: int) -> list[tuple]:
        """The commands whose downlink fate is known by this step (recording only), from the same
        seeded link model: (kind, vid, seq, sent_t, delivered_t or None if lost). A delivered one is
        logged once its agent has taken it in (at that step's frame, or the next one's for a command
        taken in at the step it was issued), delivered_t = that step's time in lockstep (as BSMs at
        the RSU: the latency is the command's age when applied), the drawn arrival in realtime; a lost
        one at once.

        Lockstep: first wait until every command of the last decision (its Tick(act) lists them) is in,
        so each step records the same commands run after run (the batched commands may still be in
        Zenoh when the express Tick(act) has already arrived)."""
        if self.lockstep:
            self.inbox.wait(lambda: all(self._cmd_seen.get(v, -1) >= q for v, q in self._act_expect.items()),
                            CMD_LOG_WAIT_S)
        with self.inbox.cv:
            log, self._cmd_log = self._cmd_log, []
        out = []
        dt = self._step_s
        for c in sorted(log, key=lambda c: (c.issued_at, c.vid, c.seq)):
            delay = 0.0 if self._down_model is None else self._down_model.fate(c.vid, c.seq)
            if delay is None:
                out.append(("cmd", c.vid, c.seq, c.issued_at, None))
                continue
            due = c.issued_at + delay
            k = math.ceil((due - CMD_TIME_EPS) / dt)  # the agent's intake: the first step at or after due
            self._cmd_due.append((k, k * dt if self.lockstep else due, c))
        now = [e for e in self._cmd_due if e[0] <= step]
        self._cmd_due = [e for e in self._cmd_due if e[0] > step]
        for _k, t_in, c in sorted(now, key=lambda e: (e[0], e[2].issued_at, e[2].vid, e[2].seq)):
            out.append(("cmd", c.vid, c.seq, c.issued_at, t_in))
        return out

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            info = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        put = sample.kind == zenoh.SampleKind.PUT
        with self.inbox.cv:
            if info.kind == "alive_rsu":
                self.inbox.rsu_alive = put
            elif info.kind == "alive_agent":
                if put:
                    self.inbox.alive.add(info.id)
                else:
                    self.inbox.alive.discard(info.id)
                    self.inbox.lost[info.id] = time.time()
            self.inbox.cv.notify_all()

    # --- the step -----------------------------------------------------------------------------
    def before_step(self, world) -> None:
        t = world.t
        k = world.step_index
        self.clock.advance(t)
        states = world.states()
        self._chaos(world, t)
        self._lifecycle(world, states)
        driven = sorted(self.driven)
        if self.lockstep:
            self._lockstep(world, k, t, states, driven)
        else:
            self._realtime(world, k, t, states, driven)
        self.spawner.reap()

    def _lifecycle(self, world, states: dict) -> None:
        present = set(states)
        for vid in sorted(self.driven - present):
            self.driven.discard(vid)
            self.spawner.stop(vid)
            self._pub_sense.drop(vid)
        self.orphans &= present
        with self.inbox.cv:
            lost = set(self.inbox.lost) & self.driven
        for vid in sorted(lost):  # the agent died under us: its vehicle goes back to SUMO
            self._orphan(world, vid, "lost")
        new = sorted(present - self.driven - self.orphans - set(self._known))
        for vid in new:
            self._known.add(vid)
            self.spawner.spawn(vid)
        if new:
            self._await_alive(new)
            self.driven.update(new)

    def _await_alive(self, new: list[str]) -> None:
        """Block until every new agent holds its liveliness token; fail fast if one died."""
        deadline = time.monotonic() + SPAWN_TIMEOUT_S
        while True:
            if self.inbox.wait(lambda: all(v in self.inbox.alive for v in new), 0.1):
                return
            dead = [v for v in self.spawner.dead() if v in new]
            if dead or time.monotonic() > deadline:
                missing = dead or [v for v in new if v not in self.inbox.alive]
                why = "exited" if dead else f"did not come alive in {SPAWN_TIMEOUT_S:g} s"
                raise RunFailure(f"agent(s) {missing[:5]} {why}; see {self.out / 'agents.log'}")

    def _orphan(self, world, vid: str, why: str) -> None:
        self.driven.discard(vid)
        self.orphans.add(vid)
        self.counters[f"agents_{why}"] += 1
        world.release(vid)
        self.spawner.stop(vid)

    def _sense(self, world, k: int, t: float, states: dict, driven: list[str]) -> None:
        if not self.batched:
            for vid in driven:
                self._pub_sense.put(vid, sense_message(k, t, states[vid]))
            return
        by_worker: dict[str, list[Sense]] = defaultdict(list)
        for vid in driven:
            by_worker[self.spawner.worker_of(vid)].append(sense_message(k, t, states[vid]))
        for w in sorted(by_worker):
            self._pub_senses.put(w, SenseBatch(step=k, sim_time=t, worker=w, senses=by_worker[w]))

    def _await(self, what: str, pred, world, driven: list[str], k: int) -> None:
        done = self.inbox.wait(pred, LOCKSTEP_SILENT_S)
        with self.inbox.cv:  # an agent whose token vanished mid-phase: its vehicle goes back to SUMO
            lost = sorted(set(self.inbox.lost) & self.driven)
        for vid in lost:
            self._orphan(world, vid, "lost")
        if done:
            return
        with self.inbox.cv:  # agents that did not answer are dead to us
            have = self.inbox.acks if what == "sense" else self.inbox.actions
            silent = [v for v in driven if v in self.driven and not _answered(have.get(v), k)]
        for vid in silent:
            self.spawner.kill(vid)
            self._orphan(world, vid, "timeout")

    def _lockstep(self, world, k: int, t: float, states: dict, driven: list[str]) -> None:
        ib = self.inbox
        clk = time.perf_counter  # wall time per phase, for run.phase_wall_s (telemetry only)
        t0 = clk()
        # 1. sensing -> BSMs
        self._sense(world, k, t, states, driven)
        self._await("sense", lambda: all(_answered(ib.acks.get(v), k) or v not in self.driven or v in ib.lost
                                         for v in driven), world, driven, k)
        t1 = clk()
        driven = sorted(self.driven)
        with ib.cv:
            for v in driven:
                a = ib.acks[v]
                self.bsm_seq[v] = a.seq
                self.bsm_sent += a.n
        # 2. the RSU decides and sends Tick(act) to the agents itself (while it is down or silent, the
        #    harness sends Tick(act) without commands: agents then fall back on their own)
        answered = False
        if ib.rsu_alive:
            with ib.cv:
                ib.rsu_answered, ib.deciding = False, k
            expect = {v: self.bsm_seq[v] for v in driven if self.bsm_seq.get(v, -1) >= 0}
            self._pub_tick["decide"].put(Tick(step=k, sim_time=t, phase="decide", expect=expect))
            answered = ib.wait(lambda: ib.rsu_answered or not ib.rsu_alive, PHASE_TIMEOUT_S) and ib.rsu_answered
            with ib.cv:
                ib.deciding = -1  # nothing more answers this step (not even our own Tick(act) below)
            if not answered:
                self.counters["rsu_missed_steps"] += 1
        else:
            self.counters["rsu_down_steps"] += 1
        t2 = clk()
        # 3. agents act (on the first Tick(act) of the step; a late one from the RSU is ignored)
        if not answered:
            self._pub_tick["act"].put(Tick(step=k, sim_time=t, phase="act", expect={}))
        self._await("act", lambda: all(_answered(ib.actions.get(v), k) or v not in self.driven or v in ib.lost
                                       for v in driven), world, driven, k)
        with ib.cv:
            acts = {v: ib.actions[v] for v in sorted(self.driven) if _answered(ib.actions.get(v), k)}
        t3 = clk()
        self._apply(world, acts)
        pw = self.phase_wall
        pw["sense"] += t1 - t0
        pw["decide"] += t2 - t1
        pw["act"] += t3 - t2

    def _realtime(self, world, k: int, t: float, states: dict, driven: list[str]) -> None:
        if not self.inbox.rsu_alive:  # (its liveliness token: the agents fall back on their own)
            self.counters["rsu_down_steps"] += 1
        self._sense(world, k, t, states, driven)
        self._sense_wall[k] = time.monotonic()
        self._sense_wall.pop(k - SENSE_WALL_KEEP, None)
        self.clock.sleep_until(t + world.dt)
        if self.clock.now() > t + 2 * world.dt:
            self.counters["realtime_overruns"] += 1
        with self.inbox.cv:
            acts = {v: self.inbox.actions[v] for v in driven if v in self.inbox.actions}
        # A hung agent (alive to Zenoh until its lease ends) must not leave its last action replayed:
        # one that has not answered a Sense sent REALTIME_SILENT_S (wall) ago is dead to us, and its
        # vehicle goes back to SUMO. (Wall time from the Sense: a harness that stalled and is
        # catching up does not make its agents look silent.)
        now = time.monotonic()
        for vid in sorted(acts):
            sent = self._sense_wall.get(acts[vid].step + 1)
            if sent is not None and now - sent > REALTIME_SILENT_S:
                del acts[vid]
                self.spawner.kill(vid)
                self._orphan(world, vid, "timeout")
        self._apply(world, acts)

    # --- robustness hooks (for tests and demos) ------------------------------------------------
    def _chaos(self, world, t: float) -> None:
        o = self.run.options
        for key, sig in (("kill_agent_at", signal.SIGKILL), ("freeze_agent_at", signal.SIGSTOP)):
            if 0 <= o[key] <= t and not any(x["signal"] == sig.name for x in self.kills):
                hit = {x["vid"] for x in self.kills}
                with self.inbox.cv:
                    commanded = sorted(v for v, a in self.inbox.actions.items()
                                       if a.mode == "commanded" and v in self.driven and v not in hit)
                if commanded:
                    vid = commanded[0]
                    pid = self.spawner.kill(vid, sig)
                    self.kills.append({"vid": vid, "t": round(t, 6), "pid": pid, "signal": sig.name, "wall": time.time()})
        if 0 <= o["kill_rsu_at"] <= t and self._rsu_killed_at is None and self.rsu is not None:
            self.rsu.kill()
            self.rsu.wait()
            self._rsu_killed_at = t
            self.inbox.wait(lambda: not self.inbox.rsu_alive, 2.0)
        if (self._rsu_killed_at is not None and o["restart_rsu_after"] >= 0
                and t >= self._rsu_killed_at + o["restart_rsu_after"] and not self.inbox.rsu_alive):
            # mid-run the loop waits for it: no warm-up
            self._start_rsu(warm_up_budget_s=0.0, restart=self.counters["rsu_restarts"] + 1)
            self.counters["rsu_restarts"] += 1

    # --- the end ------------------------------------------------------------------------------
    def finish(self, world) -> dict:
        self.close()
        if not getattr(self, "_started", False):  # stopped (or failed) while starting up: nothing ran
            return {"run": {"startup_incomplete": True}}
        # a restarted RSU counts from zero: the site's figures are its processes' together
        restarts = self.counters.get("rsu_restarts", 0)
        rsu = merge_rsu_stats([_read_json(self.out / rsu_stats_file(n)) for n in range(restarts + 1)])
        agents = _read_jsonl(self.out / AGENT_STATS_FILE)
        down = defaultdict(int)
        for a in agents:
            for key, val in a.get("downlink", {}).items():
                down[key] += val
        ages = np.asarray(self.cmd_ages) * 1000.0
        ctrl = rsu.get("controller", {})
        up = rsu.get("uplink", {})
        lost = self.counters.get("agents_lost", 0)
        return {
            "run": {"clock": self.run.options["clock"], "placement": self.run.options["placement"],
                    "agents_spawned": self.spawner.spawned, "router": self.endpoint,
                    "speed": None if self.lockstep else self.run.options["speed"],
                    "phase_wall_s": {**{ph: round(self.phase_wall[ph], 3) for ph in keys.PHASES},
                                     "rsu": rsu.get("decide_wall_s")} if self.lockstep else None},
            "v2x": {
                "bsm_sent": self.bsm_sent if self.lockstep else sum(a.get("uplink", {}).get("sent", 0) for a in agents),
                "bsm_received": up.get("received", 0),
                "bsm_dropped": up.get("dropped", 0),
                "bsm_delivered": up.get("delivered", 0),
                "cmd_sent": rsu.get("cmd_sent", 0),
                "cmd_received": down.get("received", 0),
                "cmd_dropped": down.get("dropped", 0),
                "cmd_delivered": down.get("delivered", 0),
                "cmd_late": down.get("late", 0),
                "cmd_age_p50_ms": float(np.percentile(ages, 50)) if ages.size else None,
                "cmd_age_p99_ms": float(np.percentile(ages, 99)) if ages.size else None,
                "aoi_p50_ms": rsu.get("aoi_p50_ms"),
                "aoi_p99_ms": rsu.get("aoi_p99_ms"),
                "rejected": {"harness": self.rejects.as_dict(), "rsu": rsu.get("rejected", {}),
                             "agents": sum(a.get("rejected", 0) for a in agents),
                             "agents_by_reason": dict(sorted(sum((Counter(a.get("rejected_by_reason", {}))
                                                                  for a in agents), Counter()).items()))},
                "impairment": self.spec.to_dict(),
            },
            "control": {
                "groups": ctrl.get("groups", 0),
                "decisions": ctrl.get("decisions", 0),
                "replans": ctrl.get("replans", 0),
                "unsatisfiable": ctrl.get("unsatisfiable", 0),
                "order_gap_skips": ctrl.get("order_gap_skips", 0),
                "order_gap_none": ctrl.get("order_gap_none", 0),
                "search_ms_mean": ctrl.get("search_ms_mean"),
                "search_ms_max": ctrl.get("search_ms_max"),
                "compute_ms": rsu.get("compute_ms"),
                **self.driving_counts(),
                "policy": self.run.options["policy"],
            },
            "robustness": {
                "agents_lost": lost,
                "agents_timeout": self.counters.get("agents_timeout", 0),
                "rsu_lost_notice_ms_max": rsu.get("lost_notice_ms_max"),
                "rsu_down_steps": self.counters.get("rsu_down_steps", 0),
                "rsu_missed_steps": self.counters.get("rsu_missed_steps", 0),
                "rsu_restarts": self.counters.get("rsu_restarts", 0),
                "realtime_overruns": self.counters.get("realtime_overruns", 0),
                "agent_errors": sum(a.get("agent_errors", 0) for a in agents),
                "kills": self.kills,
            },
        }

    def close(self) -> None:
        """Stop every process this run started; idempotent (called from finish and on Ctrl-C)."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        if getattr(self, "spawner", None) is not None:
            self.spawner.close()
        if getattr(self, "rsu", None) is not None:
            stop_process(self.rsu)
            self._rsu_log.close()
        try:
            for sub in getattr(self, "_subs", []):
                sub.close()
            if getattr(self, "session", None) is not None:  # (a start that failed half-way has only some)
                for token in (getattr(self, "_alive", None), getattr(self, "_token", None)):
                    if token is not None:
                        token.undeclare()
                pubs = [*getattr(self, "_pub_tick", {}).values(), getattr(self, "_pub_sense", None),
                        getattr(self, "_pub_senses", None)]
                for pub in pubs:
                    if pub is not None:
                        pub.close()
        finally:  # a start that failed half-way must not keep the router's port
            if getattr(self, "router", None) is not None:
                self.router.close()


def sense_message(k: int, t: float, st) -> Sense:
    """A vehicle's onboard sensing at step k, from SUMO's truth (exact: sensors are not impaired)."""
    return Sense(
        step=k, sim_time=t, vid=st.vid, x=st.x, y=st.y, s=st.s, edge=st.edge,
        lane=through_lane(st.edge, st.lane), origin=st.origin,
        speed=max(0.0, st.speed), accel=_clamp(st.accel, -20.0, 20.0),
        heading=math.degrees(st.heading) % 360.0, length=st.length, width=st.width,
        leader_gap=max(0.0, st.leader_gap) if st.leader_id else -1.0,
        leader_speed=max(0.0, st.leader_speed) if st.leader_id else 0.0, expect_cmd_seq=-1,
    )


def _answered(msg, k: int) -> bool:
    return msg is not None and msg.step == k


def _clamp(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


def stop_process(p: subprocess.Popen, grace_s: float = 5.0) -> None:
    """Close a child's stdin lifeline and wait `grace_s` for it to finish; then SIGTERM, then SIGKILL."""
    try:
        if p.stdin and not p.stdin.closed:
            p.stdin.close()
    except OSError:
        pass
    try:
        p.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _read_jsonl(path: Path) -> list[dict]:
    out = []
    try:
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
    except OSError:
        pass
    return out
