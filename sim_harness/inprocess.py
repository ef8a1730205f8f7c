"""`optimal_control_inproc`: the same controllers as `optimal_control`, in one process, no Zenoh.

Every vehicle has an `AgentCore`, the RSU is an `RsuCore`, and the V2X links are the same seeded
`ImpairedInbox`es, delivered on the lockstep schedule of `closed_loop` (sense -> BSM -> decide ->
command -> act, all at step k). It exists for two reasons: it measures the cost of distribution
(benchmarks/bench_closed_loop.py), and it is the reference the distributed lockstep run must match
trajectory for trajectory (tests/test_closed_loop.py).
"""

from __future__ import annotations

import json

import numpy as np

from messages import j2735
from messages.impairment import ImpairedInbox, LinkCounters, link_models
from messages.schema import Action
from rsu.process import TIME_EPS, RsuCore, event_record
from vehicle_agent.core import AgentConfig, AgentCore, bsm_from_sense, sensing_of

from .closed_loop import (AgentDriven, OptimalControlStrategy, check_control_options, check_control_step,
                          impairment_from_options, rsu_config, sense_message, vehicle_limits)
from .strategies import RunContext, Strategy


class _Agent:
    def __init__(self, vid: str, cfg: AgentConfig, downlink, counters: LinkCounters, seed: int):
        self.core = AgentCore(cfg)
        self.inbox = ImpairedInbox(downlink, counters)
        self.seq = -1
        self.msg_cnt = 0
        self.temp_id = j2735.temp_id(vid, seed)


class InProcessOptimalControl(AgentDriven, Strategy):
    """Reference implementation of the closed loop without processes or Zenoh."""

    name = "optimal_control_inproc"
    OPTIONS = {k: v for k, v in OptimalControlStrategy.OPTIONS.items()
               if k in ("policy", "order_checks", "cmd_timeout_s", "fallback") or k.startswith(("uplink_", "downlink_"))}

    @classmethod
    def check_options(cls, o: dict) -> None:
        check_control_options(o)

    @classmethod
    def check_run(cls, o: dict, scenario, step_s: float) -> None:
        check_control_step(o, step_s)

    def start(self, world, run: RunContext) -> None:
        super().start(world, run)
        o = run.options
        self._init_driving(world)
        spec = impairment_from_options(o)
        self.spec = spec
        self.rsu = RsuCore(rsu_config(run))
        up, down = link_models(spec, run.seed)
        self.up_counters, self.down_counters = LinkCounters(), LinkCounters()
        self.uplink = ImpairedInbox(None if spec.uplink.ideal else up, self.up_counters)
        self.downlink = None if spec.downlink.ideal else down
        self.agent_cfg = {"cmd_timeout_s": o["cmd_timeout_s"], "fallback": o["fallback"], **vehicle_limits(run)}
        self.agents: dict[str, _Agent] = {}
        self.spawned = 0
        self._decisions = open(run.out_dir / "decisions.jsonl", "w")

    def before_step(self, world) -> None:
        t, k = world.t, world.step_index
        states = world.states()
        for vid in sorted(set(self.agents) - set(states)):
            del self.agents[vid]
        for vid in sorted(set(states) - set(self.agents)):
            self.agents[vid] = _Agent(vid, AgentConfig(vid=vid, **self.agent_cfg), self.downlink,
                                      self.down_counters, self.run.seed)
            self.spawned += 1
        senses = {vid: sense_message(k, t, states[vid]) for vid in sorted(self.agents)}
        for vid, sense in senses.items():  # 1. BSMs up
            ag = self.agents[vid]
            if ag.core.bsm_due(t):
                ag.seq += 1
                bsm = bsm_from_sense(sense, ag.seq, ag.msg_cnt, ag.temp_id, 0.0)
                ag.msg_cnt = j2735.next_msg_cnt(ag.msg_cnt)
                self.up_counters.add("sent")
                self.uplink.push(bsm, vid, bsm.seq, bsm.sim_time)
        for bsm in self.uplink.pop_due(t + TIME_EPS):  # 2. the RSU decides
            self.rsu.deliver(bsm)
        live = {v for v, ag in self.agents.items() if ag.seq >= 0}
        cmds, events = self.rsu.decide(t, live)
        for ev in events:
            if type(ev).__name__ in ("GroupFormed", "Decision", "VehicleDropped"):
                self._decisions.write(json.dumps(event_record(ev), sort_keys=True) + "\n")
        for cmd in cmds:
            ag = self.agents.get(cmd.vid)
            if ag is not None:
                ag.inbox.push(cmd, cmd.vid, cmd.seq, cmd.issued_at, deadline=cmd.valid_until)
        acts = {}
        for vid, sense in senses.items():  # 3. agents act
            ag = self.agents[vid]
            for cmd in ag.inbox.pop_due(t + TIME_EPS):
                ag.core.on_command(cmd, t + TIME_EPS)
            d = ag.core.decide(sensing_of(sense))
            acts[vid] = Action(step=k, vid=vid, accel=d.accel, mode=d.mode, cmd_seq=d.cmd_seq, cmd_age_s=d.cmd_age_s)
        self._apply(world, acts)

    def finish(self, world) -> dict:
        self._decisions.close()
        ctrl = self.rsu.ctrl.stats()
        ages = np.asarray(self.cmd_ages) * 1000.0
        up, down = self.up_counters.as_dict(), self.down_counters.as_dict()
        return {
            "run": {"clock": "lockstep", "placement": "inprocess", "agents_spawned": self.spawned},
            "v2x": {
                "bsm_sent": up["sent"], "bsm_received": up["received"], "bsm_dropped": up["dropped"],
                "bsm_delivered": up["delivered"], "cmd_sent": self.rsu.stats["cmd_sent"],
                "cmd_received": down["received"], "cmd_dropped": down["dropped"], "cmd_delivered": down["delivered"],
                "cmd_late": down["late"],
                "cmd_age_p50_ms": float(np.percentile(ages, 50)) if ages.size else None,
                "cmd_age_p99_ms": float(np.percentile(ages, 99)) if ages.size else None,
                **self.rsu.aoi_stats(),
                "impairment": self.spec.to_dict(),
            },
            "control": {
                "groups": ctrl.get("groups", 0), "decisions": ctrl.get("decisions", 0),
                "replans": ctrl.get("replans", 0), "unsatisfiable": ctrl.get("unsatisfiable", 0),
                "order_gap_skips": ctrl.get("order_gap_skips", 0), "order_gap_none": ctrl.get("order_gap_none", 0),
                "compute_ms": self.rsu.compute_stats(),
                **self.driving_counts(),
                "policy": self.run.options["policy"],
            },
        }

