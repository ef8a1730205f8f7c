"""A pool worker's agents on a real Zenoh router: the realtime `PoolDriver` acts on each sensing batch at
once, and on a command that becomes due between two sensings as soon as it is due (not at the next
Sense). Oracle: the configured downlink delay, timed from the command's arrival at the agent."""

from __future__ import annotations

import threading
import time

import pytest

from messages import keys
from messages.clock import WallClock
from messages.impairment import ImpairmentSpec, link_models
from messages.schema import AccelCommand, ActionBatch, Sense, SenseBatch
from messages.session import Router, open_session
from messages.transport import Publisher, Subscriber
from vehicle_agent.core import AgentConfig
from vehicle_agent.node import AgentNode, PoolDriver

pytestmark = pytest.mark.timeout(60)

SITE = "t"
DOWNLINK_S = 0.15  # s, fixed downlink delay
VIDS = ("a", "b")


def _sense(vid: str, step: int, t: float) -> Sense:
    return Sense(step=step, sim_time=t, vid=vid, x=0.0, y=0.0, s=-500.0, edge="main_up", lane=0, origin="main",
                 speed=30.0, accel=0.0, heading=90.0, length=5.0, width=1.8, leader_gap=-1.0, leader_speed=0.0,
                 expect_cmd_seq=-1)


def test_realtime_pool_driver_acts_on_sensing_and_on_a_command_as_soon_as_it_is_due():
    spec = ImpairmentSpec.from_dict({"downlink": {"latency_s": DOWNLINK_S}})
    _, down = link_models(spec, 1)
    clock = WallClock(time.time(), 1.0)
    got: list[tuple[float, ActionBatch]] = []
    cv = threading.Condition()

    def on_actions(_key: str, batch: ActionBatch) -> None:
        with cv:
            got.append((time.monotonic(), batch))
            cv.notify_all()

    def wait_batches(n: int, timeout: float = 5.0) -> None:
        with cv:
            assert cv.wait_for(lambda: len(got) >= n, timeout), got

    with Router() as r, open_session("client", connect=[r.endpoint]) as s:
        nodes: dict[str, AgentNode] = {}
        lock = threading.Lock()
        driver = PoolDriver(s, SITE, "w0", nodes, lock, realtime=True)
        for vid in VIDS:
            nodes[vid] = AgentNode(s, SITE, AgentConfig(vid=vid), down, clock_mode="realtime", clock=clock,
                                   pooled=True, wake=driver.wake)
        sub = Subscriber(r.session, keys.actions(SITE, "w0"), on_actions, expect=ActionBatch)
        senses = Publisher(r.session, keys.senses(SITE, "w0"))
        cmd = Publisher(r.session, keys.cmd(SITE, "a"))
        assert senses.wait_matched() and cmd.wait_matched()
        try:
            t = clock.now()
            senses.put(SenseBatch(step=1, sim_time=t, worker="w0", senses=[_sense(v, 1, t) for v in VIDS]))
            wait_batches(1)
            first = got[0][1]
            assert first.step == 1 and sorted(a.vid for a in first.actions) == list(VIDS)
            assert {a.mode for a in first.actions} == {"autonomous"}
            t = clock.now()
            sent = time.monotonic()
            cmd.put(AccelCommand(vid="a", accel=-1.5, issued_at=t, valid_until=t + 0.3, plan_id=1, seq=0, mode="track"))
            wait_batches(2)
            at, batch = got[1]
            # no Sense in between: the driver itself woke when the command became due
            assert batch.step == 1 and [(a.vid, a.mode, a.accel) for a in batch.actions] == [("a", "commanded", -1.5)]
            assert DOWNLINK_S - 0.005 <= at - sent <= DOWNLINK_S + 0.25
            assert nodes["a"].cmds.counters.as_dict()["delivered"] == 1
        finally:
            driver.close()
            for node in nodes.values():
                node.close()
            for x in (sub, senses, cmd):
                x.close()
