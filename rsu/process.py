"""`ecoramp rsu`: the roadside unit -- the ramp level of Fig. 2 as a Zenoh process.

It keeps a vehicle table from delivered BSMs (uplink impairment applied here, at the receiver),
tracks agent presence with liveliness tokens, runs `RampController` at the control rate and
publishes one `AccelCommand` per controlled vehicle (plus `release` when control ends), and
announces groups and plans. It never crashes on a message it does not like: it counts it.

Lockstep (the harness drives it): on Tick(decide, expect) it waits until each expected BSM has
physically arrived, delivers what the uplink model says is due at t_k, decides, publishes, and
then sends the step's Tick(act, expect={vid: command seq}) on clock/tick/act itself: the agents act
on it, and the harness learns from it that the RSU has answered (one hop less than a relay).
Realtime: the same decision runs once per BSM period, as soon as the period's BSMs are in (or
BATCH_WAIT_S after the first), at the RSU's own wall-paced clock time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from messages.cli import ignore_terminal_interrupt_if_child, process_main, standalone, stop_on_signals

ignore_terminal_interrupt_if_child()  # before the slow imports

import numpy as np
import zenoh

from messages import keys
from messages.clock import LockstepClock, WallClock
from messages.codec import RejectCounter
from messages.errors import UserError, check_seed, read_utf8, writable_dir
from messages.impairment import ImpairmentSpec, link_models
from messages.schema import CANDIDATES_MAX, AccelCommand, Bsm, CandidateScore, GroupAnnounce, PlanAnnounce, Tick, check_cmd_validity
from messages.session import open_session
from messages.transport import ImpairedSubscriber, Publisher, PublisherPool, Subscriber
from rsu import _kernels as kernels
from rsu.belief import VehicleTable
from rsu.controller import ControlConfig, Decision, GroupFormed, LeaderChanged, RampController, VehicleDropped

CMD_VALIDITY_S = 0.3  # s; valid through age 0.3 s: at 0.1 s periods a command outlives three missed ones,
#                        then the agent falls back
RELEASE_REPEAT_S = 2.0  # s; `release` is repeated each period this long: one lost would leave the agent
#                         in fallback (or on its stale command) until it leaves the network
BSM_EXPIRY_S = 3.0  # s; a vehicle silent this long leaves the table (the controller then drops it)
LOCKSTEP_WAIT_S = 5.0  # s (wall) to wait for an expected BSM before counting it missing
TIME_EPS = 1e-9  # s
POLL_S = 0.001  # s (wall); realtime: how often the RSU looks for newly delivered BSMs
BATCH_WAIT_S = 0.02  # s (sim); realtime: longest wait for the rest of a period's BSMs
WARM_UP_BUDGET_S = 2.5  # s (wall); realtime: gain-cache warm-up at start, inside the harness's start slack
STATS_FILE = "rsu_stats.json"  # the first boot's; a restarted RSU's: stats_file(boot)
STATS_EVERY_S = 1.0  # s (sim) between rsu_stats writes
DECISIONS_FILE = "decisions.jsonl"


def stats_file(boot: int) -> str:
    """The rsu_stats file of an RSU boot: a restarted RSU's stands beside its predecessor's."""
    return STATS_FILE if boot == 0 else f"rsu_stats.restart{boot}.json"


def recording_file(boot: int) -> str:
    """The RSU's part of the recording of an RSU boot: a restart must not overwrite the killed RSU's."""
    return "rsu.rrd" if boot == 0 else f"rsu.restart{boot}.rrd"


class RsuCore:
    """The RSU's decision loop without I/O: delivered BSMs in, `AccelCommand`s and events out.

    `RsuNode` feeds it from Zenoh; `sim_harness.inprocess` feeds it directly, which is how the
    cost of distribution is measured and how the distributed loop is checked for equivalence."""

    def __init__(self, conf: dict):
        self.site = conf.get("site", keys.DEFAULT_SITE)
        self.ctrl = RampController(ControlConfig.from_dict(conf.get("control") or {}))
        self.dt = self.ctrl.cfg.dt
        self.demand = conf.get("demand") or []  # [{"t0","t1","q_main_per_lane","q_suggested"}] veh/s
        self.table = VehicleTable()
        self.stats = {"cmd_sent": 0, "release_sent": 0}
        # the site's command validity (valid_until - issued_at); the harness sets it to the agents' timeout
        self.cmd_validity_s = check_cmd_validity("cmd_validity_s", conf.get("cmd_validity_s", CMD_VALIDITY_S))
        self._release_until: dict[str, float] = {}  # vid -> sim time its release stops being repeated
        self.compute_s: list[float] = []  # wall s per decide (telemetry: nothing decides on it)
        self._cmd_seq: dict[str, int] = {}
        # Command seqs count per vehicle from boot x 2^32: an RSU restarted with the next boot number
        # (the site's boot counter; the harness keeps it) continues above its predecessor's seqs,
        # which agents and their lockstep waits take as newer. Within one boot they stay dense,
        # as the downlink's Gilbert-Elliott chain (one transition per seq) wants.
        boot = conf.get("boot", 0)
        if not (isinstance(boot, int) and 0 <= boot < 2**20):
            raise UserError("boot", "an integer in [0, 2^20)", boot)
        self.boot = boot
        self._seq_base = boot << 32
        self._commanded: set[str] = set()
        self._gone: set[str] = set()
        t0 = time.perf_counter()
        kernels.warm_up()  # the trackers' compiled loops, before the first decision is timed
        self.stats["kernels_load_s"] = round(time.perf_counter() - t0, 3)  # ~0.4 s from numba's cache

    def deliver(self, bsm: Bsm) -> None:
        if bsm.vid not in self._gone:
            self.table.update(bsm)

    def forget(self, vid: str) -> None:
        """The vehicle's agent is gone (liveliness): ignore its BSMs until it is back."""
        self._gone.add(vid)
        self.table.drop(vid)

    def back(self, vid: str) -> None:
        self._gone.discard(vid)

    def decide(self, t: float, live: set[str] | None) -> tuple[list[AccelCommand], list[object]]:
        """One control period at sim time t: the commands to send, in vid order, and the events."""
        w0 = time.perf_counter()
        try:
            return self._decide(t, live)
        finally:
            self.compute_s.append(time.perf_counter() - w0)

    def compute_stats(self) -> dict:
        """Wall time of the decisions (ms; linear-interpolated percentiles) and how many took longer
        than the control period: in a realtime run those are late. A lockstep run (no gain-cache
        warm-up) shows the rest of what realtime faces on this machine, plus the cold first searches."""
        ms = np.asarray(self.compute_s) * 1000.0
        if not ms.size:
            return {"n": 0, "p50": None, "p99": None, "max": None, "over_period": 0}
        return {"n": int(ms.size), "p50": round(float(np.percentile(ms, 50)), 3),
                "p99": round(float(np.percentile(ms, 99)), 3), "max": round(float(ms.max()), 3),
                "over_period": int(np.count_nonzero(ms > self.dt * 1000.0))}

    def _decide(self, t: float, live: set[str] | None) -> tuple[list[AccelCommand], list[object]]:
        if live is not None:  # lockstep: the harness's live set is the deterministic presence signal
            for vid in self.table.vids():
                if vid not in live:
                    self.table.drop(vid)
        for vid in self.table.vids():
            if self.table.age(vid, t) > BSM_EXPIRY_S:
                self.table.drop(vid)
        q_main, q_sug = self._demand_at(t)
        self.ctrl.set_demand(q_main, q_sug)
        out = self.ctrl.step(t, self.table.observe(t))
        cmds = []
        for vid in sorted(out.commands):
            c = out.commands[vid]
            cmds.append(self._command(vid, c.accel, c.mode, max(c.group_id, 0), t))
        for vid in self._commanded - set(out.commands):  # control ended: tell it now, and again
            self._release_until[vid] = t + RELEASE_REPEAT_S
        for vid in sorted(self._release_until):
            if vid in out.commands or vid not in self.table or t > self._release_until[vid] + TIME_EPS:
                del self._release_until[vid]
                continue
            cmds.append(self._command(vid, 0.0, "release", 0, t))
            self.stats["release_sent"] += 1
        self._commanded = set(out.commands)
        return cmds, out.events

    def _command(self, vid: str, accel: float, mode: str, plan: int, t: float) -> AccelCommand:
        seq = self._cmd_seq.get(vid, self._seq_base - 1) + 1
        self._cmd_seq[vid] = seq
        self.stats["cmd_sent"] += 1
        return AccelCommand(vid=vid, accel=accel, issued_at=t, valid_until=t + self.cmd_validity_s, plan_id=plan,
                            seq=seq, mode=mode)

    def aoi_stats(self) -> dict[str, float | None]:
        """BSM age of information at delivery over the run so far (ms, nearest rank)."""
        ages = sorted(self.table.ages)
        return {"aoi_p50_ms": _ms(_quantile(ages, 0.5)), "aoi_p99_ms": _ms(_quantile(ages, 0.99))}

    def pattern(self, order: tuple[str, ...]) -> str:
        return "".join("R" if self.table.origin(v) == "ramp" else "M" for v in order)

    def _demand_at(self, t: float) -> tuple[float, float | None]:
        for ph in self.demand:
            if ph["t0"] <= t < ph["t1"]:
                return float(ph["q_main_per_lane"]), ph.get("q_suggested")
        if self.demand:
            last = self.demand[-1]
            return float(last["q_main_per_lane"]), last.get("q_suggested")
        return 0.0, None


class RsuNode:
    """The RSU on Zenoh: BSM uplink (impaired at this receiver), liveliness, commands, announcements."""

    def __init__(self, session: zenoh.Session, conf: dict, out_dir: Path | None):
        self.s = session
        self.core = RsuCore(conf)
        self.site = site = self.core.site
        self.dt = self.core.dt
        spec = ImpairmentSpec.from_dict(conf.get("impairment"))
        up_model, _ = link_models(spec, int(conf.get("seed", 0)))
        self.lockstep = conf.get("clock", "lockstep") == "lockstep"
        self.clock = LockstepClock() if self.lockstep else WallClock(conf["epoch"], conf.get("speed", 1.0))
        self.out_dir = out_dir
        self.rejects = RejectCounter()
        self.stats = {"missing_bsm": 0, "tokens_gone": 0, "lost_notice_ms": [], "lost_wall": {}}
        # lockstep, wall s: waiting for the expected BSMs (from the tick's arrival); deciding (deliver,
        # control, publish the commands and the reply)
        self._wall = {"wait_bsm": 0.0, "decide": 0.0}
        self._cv = threading.Condition()
        self._lost: set[str] = set()  # liveliness DELETE seen, not yet applied
        self._back: set[str] = set()
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        # line-buffered: a killed RSU leaves every event it decided on (SIGKILL skips close)
        self._decisions = open(out_dir / DECISIONS_FILE, "a", buffering=1) if out_dir else None
        self._stats_path = out_dir / stats_file(self.core.boot) if out_dir else None
        self._stats_due = 0.0  # sim s of the next rsu_stats write (every STATS_EVERY_S, and at close)
        self.bsms: ImpairedSubscriber[Bsm] = ImpairedSubscriber(
            session, keys.all_bsm(site), None if spec.uplink.ideal else up_model, expect=Bsm,
            clock="sim" if self.lockstep else "wall", wall=None if self.lockstep else self.clock,
            rejects=self.rejects, keep_dropped=bool(conf.get("record")),
        )
        # lockstep: the commands of a step go out as a burst; let Zenoh batch them (realtime keeps express)
        self._cmd = PublisherPool(session, lambda vid: keys.cmd(site, vid), express=not self.lockstep)
        # lockstep: the RSU's answer to Tick(decide) is the step's Tick(act), straight to the agents
        self._pub_act = Publisher(session, keys.tick(site, "act"))
        self._pub_group = Publisher(session, keys.group(site))
        self._pub_plan = Publisher(session, keys.plan(site))
        self._alive = session.liveliness().declare_subscriber(keys.all_alive_agents(site), self._on_alive, history=True)
        self._subs = [self.bsms]
        if self.lockstep:
            self._subs.append(Subscriber(session, keys.tick(site, "decide"), self._on_tick, expect=Tick, rejects=self.rejects))
        else:  # realtime: fill the gain cache before going live, within the harness's start slack
            w0 = time.perf_counter() - self.core.stats["kernels_load_s"]  # (loading the kernels counts too)
            budget = conf.get("warm_up_budget_s", WARM_UP_BUDGET_S)
            n = self.core.ctrl.warm_up(stop=lambda: time.perf_counter() - w0 > budget)
            self.stats["warm_up_s"] = round(time.perf_counter() - w0, 3)
            self.stats["warm_up_sizes"] = n
        self._token = session.liveliness().declare_token(keys.alive_rsu(site))
        self.rec = RsuRecording(conf["record"], self.core) if conf.get("record") else None

    # --- callbacks (Zenoh threads): hand over; never raise -----------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            vid = keys.parse(str(sample.key_expr)).id
        except ValueError:  # a foreign token under our prefix
            self.rejects.add("bad_token")
            return
        with self._cv:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._lost.add(vid)
                self._back.discard(vid)
                self.stats["tokens_gone"] += 1  # departures and crashes alike (the harness tells them apart)
                self.stats["lost_wall"][vid] = time.time()
            else:
                self._lost.discard(vid)
                self._back.add(vid)

    def _on_tick(self, _key: str, tick: Tick) -> None:
        self._events.put(tick)  # the decide key carries only decide ticks (the key check rejects others)

    # --- the decision -------------------------------------------------------------------------
    def _wait_bsms(self, expect: dict[str, int]) -> None:
        if not self.bsms.wait_for(expect, LOCKSTEP_WAIT_S):
            self.stats["missing_bsm"] += sum(1 for v, q in expect.items() if not self.bsms.arrived(v, q))

    def decide(self, t: float, live: set[str] | None) -> dict[str, int]:
        """One control period at sim time t; returns {vid: seq} of the commands published."""
        if self.lockstep:
            self._deliver(t + TIME_EPS)
        return self._decide(t, live)

    def _deliver(self, now: float | None) -> float:
        """Hand what the uplink model says is due to the table; the newest BSM time delivered."""
        newest = -math.inf
        clock_now = self.clock.now()
        for bsm in self.bsms.pop_due(now):
            if bsm.sim_time > clock_now + self.clock.skew_tol_s:  # (lockstep holds such a one until then)
                self.rejects.add("future")
                continue
            self.core.deliver(bsm)
            newest = max(newest, bsm.sim_time)
            if self.rec is not None:  # on the step's own time (lockstep delivers at t + TIME_EPS)
                self.rec.bsm(bsm, clock_now)
        if self.rec is not None:  # lockstep: every BSM of the step has arrived (_wait_bsms), dropped or not
            self.rec.dropped(self.bsms.inbox.pop_dropped(), clock_now)
        return newest

    def _decide(self, t: float, live: set[str] | None) -> dict[str, int]:
        core = self.core
        with self._cv:
            lost, self._lost = self._lost, set()
            back, self._back = self._back, set()
        for vid in sorted(back):
            core.back(vid)
        for vid in sorted(lost):
            core.forget(vid)
            self._cmd.drop(vid)
            self.stats["lost_notice_ms"].append(1000 * (time.time() - self.stats["lost_wall"][vid]))
        cmds, events = core.decide(t, live)
        for cmd in cmds:
            self._cmd.put(cmd.vid, cmd)
        for ev in events:
            self._announce(ev)
        if self.rec is not None:
            self.rec.step(t, events)
        return {c.vid: c.seq for c in cmds}

    def _periodic_stats(self, t: float) -> None:
        """After the step's commands and Tick(act) are out: off the control path."""
        if t >= self._stats_due:
            self._stats_due = t + STATS_EVERY_S
            self.write_stats()

    def write_stats(self, final: bool = False) -> None:
        """rsu_stats.json as of now, replaced atomically: a killed RSU leaves its figures up to
        its last write (at most STATS_EVERY_S of sim time old)."""
        if self._stats_path is None:
            return
        tmp = self._stats_path.with_name(self._stats_path.name + ".tmp")
        tmp.write_text(json.dumps(self.summary(final), indent=2, sort_keys=True, default=float))
        os.replace(tmp, self._stats_path)

    def _announce(self, ev: object) -> None:
        if isinstance(ev, GroupFormed):
            msg = GroupAnnounce(group_id=ev.group_id, sim_time=ev.t, leader=ev.ramp[0] if ev.ramp else ev.main[0],
                                mainline=list(ev.main), ramp=list(ev.ramp),
                                l_main=max(0.0, ev.main_buffer[1] - ev.main_buffer[0]))
            self._pub_group.put(msg)
        elif isinstance(ev, Decision):
            self._pub_plan.put(plan_message(ev, self.core.pattern, self.core.ctrl.cfg.horizon_s, self.dt))
        if self._decisions is not None and isinstance(ev, (GroupFormed, Decision, VehicleDropped)):
            self._decisions.write(json.dumps(event_record(ev), sort_keys=True) + "\n")

    # --- loops ----------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        if self.lockstep:
            while not stop.is_set():
                try:
                    tick = self._events.get(timeout=0.2)
                except queue.Empty:
                    continue
                w0 = time.perf_counter()  # telemetry only (rsu_stats.json decide_wall_s)
                self.clock.advance(tick.sim_time)
                self._wait_bsms(tick.expect)
                w1 = time.perf_counter()
                sent = self.decide(tick.sim_time, set(tick.expect))
                self._pub_act.put(Tick(step=tick.step, sim_time=tick.sim_time, phase="act", expect=sent))
                self._wall["wait_bsm"] += w1 - w0
                self._wall["decide"] += time.perf_counter() - w1
                self._periodic_stats(tick.sim_time)
        else:
            self._run_realtime(stop)

    def _run_realtime(self, stop: threading.Event) -> None:
        """Decide once per BSM period, as soon as every known vehicle's BSM of that period has been
        delivered, or BATCH_WAIT_S after the first one (lost or late BSMs must not stall control).

        The decision is at the RSU's own clock time, not the BSMs': the table predicts each vehicle
        to it (so a late BSM shows as age of information, as in lockstep), and the commands are
        dated by it (so their age at the agent is the downlink's delay alone)."""
        period = -math.inf  # sim time of the last period decided
        pending: float | None = None  # newest period seen, not yet decided
        first_at = 0.0  # sim time the first BSM of the pending period was seen
        t_last = -math.inf  # the decision times, kept non-decreasing (the controller requires it)
        while not stop.wait(POLL_S):
            newest = self._deliver(None)
            if newest > period and (pending is None or newest > pending):
                if pending is None:
                    first_at = self.clock.now()
                pending = newest
            if pending is None:
                continue
            table = self.core.table
            complete = all(table.time(v) >= pending for v in table.vids())
            if complete or self.clock.now() - first_at >= BATCH_WAIT_S:
                t_last = max(t_last, pending, self.clock.now())
                self._decide(t_last, None)
                self._periodic_stats(t_last)
                period, pending = pending, None

    def summary(self, final: bool = True) -> dict:
        """The RSU's figures; not `final` (the periodic writes): without the age-of-information
        percentiles, which sort every age of the run so far."""
        aoi = self.core.aoi_stats() if final else {"aoi_p50_ms": None, "aoi_p99_ms": None}
        notice = sorted(self.stats["lost_notice_ms"])
        return {
            "controller": self.core.ctrl.stats(),
            "uplink": self.bsms.counters.as_dict(),
            "rejected": self.rejects.as_dict(),
            "cmd_sent": self.core.stats["cmd_sent"],
            "release_sent": self.core.stats["release_sent"],
            "missing_bsm": self.stats["missing_bsm"],
            "tokens_gone": self.stats["tokens_gone"],
            "lost_notice_ms_max": notice[-1] if notice else None,
            **aoi,
            "decide_wall_s": {k: round(v, 3) for k, v in self._wall.items()} if self.lockstep else None,
            "compute_ms": self.core.compute_stats(),
            "warm_up_s": self.stats.get("warm_up_s"),  # realtime: kernels and gain cache, before going live
            "kernels_load_s": self.core.stats["kernels_load_s"],
            "warm_up_sizes": self.stats.get("warm_up_sizes"),
        }

    def close(self) -> None:
        if self.rec is not None:
            self.rec.close()
        for sub in self._subs:
            sub.close()
        self._alive.undeclare()
        self._token.undeclare()
        for pub in (self._cmd, self._pub_act, self._pub_group, self._pub_plan):
            pub.close()
        if self._decisions is not None:
            self._decisions.close()
        self.write_stats(final=True)


class RsuRecording:
    """The RSU's part of the run's Rerun recording (rsu.rrd, same recording id as the harness's):
    every decision with its candidate orders and the chosen plan's predicted trajectories, the ramp
    leader, q_suggested against the achieved ramp inflow, and the fate of every BSM it received."""

    INFLOW_WINDOW_S = 300.0  # s; achieved inflow = ramp vehicles past the merge point in this window
    INFLOW_EVERY_S = 1.0  # s

    def __init__(self, conf: dict, core: RsuCore):
        from sim_harness.recording import Recorder  # noqa: PLC0415  (rerun only when recording)

        self.rec = Recorder(Path(conf["path"]), conf["run_id"], blueprint=False)
        self.core = core
        self._groups: dict[int, object] = {}
        self._merged: dict[str, float] = {}
        self._next_inflow = 0.0
        self._leader: str | None = None
        self._pos: dict[str, tuple[float, float, float]] = {}  # vid -> (sim_time, x, y) of its newest BSM
        self._marked = -1.0  # sim time of the last leader mark (one per BSM)

    def _step(self, t: float) -> int:
        return int(round(t / self.core.dt))

    def bsm(self, bsm: Bsm, now: float) -> None:
        self.rec.log_v2x(self._step(now), now, "bsm", bsm.vid, bsm.seq, bsm.sim_time, now, False)
        if bsm.sim_time >= self._pos.get(bsm.vid, (-1.0,))[0]:
            self._pos[bsm.vid] = (bsm.sim_time, bsm.x, bsm.y)

    def dropped(self, bsms: list[Bsm], now: float) -> None:
        """BSMs the uplink dropped, logged at `now`, when the RSU learns their fate (a vehicle's last
        ones too, which no later BSM would reveal); in (vid, seq) order, whatever the arrival order."""
        k = self._step(now)
        for bsm in sorted(bsms, key=lambda b: (b.vid, b.seq)):
            self.rec.log_v2x(k, now, "bsm", bsm.vid, bsm.seq, bsm.sim_time, None, True)

    def step(self, t: float, events: list[object]) -> None:
        k = self._step(t)
        for ev in events:
            if isinstance(ev, GroupFormed):
                self._groups[ev.group_id] = ev
            elif isinstance(ev, LeaderChanged):
                self.rec.log_leader(k, t, ev.vid)
                self._leader, self._marked = ev.vid, -1.0
                if not ev.vid:  # clear the marker: the map keeps an entity's latest value
                    self.rec.log_leader_mark(k, t, None, None)
            elif isinstance(ev, Decision):
                g = self._groups.get(ev.group_id)
                ranked = ranked_orders(ev)
                leader = (g.ramp[0] if g and g.ramp else ev.chosen[0]) if ev.chosen else ""
                self.rec.log_decision(k, t, ev.group_id, leader, list(ev.chosen),
                                      [(list(ev.orders[i]), float(ev.fuel_ml[i])) for i in ranked],
                                      list(ev.chosen), t + np.asarray(ev.predicted_t), ev.predicted_s)
        pos = self._pos.get(self._leader) if self._leader else None
        if pos is not None and pos[0] > self._marked:  # at the BSM's own time: on the vehicle in the world view
            self.rec.log_leader_mark(self._step(pos[0]), pos[0], pos[1], pos[2])
            self._marked = pos[0]
        tab = self.core.table
        for vid in tab.vids():
            if vid not in self._merged and tab.origin(vid) == "ramp" and tab.s(vid) >= 0.0:
                self._merged[vid] = t
        if t >= self._next_inflow:
            window = min(max(t, self.core.dt), self.INFLOW_WINDOW_S)
            n = sum(1 for tm in self._merged.values() if tm > t - window)
            self.rec.log_inflow(k, t, self.core.ctrl.q_suggested * 3600.0, n / window * 3600.0)
            self._next_inflow = t + self.INFLOW_EVERY_S

    def close(self) -> None:
        self.rec.close()


def _ms(x: float | None) -> float | None:
    return None if x is None else 1000.0 * x


def _quantile(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    i = min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))
    return xs[i]


def ranked_orders(ev: Decision) -> list[int]:
    """Indices of the decision's best CANDIDATES_MAX orders, by the score the choice minimised;
    the chosen one always among them (it need not be the cheapest: see RampController._feasible)."""
    ranked = sorted(range(len(ev.orders)), key=lambda i: (ev.score_ml[i], i))[:CANDIDATES_MAX]
    chosen = ev.orders.index(ev.chosen)
    if chosen not in ranked:
        ranked[-1] = chosen
    return ranked


def plan_message(ev: Decision, pattern: Callable[[tuple[str, ...]], str], horizon_s: float, dt: float) -> PlanAnnounce:
    """The PlanAnnounce of a decision: its best orders (ranked_orders), each with its fuel and feasibility."""
    cands = [CandidateScore(pattern=pattern(ev.orders[i]), fuel_ml=max(0.0, ev.fuel_ml[i]), feasible=ev.feasible[i])
             for i in ranked_orders(ev)]
    return PlanAnnounce(group_id=ev.group_id, sim_time=ev.t, order=list(ev.chosen), fuel_ml=max(0.0, ev.chosen_fuel_ml),
                        n_candidates=len(ev.orders), candidates=cands, horizon_s=horizon_s, dt=dt)


def event_record(ev: object) -> dict:
    """One line of decisions.jsonl."""
    if isinstance(ev, Decision):
        return {"type": "decision", "t": ev.t, "group_id": ev.group_id, "reason": ev.reason, "policy": ev.policy,
                "chosen": list(ev.chosen), "chosen_fuel_ml": ev.chosen_fuel_ml, "chosen_score_ml": ev.chosen_score_ml,
                "n_orders": len(ev.orders),
                "cache_hit": ev.cache_hit}
    if isinstance(ev, GroupFormed):
        return {"type": "group", "t": ev.t, "group_id": ev.group_id, "main": list(ev.main), "ramp": list(ev.ramp),
                "predecessor": ev.predecessor}
    assert isinstance(ev, VehicleDropped)
    return {"type": "dropped", "t": ev.t, "vid": ev.vid, "group_id": ev.group_id}


# --- CLI -----------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rsu",
        help="run the roadside unit (ramp level: zones, leader, merge-order search, LQ control)",
        description=(
            "Run the RSU. It hosts the site's Zenoh router (--listen) or joins one (--connect), "
            "collects BSMs, decides merge orders and publishes acceleration commands."
        ),
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="host the router here, e.g. tcp/127.0.0.1:PORT")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", help="join an existing router")
    p.add_argument("--site", default=keys.DEFAULT_SITE, help=f"site name (default {keys.DEFAULT_SITE})")
    p.add_argument("--config", help="JSON or TOML file: control, demand, impairment, clock, seed, cmd_validity_s (s, default 0.3: set it to the agents' --cmd-timeout), boot (the site's boot counter: 1 after the first restart; command seqs count from boot x 2^32)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], help="clock mode (default lockstep)")
    p.add_argument("--out", help="directory for rsu_stats.json and decisions.jsonl")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (overrides the safe defaults)")
    p.add_argument("--config-json", help=argparse.SUPPRESS)
    p.add_argument("--lifeline", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_cli)


CONF_KEYS = ("site", "clock", "seed", "epoch", "speed", "control", "demand", "impairment", "cmd_validity_s", "boot",
             "record", "warm_up_budget_s")
DEMAND_KEYS = ("t0", "t1", "q_main_per_lane", "q_suggested")  # s, s, veh/s/lane, veh/s (None: max(q_min, C - q_main))


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_conf(conf: dict) -> None:
    """The RSU's configuration: known keys of the right types (UserError names the key)."""
    for key in conf:
        if key not in CONF_KEYS:
            raise UserError(f"--config {key}", f"one of {', '.join(CONF_KEYS)}", key)
    if conf.get("clock") not in ("lockstep", "realtime"):
        raise UserError("--config clock", "lockstep or realtime", conf.get("clock"))
    check_seed("--config seed", conf.get("seed", 0))
    for key, ok, expected in (("epoch", _number, "a Unix time in s"),
                              ("speed", lambda v: _number(v) and v > 0, "a finite number > 0"),
                              ("warm_up_budget_s", lambda v: v is None or _number(v) and v >= 0, "a number of seconds >= 0"),
                              ("control", lambda v: v is None or isinstance(v, dict), "a table of ramp-level settings"),
                              ("impairment", lambda v: v is None or isinstance(v, dict), "a table {uplink, downlink}"),
                              ("record", lambda v: not v or isinstance(v, dict) and isinstance(v.get("path"), str)
                               and isinstance(v.get("run_id"), str), "a table {path, run_id}")):
        if key in conf and not ok(conf[key]):
            raise UserError(f"--config {key}", expected, conf[key])
    try:  # (RsuCore builds it again; here its errors get the key's place in the config)
        ControlConfig.from_dict(conf.get("control") or {})
    except UserError as exc:
        raise UserError(f"--config control.{exc.field}", exc.expected, exc.got) from None
    try:
        ImpairmentSpec.from_dict(conf.get("impairment"))
    except UserError as exc:
        raise UserError(f"--config {exc.field}", exc.expected, exc.got) from None
    demand = conf.get("demand") or []
    if not isinstance(demand, list):
        raise UserError("--config demand", "a list of phases {t0, t1, q_main_per_lane, q_suggested}", demand)
    for i, ph in enumerate(demand):
        where = f"--config demand[{i}]"
        if not isinstance(ph, dict) or set(ph) - set(DEMAND_KEYS) or not all(k in ph for k in DEMAND_KEYS[:3]):
            raise UserError(where, "a table {t0, t1, q_main_per_lane, q_suggested (optional)}", ph)
        for k in DEMAND_KEYS:
            v = ph.get(k)
            if not (_number(v) or k == "q_suggested" and v is None) or (k.startswith("q") and v is not None and v < 0):
                raise UserError(f"{where}.{k}", "a finite number (>= 0 for a flow, in veh/s)", v)
        if not ph["t0"] <= ph["t1"]:
            raise UserError(f"{where}.t1", f"a time no earlier than t0 ({ph['t0']:g} s)", ph["t1"])


def _load_conf(args: argparse.Namespace) -> dict:
    conf: dict = {"site": args.site, "clock": "lockstep", "seed": 0}
    sources = []  # (where, text, is TOML): the file, then --config-json over it
    if args.config:
        path = Path(args.config)
        if not path.is_file():
            raise UserError("--config", "an existing JSON or TOML file", str(path))
        sources.append((str(path), read_utf8(path, "--config", "JSON or TOML"), path.suffix == ".toml"))
    if args.config_json:
        sources.append(("--config-json", args.config_json, False))
    for where, text, is_toml in sources:
        try:
            if is_toml:
                import tomllib

                data = tomllib.loads(text)
            else:
                data = json.loads(text)
        except ValueError as exc:
            raise UserError("--config", "valid JSON or TOML", f"{where}: {exc}") from None
        if not isinstance(data, dict):
            raise UserError("--config", "a JSON object or TOML table of settings", data)
        conf.update(data)
    if args.clock:
        conf["clock"] = args.clock
    if conf.get("clock") == "realtime":
        conf.setdefault("epoch", time.time())
    check_conf(conf)
    keys.check_id(conf["site"], "--site")
    return conf


def _cli(args: argparse.Namespace) -> int:
    conf = _load_conf(args)
    out = Path(args.out) if args.out else None
    if out:
        writable_dir(out)
    mode = "router" if args.listen or not args.connect else "client"
    stop = threading.Event()
    stop_on_signals(stop, args.lifeline)
    if args.lifeline:
        threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    if conf.get("clock") == "realtime" and not args.lifeline:  # started by hand: agents must share its clock
        print(f"ecoramp rsu: realtime epoch {conf['epoch']:.6f}, speed {conf.get('speed', 1.0):g} "
              "(give agents --epoch and --speed)", file=sys.stderr, flush=True)
    with open_session(mode, args.connect, args.listen, args.zenoh_config) as session:
        node = RsuNode(session, conf, out)
        try:
            node.run(stop)
        finally:
            node.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return standalone("rsu", register, argv)


if __name__ == "__main__":
    process_main(main)
