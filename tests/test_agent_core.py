"""Vehicle level without Zenoh: command freshness, fallback, the belief table's prediction."""

from __future__ import annotations

import math

import pytest

from messages.schema import AccelCommand, Bsm
from rsu.belief import MAX_EXTRAPOLATION_S, VehicleTable
from rsu.params import ACC_MAX, ACC_MIN
from messages.clock import CLOCK_SKEW_TOL_S
from vehicle_agent.core import AgentConfig, AgentCore, Sensing


def cmd(seq: int, accel: float, t: float, valid: float = 0.3, mode: str = "track") -> AccelCommand:
    return AccelCommand(vid="r000001", accel=accel, issued_at=t, valid_until=t + valid, plan_id=1, seq=seq, mode=mode)


def sense(t: float, v: float = 20.0, gap: float = -1.0, lv: float = 0.0) -> Sensing:
    return Sensing(t=t, speed=v, accel=0.0, leader_gap=gap, leader_speed=lv)


def idm_by_hand(v: float, gap: float | None, lv: float, v0=32.99, T=1.8, s0=2.5, a=0.73, b=1.67) -> float:
    free = 1 - (v / v0) ** 4
    if gap is None:
        return a * free
    s_star = s0 + max(0.0, v * T + v * (v - lv) / (2 * math.sqrt(a * b)))
    return a * (free - (s_star / gap) ** 2)


def test_no_command_is_autonomous_idm():
    core = AgentCore(AgentConfig(vid="r000001"))
    d = core.decide(sense(1.0, v=20.0))
    assert d.mode == "autonomous" and d.cmd_seq == -1 and d.cmd_age_s == -1.0
    assert d.accel == pytest.approx(idm_by_hand(20.0, None, 0.0), rel=1e-12)
    d = core.decide(sense(1.1, v=25.0, gap=30.0, lv=20.0))
    assert d.accel == pytest.approx(max(ACC_MIN, idm_by_hand(25.0, 30.0, 20.0)), rel=1e-12)


def test_fresh_command_is_followed_and_clipped():
    core = AgentCore(AgentConfig(vid="r000001"))
    core.on_command(cmd(0, 1.2, t=5.0), 5.0)
    d = core.decide(sense(5.0))
    assert (d.mode, d.accel, d.cmd_seq, d.cmd_age_s) == ("commanded", 1.2, 0, 0.0)
    core.on_command(cmd(1, 9.0, t=5.1), 5.1)
    assert core.decide(sense(5.1)).accel == ACC_MAX  # vehicle limits beat a wild command


def test_a_runs_vehicle_limits_bound_commands_and_the_fallback():
    """A scenario's vehicle brakes at 4 m/s^2 and accelerates at 3.5: the RSU plans with those limits, so
    the agent applies them (it clipped to the paper's -2.987 / 2.499 whatever the run said), and its own
    law stays inside them too."""
    core = AgentCore(AgentConfig(vid="r000001", acc_min=-4.0, acc_max=3.5))
    for seq, (a, applied) in enumerate([(-3.8, -3.8), (3.2, 3.2), (-9.0, -4.0), (9.0, 3.5)]):
        core.on_command(cmd(seq, a, t=5.0 + 0.1 * seq), 5.0 + 0.1 * seq)
        assert core.decide(sense(5.0 + 0.1 * seq)).accel == applied
    slow = AgentCore(AgentConfig(vid="r000001", acc_min=-1.0, acc_max=0.5))
    assert slow.decide(sense(1.0, v=25.0, gap=5.0, lv=10.0)).accel == -1.0  # IDM wants far more
    assert slow.decide(sense(1.1, v=0.0)).accel == 0.5 < idm_by_hand(0.0, None, 0.0)


def test_stale_command_falls_back_and_release_goes_autonomous():
    core = AgentCore(AgentConfig(vid="r000001", cmd_timeout_s=0.3))
    core.on_command(cmd(0, 1.0, t=5.0, valid=1.0), 5.0)
    assert core.decide(sense(5.3)).mode == "commanded"  # exactly at the timeout: still fresh
    d = core.decide(sense(5.31))
    assert d.mode == "fallback" and d.cmd_seq == -1
    core.on_command(cmd(1, 0.0, t=5.4, mode="release"), 5.4)
    assert core.decide(sense(5.4)).mode == "autonomous"
    assert core.steps == {"commanded": 1, "fallback": 1, "autonomous": 1}


def test_valid_until_bounds_freshness_too():
    core = AgentCore(AgentConfig(vid="r000001", cmd_timeout_s=1.0))
    core.on_command(cmd(0, 1.0, t=5.0, valid=0.2), 5.0)
    assert core.decide(sense(5.25)).mode == "fallback"


def test_no_fallback_keeps_the_stale_command():
    core = AgentCore(AgentConfig(vid="r000001", fallback=False))
    core.on_command(cmd(0, -1.5, t=5.0), 5.0)
    d = core.decide(sense(9.0))
    assert d.mode == "commanded" and d.accel == -1.5 and d.cmd_age_s == pytest.approx(4.0)


def test_older_command_never_overrides_newer():
    core = AgentCore(AgentConfig(vid="r000001"))
    core.on_command(cmd(5, 0.5, t=5.0), 5.0)
    assert core.on_command(cmd(3, -2.0, t=4.8), 5.0) == "stale_seq"  # reordered by jitter
    assert core.decide(sense(5.0)).accel == 0.5
    # still refused once the newer one has expired: it was issued before it
    assert core.on_command(cmd(4, -2.0, t=4.9), 6.0) == "stale_seq"
    assert core.decide(sense(6.0)).mode == "fallback"


def test_a_future_dated_command_is_refused():
    """Held as fresh for ever (negative age), it would drive the car: no clock of the site makes one."""
    core = AgentCore(AgentConfig(vid="r000001"))
    assert core.on_command(cmd(2**62, -10.0, t=505.0, valid=1.0), 5.0) == "future"
    assert core.decide(sense(5.0)).mode == "autonomous"
    assert core.on_command(cmd(0, 1.0, t=5.0 + CLOCK_SKEW_TOL_S), 5.0) is None  # within the clocks' skew


def test_a_bogus_seq_locks_control_out_no_longer_than_its_validity():
    """A command with a huge seq (a forgery, or the seq of an RSU before a restart) is superseded
    by a later-issued one once it has expired, whatever that one's seq."""
    core = AgentCore(AgentConfig(vid="r000001", cmd_timeout_s=0.3))
    assert core.on_command(cmd(2**62, 0.0, t=5.0, mode="release"), 5.0) is None
    assert core.on_command(cmd(51, 1.0, t=5.1), 5.1) == "stale_seq"  # the bogus one is still valid
    assert core.decide(sense(5.1)).mode == "autonomous"
    assert core.on_command(cmd(54, 1.0, t=5.31), 5.31) is None  # expired at 5.3: control is back
    d = core.decide(sense(5.31))
    assert (d.mode, d.accel, d.cmd_seq) == ("commanded", 1.0, 54)


def test_bsm_period_on_a_float_grid():
    core = AgentCore(AgentConfig(vid="r000001"))
    due = [core.bsm_due(k * 0.1) for k in range(50)]
    assert all(due)  # 10 Hz on a 0.1 s grid: every step, despite 0.30000000000000004
    core = AgentCore(AgentConfig(vid="r000001", bsm_period_s=0.2))
    assert sum(core.bsm_due(k * 0.1) for k in range(50)) == 25


def bsm(t: float, s: float, v: float, a: float, seq: int) -> Bsm:
    return Bsm(msg_cnt=seq % 128, temp_id=1, sec_mark=0, vid="m000001", x=0.0, y=0.0, s=s, edge="main_up", lane=0,
               origin="main", speed=v, heading=90.0, accel=a, length=5.0, width=1.8, sim_time=t, wall_time=0.0, seq=seq)


def test_belief_predicts_constant_acceleration_then_constant_speed():
    tab = VehicleTable()
    tab.update(bsm(10.0, -300.0, 20.0, 1.0, 0))
    o = tab.observe(10.5)["m000001"]
    assert o.s == pytest.approx(-300 + 20 * 0.5 + 0.5 * 0.5**2)
    assert o.v == pytest.approx(20.5)
    tm = MAX_EXTRAPOLATION_S
    o = tab.observe(10.0 + tm + 2.0)["m000001"]
    v1 = 20.0 + tm
    assert o.v == pytest.approx(v1)
    assert o.s == pytest.approx(-300 + 20 * tm + 0.5 * tm**2 + v1 * 2.0)


def test_belief_never_reverses_a_braking_vehicle():
    tab = VehicleTable()
    tab.update(bsm(0.0, -50.0, 1.0, -2.0, 0))
    o = tab.observe(0.9)["m000001"]
    assert o.v == 0.0
    assert o.s == pytest.approx(-50.0 + 1.0**2 / (2 * 2.0))  # stopping distance v^2 / 2|a|


def test_belief_keeps_the_newest_bsm():
    tab = VehicleTable()
    assert tab.update(bsm(1.0, -100.0, 20.0, 0.0, 10))
    assert not tab.update(bsm(0.9, -102.0, 20.0, 0.0, 9))  # a late, older BSM
    assert tab.observe(1.0)["m000001"].s == pytest.approx(-100.0)


def test_the_agent_process_does_not_load_numpy_or_scipy():
    """One OS process per CAV: numpy alone would add ~12 MB resident and ~40 ms to each agent's start
    (measured: VmRSS 49.5 -> 37 MB), so the agent's import closure must stay without it."""
    import subprocess
    import sys

    code = ("import sys, vehicle_agent.process, vehicle_agent.node, vehicle_agent.core, messages.session; "
            "print(sorted(m for m in ('numpy', 'scipy', 'libsumo', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_clock_skew_tolerance_is_the_hosts_clock_error_at_the_run_speed():
    """50 ms of wall-clock error between hosts is 0.5 s of simulated time at speed 10: a realtime
    agent at that speed refuses a command only beyond that."""
    from messages.clock import LockstepClock, WallClock

    assert LockstepClock().skew_tol_s == CLOCK_SKEW_TOL_S == 0.05
    fast = WallClock(epoch=0.0, speed=10.0)
    assert fast.skew_tol_s == pytest.approx(0.5)
    core = AgentCore(AgentConfig(vid="r000001"))
    assert core.on_command(cmd(0, 1.0, t=5.4), 5.0, fast.skew_tol_s) is None
    assert core.on_command(cmd(1, 1.0, t=5.6), 5.0, fast.skew_tol_s) == "future"
