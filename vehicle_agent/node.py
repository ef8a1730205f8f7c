"""One CAV's agent on Zenoh: onboard sensing in, BSMs up, commands down, the applied action out.

Keys (see `messages.keys`): it reads `sim/sense/<vid>` (its own sensors, exact) and `clock/tick/act`,
publishes `v2x/bsm/<vid>` (uplink), reads `v2x/cmd/<vid>` (downlink, impaired here at the receiver),
publishes `sim/action/<vid>` and `clock/ack/<vid>`, and holds the liveliness token
`alive/agent/<vid>` while it lives. In a pool worker its V2X keys and token are its own, and the
worker's `PoolDriver` takes the simulator's side instead (`sim/senses/<worker>`, `sim/actions/<worker>`,
and in lockstep `clock/tick/act` and an `AckBatch` on `clock/ack/<worker>`).

Lockstep, per step k: Sense(k) -> publish the BSM if due, Ack(sense, seq). Tick(act, expect) (the
RSU's; the harness's while the RSU is down; a second one of the step is ignored) -> wait until the
expected command seq has physically arrived, deliver what the downlink model says is due at t_k,
decide, publish Action(k). In a pool worker the `PoolDriver` carries Sense, Ack and Action for all
the worker's agents in one batch each (realtime: Sense and Action).
Realtime: every Sense is a control period: BSM if due, deliver due commands, decide, Action -- the
harness applies whatever action it has at its step; a command that becomes due in between is
applied at once (the agent, or its pool worker's driver, sleeps until then, woken by each arrival).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

import zenoh

from messages import j2735, keys
from messages.clock import LockstepClock, WallClock
from messages.codec import RejectCounter
from messages.impairment import LinkCounters, LinkModel
from messages.schema import Ack, AccelCommand, AckBatch, Action, ActionBatch, Sense, SenseBatch, Tick
from messages.transport import ImpairedSubscriber, Publisher, Subscriber
from vehicle_agent.core import AgentConfig, AgentCore, bsm_from_sense, sensing_of

CMD_WAIT_S = 2.0  # s (wall); an expected command that has not arrived by then is counted missing (a sent
#   one arrives in ms; under the harness's LOCKSTEP_SILENT_S, so the agent answers before it is deemed hung)
TIME_EPS = 1e-9  # s; delivery at sent+delay must not slip a step to float round-off
IDLE_WAIT_S = 0.2  # s (wall); how often an idle agent looks at `closed`
STOPPED_KEEP = 4096  # vids a pool driver remembers as stopped
log = logging.getLogger(__name__)
_WAKE = object()  # realtime: a command is held (its due time may be now)


def _wait_until(due: float | None, clock: WallClock | None) -> float:
    """Wall s to sleep for a command due at sim time `due` on `clock` (None: none held), at most IDLE_WAIT_S."""
    if due is None or clock is None:
        return IDLE_WAIT_S
    return min(IDLE_WAIT_S, max(0.0, (due - clock.now()) / clock.speed))


class AgentNode:
    """The agent shell. `clock_mode` is "lockstep" or "realtime" (then the downlink delay runs on
    the wall clock from receipt). `pooled`: no thread and no sense/tick/ack/action keys of its own;
    its pool worker's `PoolDriver` calls `sense_step` and `act_step` (lockstep) or `sense_step` and
    `act_now` (realtime; `wake` is then called when a command arrives)."""

    def __init__(
        self,
        session: zenoh.Session,
        site: str,
        cfg: AgentConfig,
        downlink: LinkModel | None,
        seed: int = 0,
        clock_mode: str = "lockstep",
        clock=None,
        pooled: bool = False,
        wake: Callable[[], None] | None = None,
    ):
        self.site, self.vid, self.cfg = site, cfg.vid, cfg
        self.core = AgentCore(cfg)
        self.lockstep = clock_mode == "lockstep"
        self.clock = clock  # realtime: the shared wall-paced sim clock (messages.clock.WallClock)
        self._skew_tol = (clock or LockstepClock).skew_tol_s  # sim s: the clock's own rule
        self.uplink = LinkCounters()  # sent
        self.rejects = RejectCounter()
        self.missing_cmds = 0
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._sense: Sense | None = None
        self._acted = -1  # the last step acted on (lockstep)
        self._bsm_seq = -1
        self._msg_cnt = 0
        self._temp_id = j2735.temp_id(cfg.vid, seed)
        self.closed = threading.Event()

        # pooled: the worker's PoolDriver hands this agent its Sense (and Tick) in batches
        self.pooled = pooled
        s, vid = session, self.vid
        # a lockstep pool worker publishes its agents' BSMs in a burst: let Zenoh batch them (realtime
        # keeps express: batching measured a longer loop)
        self._pub_bsm = Publisher(s, keys.bsm(site, vid), counters=self.uplink, express=not (pooled and self.lockstep))
        if not self.lockstep and wake is None:
            if pooled:  # nothing would read the agent's own queue
                raise ValueError("a pooled realtime agent needs its driver's wake")
            wake = lambda: self._events.put(_WAKE)  # noqa: E731
        self.cmds: ImpairedSubscriber[AccelCommand] = ImpairedSubscriber(
            s, keys.cmd(site, vid), downlink, expect=AccelCommand, clock="sim" if self.lockstep else "wall",
            wall=None if self.lockstep else clock, rejects=self.rejects, on_push=None if self.lockstep else wake,
        )
        self._subs: list = [self.cmds]
        self._pubs = [self._pub_bsm]
        self._worker: threading.Thread | None = None
        if not self.pooled:
            self._pub_ack = Publisher(s, keys.ack(site, vid))
            self._pub_act = Publisher(s, keys.action(site, vid))
            self._pubs += [self._pub_ack, self._pub_act]
            self._subs.append(Subscriber(s, keys.sense(site, vid), self._on, expect=Sense, rejects=self.rejects))
            if self.lockstep:
                # the act key carries only act ticks (the key check rejects any other phase)
                self._subs.append(Subscriber(s, keys.tick(site, "act"), self._on, expect=Tick, rejects=self.rejects))
        self._token = s.liveliness().declare_token(keys.alive_agent(site, vid))
        if not self.pooled:
            self._worker = threading.Thread(target=self._run, name=f"agent-{vid}", daemon=True)
            self._worker.start()

    # --- Zenoh callbacks hand over to the agent's own thread, in arrival order ------------------
    def _on(self, _key: str, msg) -> None:
        self._events.put(msg)

    def _run(self) -> None:
        while not self.closed.is_set():
            try:
                ev = self._events.get(timeout=self._wait())
            except queue.Empty:
                if self.lockstep:
                    continue  # lockstep acts on Tick(act) only: a held command waits for its sim time
                ev = _WAKE
            if ev is None:
                break
            if ev is _WAKE:
                # realtime: a command that becomes due between two sensing periods is applied at once
                due = self.next_due()
                if due is not None and due <= self.clock.now():
                    self._put_action(self.act_now())
            elif isinstance(ev, Sense):
                self._handle_sense(ev)
            else:
                self._handle_act(ev)

    def _wait(self) -> float:
        """Lockstep: idle until the next event. Realtime: until the next event or the due time of
        the earliest held command (woken by each arrival, so nothing polls)."""
        return _wait_until(None if self.lockstep else self.next_due(), self.clock)

    def _handle_sense(self, sense: Sense) -> None:
        ack = self.sense_step(sense)
        if self.lockstep:
            self._pub_ack.put(ack)
        else:
            self._put_action(self.act_now())

    def _handle_act(self, tick: Tick) -> None:
        if self._sense is None or tick.step != self._sense.step or tick.step <= self._acted:
            return  # only the first Tick(act) of the step sensed counts (the RSU's, or the harness's)
        self._acted = tick.step
        self._put_action(self.act_step(tick))

    # --- lockstep phases (called on the agent's thread, or by its pool worker's driver) ---------
    def sense_step(self, sense: Sense) -> Ack:
        """Phase 1: take the step's sensing, publish the BSM if one is due; the Ack says which."""
        self._sense = sense
        sent_bsm = 0
        if self.core.bsm_due(sense.sim_time):
            self._publish_bsm(sense)
            sent_bsm = 1
        return Ack(step=sense.step, phase="sense", sender=self.vid, seq=self._bsm_seq, n=sent_bsm)

    def act_step(self, tick: Tick, wait_s: float = CMD_WAIT_S) -> Action | None:
        """Phase 3: wait (at most `wait_s`) for the command the RSU says it sent, take what the
        downlink delivers by t_k, decide. None before the first Sense."""
        expected = tick.expect.get(self.vid, -1)
        if expected >= 0 and not self.cmds.wait_for({self.vid: expected}, wait_s):
            self.missing_cmds += 1
        return self._decide(tick.step, tick.sim_time + TIME_EPS)

    # --- realtime, in a pool worker (called by its driver) ---------------------------------------
    def act_now(self) -> Action | None:
        """Apply what is due by the wall clock now and decide on the latest sensing (None before any)."""
        return None if self._sense is None else self._decide(self._sense.step, None)

    def next_due(self) -> float | None:
        """Sim time the earliest held command becomes due (None: none held, or not sensed yet)."""
        return None if self._sense is None else self.cmds.inbox.next_due()

    def _put_action(self, act: Action | None) -> None:
        if act is not None:
            self._pub_act.put(act)

    def _decide(self, step: int, now: float | None) -> Action | None:
        """Apply what is due (`now`: sim time in lockstep; None: the wall clock)."""
        sense = self._sense
        if sense is None:
            return None
        t = now if self.lockstep else self.clock.now()
        for cmd in self.cmds.pop_due(now):
            if self.core.on_command(cmd, t, self._skew_tol) == "future":
                self.rejects.add("future")
        d = self.core.decide(sensing_of(sense), None if self.lockstep else t)
        return Action(step=step, vid=self.vid, accel=d.accel, mode=d.mode, cmd_seq=d.cmd_seq, cmd_age_s=d.cmd_age_s)

    def _publish_bsm(self, s: Sense) -> None:
        self._bsm_seq += 1
        # wall_time is telemetry only: never used for a decision
        bsm = bsm_from_sense(s, self._bsm_seq, self._msg_cnt, self._temp_id, time.time())
        self._msg_cnt = j2735.next_msg_cnt(self._msg_cnt)
        self._pub_bsm.put(bsm)

    def stats(self) -> dict:
        return {
            "vid": self.vid,
            "modes": dict(self.core.steps),
            "uplink": self.uplink.as_dict(),
            "downlink": self.cmds.counters.as_dict(),
            "rejected": self.rejects.total,
            "rejected_by_reason": self.rejects.as_dict(),
            "missing_cmds": self.missing_cmds,
        }

    def close(self) -> None:
        """Undeclare everything (the session itself is closed by its owner)."""
        if self.closed.is_set():
            return
        self.closed.set()
        if self._worker is not None:
            self._events.put(None)
            self._worker.join(timeout=2.0)
        for sub in self._subs:
            sub.close()
        self._token.undeclare()
        for pub in self._pubs:
            pub.close()


class PoolDriver:
    """A pool worker's agents, handled one after the other on one thread: one `SenseBatch` in and one
    `ActionBatch` out per step for all of them (lockstep: and one `AckBatch`).

    Per-agent Sense/Ack/Action messages and threads cost a Zenoh put, a callback and a thread
    wake-up each (x3 per agent and step, on 2 cores); the batch does the same work in one. The V2X
    side is untouched: each agent publishes its own BSMs and receives its own commands.
    Realtime: each agent acts on its sensing at once; a command that becomes due in between (the
    agents' `wake`, then the earliest due time) makes the agents it is due for act at once.
    `nodes`/`lock`: the worker's agents by vid (the worker adds and removes them under `lock`, and
    tells `stopped(vid)`). An agent whose step raises is counted and logged and skipped for that
    step; the others go on (one thread per agent would have lost only that agent).
    """

    def __init__(self, session: zenoh.Session, site: str, worker: str, nodes: dict[str, AgentNode],
                 lock: threading.Lock, clock: WallClock | None = None):
        self.worker, self._nodes, self._lock = worker, nodes, lock
        self.realtime = clock is not None  # realtime: the run's wall-paced sim clock
        self._clock = clock
        self.rejects = RejectCounter()
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._batch: SenseBatch | None = None
        self._acted = -1  # the last step acted on (lockstep)
        self._stopped: dict[str, None] = {}  # the last STOPPED_KEEP vids stopped here (late Senses for them are no reject)
        self._wake_pending = False
        self.agent_errors = 0
        self._pub_ack = Publisher(session, keys.ack(site, worker))
        self._pub_act = Publisher(session, keys.actions(site, worker))
        def put(_key: str, msg: SenseBatch | Tick) -> None:  # the act key carries only act ticks
            self._events.put(msg)

        self._subs = [Subscriber(session, keys.senses(site, worker), put, expect=SenseBatch, rejects=self.rejects)]
        if not self.realtime:
            self._subs.append(Subscriber(session, keys.tick(site, "act"), put, expect=Tick, rejects=self.rejects))
        self._thread = threading.Thread(target=self._run, name=f"pool-{worker}", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Realtime: a command arrived for one of the agents (its due time may be now). Wakes queued
        before the driver looks are one (a burst of commands costs one pass over the agents)."""
        if not self._wake_pending:
            self._wake_pending = True
            self._events.put(_WAKE)

    def stopped(self, vid: str) -> None:
        """The worker stopped this agent (call under `lock`): Senses queued for it are not rejects."""
        self._stopped[vid] = None
        if len(self._stopped) > STOPPED_KEEP:
            del self._stopped[next(iter(self._stopped))]

    def _each(self, fn, node: AgentNode, *args):
        """fn(node, *args); an agent's failure is its own (counted, logged, None)."""
        try:
            return fn(node, *args)
        except Exception as exc:  # noqa: BLE001 -- one agent's bug must not stop the worker's others
            self.agent_errors += 1
            if self.agent_errors <= 3 or self.agent_errors % 1000 == 0:
                log.error("agent %s failed (%d so far): %r", node.vid, self.agent_errors, exc, exc_info=exc)
            return None

    def _run(self) -> None:
        while True:
            try:
                ev = self._events.get(timeout=self._wait()) if self.realtime else self._events.get()
            except queue.Empty:
                ev = _WAKE
            if ev is None:
                break
            with self._lock:  # an agent is not stopped half-way through a phase
                if ev is _WAKE:
                    self._wake_pending = False  # (before the pass: a command arriving during it wakes again)
                    self._act_due()
                elif isinstance(ev, SenseBatch):
                    self._sense(ev)
                else:
                    self._act(ev)

    def _wait(self) -> float:
        """Realtime: until the earliest due time of a command held by any agent (woken by arrivals)."""
        with self._lock:
            dues = [d for node in self._nodes.values() if (d := node.next_due()) is not None]
        return _wait_until(min(dues, default=None), self._clock)

    def _act_due(self) -> None:
        """Realtime: the agents holding a command due by now act at once (one batch per step)."""
        now = self._clock.now()
        by_step: dict[int, list[Action]] = {}
        for node in self._nodes.values():
            due = node.next_due()
            if due is not None and due <= now and (act := self._each(AgentNode.act_now, node)) is not None:
                by_step.setdefault(act.step, []).append(act)
        for step in sorted(by_step):
            self._pub_act.put(ActionBatch(step=step, worker=self.worker, actions=by_step[step]))

    def _sense(self, batch: SenseBatch) -> None:
        self._batch = batch
        acks, hosted = [], []
        for s in batch.senses:
            node = self._nodes.get(s.vid)
            if node is None:  # not (or no longer) hosted here: the harness times it out
                if s.vid not in self._stopped:
                    self.rejects.add("not_hosted")
                continue
            if (ack := self._each(AgentNode.sense_step, node, s)) is not None:
                acks.append(ack)
                hosted.append(node)
        if not self.realtime:
            self._pub_ack.put(AckBatch(step=batch.step, phase="sense", worker=self.worker, acks=acks))
            return
        # every BSM is out before any agent decides: the RSU waits for the period's last BSM
        acts = [act for node in hosted if (act := self._each(AgentNode.act_now, node)) is not None]
        self._pub_act.put(ActionBatch(step=batch.step, worker=self.worker, actions=acts))

    def _act(self, tick: Tick) -> None:
        batch = self._batch
        if batch is None or batch.step != tick.step or tick.step <= self._acted:
            return  # no agent of this worker sensed this step, or it acted on the step's first Tick(act)
        self._acted = tick.step
        acts = []
        deadline = time.monotonic() + CMD_WAIT_S  # one wait for the batch, as agents in parallel would
        for s in batch.senses:
            node = self._nodes.get(s.vid)
            act = None if node is None else self._each(AgentNode.act_step, node, tick, max(0.0, deadline - time.monotonic()))
            if act is not None:
                acts.append(act)
        self._pub_act.put(ActionBatch(step=tick.step, worker=self.worker, actions=acts))

    def stats(self) -> dict:
        return {"pool": self.worker, "rejected": self.rejects.total, "rejected_by_reason": self.rejects.as_dict(),
                "agent_errors": self.agent_errors}

    def close(self) -> None:
        self._events.put(None)
        self._thread.join(timeout=CMD_WAIT_S + 2.0)
        for sub in self._subs:
            sub.close()
        for pub in (self._pub_ack, self._pub_act):
            pub.close()
