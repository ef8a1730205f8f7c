"""A pool worker's agents on a real Zenoh router: the realtime `PoolDriver` acts on each sensing batch at
once, and on a command that becomes due between two sensings as soon as it is due (not at the next
Sense), and one agent's failure stays its own. Oracle: the configured downlink delay, timed from the
command's arrival at the agent."""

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
DOWNLINK_S = 0.05  # s, fixed downlink delay (far from the driver's 0.2 s idle wait, which must not be what acts)
VIDS = ("a", "b")


def _sense(vid: str, step: int, t: float) -> Sense:
    return Sense(step=step, sim_time=t, vid=vid, x=0.0, y=0.0, s=-500.0, edge="main_up", lane=0, origin="main",
                 speed=30.0, accel=0.0, heading=90.0, length=5.0, width=1.8, leader_gap=-1.0, leader_speed=0.0,
                 expect_cmd_seq=-1)


class _Pool:
    """A realtime pool worker's driver and agents on a real router, and the harness's side of its keys."""

    def __init__(self, r: Router, s):
        spec = ImpairmentSpec.from_dict({"downlink": {"latency_s": DOWNLINK_S}})
        _, down = link_models(spec, 1)
        self.clock = WallClock(time.time(), 1.0)
        self.got: list[tuple[float, ActionBatch]] = []
        self.cv = threading.Condition()
        self.nodes: dict[str, AgentNode] = {}
        self.lock = threading.Lock()
        self.driver = PoolDriver(s, SITE, "w0", self.nodes, self.lock, clock=self.clock)
        with self.lock:  # as the worker does: the driver thread is already looking at its agents
            for vid in VIDS:
                self.nodes[vid] = AgentNode(s, SITE, AgentConfig(vid=vid), down, clock_mode="realtime",
                                            clock=self.clock, pooled=True, wake=self.driver.wake)
        self.sub = Subscriber(r.session, keys.actions(SITE, "w0"), self._on_actions, expect=ActionBatch)
        self.senses = Publisher(r.session, keys.senses(SITE, "w0"))
        self.cmd = Publisher(r.session, keys.cmd(SITE, "a"))
        assert self.senses.wait_matched() and self.cmd.wait_matched()

    def _on_actions(self, _key: str, batch: ActionBatch) -> None:
        with self.cv:
            self.got.append((time.monotonic(), batch))
            self.cv.notify_all()

    def wait_batches(self, n: int, timeout: float = 5.0) -> None:
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.got) >= n, timeout), self.got

    def sense(self, step: int) -> None:
        t = self.clock.now()
        self.senses.put(SenseBatch(step=step, sim_time=t, worker="w0", senses=[_sense(v, step, t) for v in VIDS]))

    def close(self) -> None:
        self.driver.close()
        for node in self.nodes.values():
            node.close()
        for x in (self.sub, self.senses, self.cmd):
            x.close()


def test_realtime_pool_driver_acts_on_sensing_and_on_a_command_as_soon_as_it_is_due():

    with Router() as r, open_session("client", connect=[r.endpoint]) as s:
        pool = _Pool(r, s)
        try:
            pool.sense(1)
            pool.wait_batches(1)
            first = pool.got[0][1]
            assert first.step == 1 and sorted(a.vid for a in first.actions) == list(VIDS)
            assert {a.mode for a in first.actions} == {"autonomous"}
            t = pool.clock.now()
            sent = time.monotonic()
            pool.cmd.put(AccelCommand(vid="a", accel=-1.5, issued_at=t, valid_until=t + 0.3, plan_id=1, seq=0, mode="track"))
            pool.wait_batches(2)
            at, batch = pool.got[1]
            # no Sense in between: the driver itself woke when the command became due (not at its idle wait)
            assert batch.step == 1 and [(a.vid, a.mode, a.accel) for a in batch.actions] == [("a", "commanded", -1.5)]
            assert DOWNLINK_S - 0.005 <= at - sent < DOWNLINK_S + 0.1
            assert pool.nodes["a"].cmds.counters.as_dict()["delivered"] == 1
        finally:
            pool.close()


def test_one_agents_failure_does_not_stop_the_worker():
    with Router() as r, open_session("client", connect=[r.endpoint]) as s:
        pool = _Pool(r, s)
        try:
            core = pool.nodes["b"].core
            real, calls = core.decide, []

            def fails_once(*args):
                calls.append(1)
                if len(calls) == 1:
                    raise RuntimeError("a bug in agent b")
                return real(*args)

            core.decide = fails_once
            pool.sense(1)
            pool.wait_batches(1)
            assert [a.vid for a in pool.got[0][1].actions] == ["a"]
            pool.sense(2)  # the driver is still there, and b is back
            pool.wait_batches(2)
            assert pool.got[1][1].step == 2 and sorted(a.vid for a in pool.got[1][1].actions) == list(VIDS)
            assert pool.driver.stats()["agent_errors"] == 1
        finally:
            pool.close()


def test_an_agent_started_by_hand_in_realtime_follows_the_runs_clock(tmp_path):
    """README's `ecoramp agent --vid ... --connect ...` with `--clock realtime --epoch E`: on the run's clock, a
    fresh command is followed (with no epoch it would read ~1.8e9 s and find every command stale); without
    --epoch it is refused in one line."""
    import subprocess
    import sys

    cli = [sys.executable, "-m", "sim_harness.cli", "agent", "--vid", "a", "--site", SITE, "--clock", "realtime"]
    bad = subprocess.run(cli + ["--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--epoch" in bad.stderr, bad.stderr
    clock = WallClock(time.time() - 100.0, 1.0)  # a run 100 s in
    got: list[object] = []
    cv = threading.Condition()

    def on_action(_key: str, a) -> None:
        with cv:
            got.append(a)
            cv.notify_all()

    with Router() as r:
        agent = subprocess.Popen(cli + ["--connect", r.endpoint, "--epoch", repr(clock.epoch)],
                                 stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        from messages.schema import Action

        sub = Subscriber(r.session, keys.action(SITE, "a"), on_action, expect=Action)
        sense, cmd = Publisher(r.session, keys.sense(SITE, "a")), Publisher(r.session, keys.cmd(SITE, "a"))
        try:
            assert sense.wait_matched(20.0) and cmd.wait_matched(20.0)
            t = clock.now()
            cmd.put(AccelCommand(vid="a", accel=-1.25, issued_at=t, valid_until=t + 0.3, plan_id=1, seq=0, mode="track"))
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                sense.put(_sense("a", 1, clock.now()))
                with cv:
                    if cv.wait_for(lambda: any(a.mode == "commanded" for a in got), 0.05):
                        break
            assert any(a.mode == "commanded" and a.accel == -1.25 for a in got), got
        finally:
            for x in (sub, sense, cmd):
                x.close()
            agent.terminate()
            agent.wait(timeout=10)
