"""Vehicle level, on board one CAV: follow fresh RSU commands, else fall back to car-following.

Pure logic: no Zenoh, no SUMO, no wall clock. `vehicle_agent.node` wraps it in a Zenoh client.

Modes reported at every step (the `Action.mode` field):
- ``commanded``  -- a fresh RSU command is applied;
- ``fallback``   -- the vehicle is under RSU control (it received a command of a live plan) but no fresh
  command arrived within ``cmd_timeout_s``: it drives its own car-following law on its own sensing;
- ``autonomous`` -- the vehicle is not under RSU control (never commanded, or released): own law.

With ``fallback=False`` (a study switch), a stale command keeps being applied until a new one arrives:
the "trust the plan" behaviour whose failure the latency study measures.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from messages.clock import CLOCK_SKEW_TOL_S
from messages.impairment import DEADLINE_TOL_S
# one implementation of IDM (eq. 10) and of the paper's limits for both levels (the fallback uses its
# own headway, below); both modules are pure, and the agent needs no other part of rsu
from rsu.inflow import IdmParams, idm_accel
from rsu.params import ACC_MAX, ACC_MIN

CMD_TIMEOUT_S = 0.3  # s; three missed 10 Hz command periods before falling back
BSM_PERIOD_S = 0.1  # s; SAE J2735 BSM rate, 10 Hz
# Fallback ACC law: IDM with a longer headway than the planner's, since it runs without the plan.
FALLBACK_IDM = IdmParams(T=1.8, s0=2.5)  # s, m


@dataclass(frozen=True)
class AgentConfig:
    vid: str
    cmd_timeout_s: float = CMD_TIMEOUT_S
    bsm_period_s: float = BSM_PERIOD_S
    fallback: bool = True
    desired_speed: float | None = None  # m/s; None: the IDM default (the paper's 73.8 mph)
    # the vehicle's limits, the same the RSU plans with (a run passes its scenario's): the RSU's safety
    # filter counts on the follower braking at -acc_min
    acc_min: float = ACC_MIN  # m/s^2
    acc_max: float = ACC_MAX  # m/s^2


@dataclass(frozen=True)
class Sensing:
    """The vehicle's own onboard state (exact: not impaired)."""

    t: float
    speed: float  # m/s
    accel: float  # m/s^2
    leader_gap: float  # m, bumper to bumper; < 0 = no leader in sensor range
    leader_speed: float  # m/s


@dataclass(frozen=True)
class Decision:
    accel: float  # m/s^2
    mode: str  # commanded | fallback | autonomous
    cmd_seq: int  # -1 when no command is applied
    cmd_age_s: float  # age of the applied command at application; -1 when none


class AgentCore:
    """Command selection and the fallback law for one vehicle."""

    def __init__(self, cfg: AgentConfig):
        self.cfg = cfg
        self._cmd = None  # latest delivered command (highest seq)
        self._released = False
        self._last_bsm_t: float | None = None
        self._idm = FALLBACK_IDM if cfg.desired_speed is None else replace(FALLBACK_IDM, v0=cfg.desired_speed)
        self.steps = {"commanded": 0, "fallback": 0, "autonomous": 0}
        self.cmd_ages: list[float] = []

    def bsm_due(self, t: float) -> bool:
        # 1 ms slack: a 0.1 s period on a 0.1 s grid must not skip steps to float round-off
        if self._last_bsm_t is None or t - self._last_bsm_t >= self.cfg.bsm_period_s - 1e-3:
            self._last_bsm_t = t
            return True
        return False

    def on_command(self, cmd, now: float, skew_tol: float = CLOCK_SKEW_TOL_S) -> str | None:
        """Take a delivered `AccelCommand` at time `now`; the reason it is refused, or None.

        - "future": issued later than now + `skew_tol` (sim s: the hosts' clock error x the realtime
          speed factor): no clock of this site
          makes one, and held for ever fresh it would drive the car (a forgery, a broken clock).
        - "stale_seq": a seq not above the held command's, unless the held one has expired and
          this one was issued later: so one bogus seq cannot lock the vehicle out of control
          for longer than a command's validity.
        """
        if cmd.issued_at > now + skew_tol:
            return "future"
        held = self._cmd
        if held is not None and cmd.seq <= held.seq:
            expired = now - held.issued_at > min(self.cfg.cmd_timeout_s, held.valid_until - held.issued_at) + DEADLINE_TOL_S
            if not (expired and cmd.issued_at > held.issued_at):
                return "stale_seq"
        self._cmd = cmd
        self._released = cmd.mode == "release"
        return None

    def decide(self, sense: Sensing, now: float | None = None) -> Decision:
        """The acceleration to apply now (default: the sensing's time; realtime passes its clock)."""
        cmd = self._cmd
        if cmd is not None and not self._released:
            age = (sense.t if now is None else now) - cmd.issued_at
            # the downlink's late count uses the same tolerance (messages.impairment)
            fresh = age <= self.cfg.cmd_timeout_s + DEADLINE_TOL_S and age <= cmd.valid_until - cmd.issued_at + DEADLINE_TOL_S
            if fresh or not self.cfg.fallback:
                return self._count(Decision(self._clip(cmd.accel), "commanded", cmd.seq, max(age, 0.0)))
            return self._count(Decision(self._own_law(sense), "fallback", -1, -1.0))
        return self._count(Decision(self._own_law(sense), "autonomous", -1, -1.0))

    def _own_law(self, s: Sensing) -> float:
        gap = s.leader_gap if s.leader_gap >= 0 else None
        return self._clip(idm_accel(s.speed, gap, s.speed - s.leader_speed, self._idm))

    def _clip(self, a: float) -> float:
        return float(min(max(float(a), self.cfg.acc_min), self.cfg.acc_max))

    def _count(self, d: Decision) -> Decision:
        self.steps[d.mode] += 1
        if d.cmd_age_s >= 0:
            self.cmd_ages.append(d.cmd_age_s)
        return d


def bsm_from_sense(sense, seq: int, msg_cnt: int, temp_id: int, wall_time: float):
    """The BSM a vehicle sends from its own sensing (`messages.schema.Sense`)."""
    from messages import j2735
    from messages.schema import Bsm

    return Bsm(
        msg_cnt=msg_cnt, temp_id=temp_id, sec_mark=j2735.sec_mark(sense.sim_time), vid=sense.vid,
        x=sense.x, y=sense.y, s=sense.s, edge=sense.edge, lane=sense.lane, origin=sense.origin,
        speed=sense.speed, heading=sense.heading, accel=sense.accel, length=sense.length, width=sense.width,
        sim_time=sense.sim_time, wall_time=wall_time, seq=seq,
    )


def sensing_of(sense) -> Sensing:
    return Sensing(sense.sim_time, sense.speed, sense.accel, sense.leader_gap, sense.leader_speed)
