"""Inflow regulation (paper III-C): t_proper (eq. 9), IDM ETA (eq. 9-10), the hold law.

* t_proper = n_ramp / q_suggested (first eq. 9): the ramp leader of the next decision cycle
  should reach the trigger point no earlier than t_last_decision + t_proper, where n_ramp is
  the number of ramp vehicles of the previous cycle.
* The leader's ETA to the trigger point is predicted with the IDM (second eq. 9, eq. 10)
  following its predecessor (predicted at constant speed), or on a free road.
* Hold law (linear feedback, used only while the IDM ETA is early): track the speed that
  arrives on time, a = k_v (d / tau - v), d = distance to the trigger, tau = time left,
  capped by the IDM acceleration (never closer to the predecessor than the IDM would go) and
  clipped to [Acc_min, Acc_max]. k_v = 0.5 1/s: a 2 s speed time constant, slow enough to be
  smooth, fast enough to settle within the ~10 s a leader spends on the ramp.
* Default q_suggested (the paper's rule, Section IV: keep the merge at capacity):
  q_suggested = max(q_min, capacity - q_main), capacity 1800 pcu/h/ln, q_min 240 veh/h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import params
from .errors import ParameterError

__all__ = ["IdmParams", "idm_accel", "idm_equilibrium_gap", "idm_eta", "t_proper", "hold_accel", "default_q_suggested"]

HOLD_GAIN = 0.5  # 1/s   speed feedback gain of the hold law
ETA_MAX_S = 120.0  # s   ETA prediction limit (beyond: treated as never)
GAP_FLOOR_M = 0.1  # m   IDM's interaction term (s*/s)^2 at a touching gap: large, not infinite


@dataclass(frozen=True)
class IdmParams:
    """IDM parameters (Treiber, Hennecke & Helbing 2000, Table I; v0 = the paper's speed)."""

    v0: float = params.IDM_V0  # m/s
    T: float = params.IDM_T  # s
    s0: float = params.IDM_S0  # m
    a: float = params.IDM_A  # m/s^2
    b: float = params.IDM_B  # m/s^2
    delta: float = params.IDM_DELTA  # -


def idm_accel(v: float, gap: float | None, dv: float, p: IdmParams) -> float:
    """Eq. 9-10: a (1 - (v/v0)^delta - (s*/s)^2), s* = s0 + max(0, v T + v dv / (2 sqrt(a b))).

    The max(0, .) is Treiber's regularisation, not in eq. 10 as printed: without it a leader
    pulling away fast (dv << 0) makes s* negative and (s*/s)^2 a spurious brake.
    gap: bumper-to-bumper distance to the leader (None: free road); dv = v - v_leader.
    """
    free = 1.0 - (max(v, 0.0) / p.v0) ** p.delta
    if gap is None:
        return p.a * free
    s_star = p.s0 + max(0.0, v * p.T + v * dv / (2.0 * math.sqrt(p.a * p.b)))
    return p.a * (free - (s_star / max(gap, GAP_FLOOR_M)) ** 2)


def idm_equilibrium_gap(v: float, p: IdmParams) -> float:
    """Gap at which a follower at constant speed v (dv = 0) has zero IDM acceleration."""
    if not 0.0 <= v < p.v0:
        raise ParameterError("v", f"a speed in [0, v0={p.v0:g}) m/s", v)
    return (p.s0 + v * p.T) / math.sqrt(1.0 - (v / p.v0) ** p.delta)


def idm_eta(
    s: float,
    v: float,
    s_target: float,
    leader: tuple[float, float, float] | None,
    p: IdmParams,
    dt: float = 0.2,
) -> float:
    """Time for an IDM vehicle at (s, v) to reach s_target; leader = (s, v, length), const speed.

    Trapezoidal position update at dt (v from explicit Euler; 0.2 s: within 0.01 s of an
    adaptive ODE solve, far below the feedback's tolerance); math.inf if not reached within
    ETA_MAX_S.
    """
    if s >= s_target:
        return 0.0
    t = 0.0
    ls = lv = ll = 0.0
    if leader is not None:
        ls, lv, ll = leader
    while t < ETA_MAX_S:
        gap = None if leader is None else (ls - ll - s)
        a = idm_accel(v, gap, v - lv, p)
        v_new = max(0.0, v + a * dt)
        s_new = s + 0.5 * (v + v_new) * dt
        if s_new >= s_target:
            frac = (s_target - s) / max(s_new - s, 1e-9)
            return t + frac * dt
        s, v, t = s_new, v_new, t + dt
        if leader is not None:
            ls += lv * dt
    return math.inf


def t_proper(n_ramp: int, q_suggested: float) -> float:
    """Eq. 9: the proper time between two ramp leaders reaching the trigger, seconds."""
    if q_suggested <= 0 or not math.isfinite(q_suggested):
        raise ParameterError("q_suggested", "a flow > 0 veh/s", q_suggested)
    return n_ramp / q_suggested


def hold_accel(
    s: float,
    v: float,
    s_target: float,
    tau: float,
    idm_a: float,
    acc_min: float = params.ACC_MIN,
    acc_max: float = params.ACC_MAX,
    gain: float = HOLD_GAIN,
) -> float:
    """Linear feedback: a = gain (d/tau - v), capped by the IDM acceleration, within bounds."""
    d = max(s_target - s, 0.0)
    v_ref = d / tau if tau > 1e-6 else v
    a = min(gain * (v_ref - v), idm_a)
    return min(max(a, acc_min), acc_max)


def default_q_suggested(
    q_main_per_lane: float,
    capacity: float = params.MERGE_CAPACITY,
    q_min: float = params.Q_SUGGESTED_MIN,
) -> float:
    """q_suggested = max(q_min, capacity - q_main), veh/s: the stand-alone RSU's default (the paper
    gives q_suggested per scenario, not a rule); a harness run passes its scenario's rate."""
    return max(q_min, capacity - q_main_per_lane)
