"""Optimal merge-order search (paper III-B): enumerate, predict with the LQT, score fuel.

* Orders: every interleaving of the M mainline and N ramp vehicles that keeps the order
  inside each lane, C(M+N, N) of them (the paper's P(M+N, N) is a slip). An order is named by
  its pattern, e.g. "mrm" = main, ramp, main.
* Prediction: the finite-horizon LQ tracker (eq. 5-7) of the string in that order, its inputs
  clipped to [Acc_min, Acc_max] (and to -v/dt: a vehicle stops, it does not reverse).
* Score: total eq. 8 fuel of the group over the horizon, sum_k sum_i f(v_ik, u_ik) dt, plus
  (progress_weight > 0) the cruise fuel of the distance the group falls short of driving the
  horizon at v_desired (`progress_penalty`), so that slowing down is not scored as a saving.
* Choice: the cheapest; ties (relative 1e-9) go to the lexicographically smallest pattern with
  'm' < 'r' (mainline first), so the result never depends on float noise or dict order.
* FCFS (the paper's point of comparison): merge the two lanes by ETA to the merge point.

Speed. The Riccati quantities depend only on the origin pattern, dt and the weights, not on
the state or the reference. With the default terminal weight (the DARE value function, see
rsu/lqt.py) the gains are exactly time-invariant, so one (K, F_r, F_w) per pattern is cached
(a few kB) and a decision is one batched forward pass over all orders:
u = clip(-K z + F_r r + F_w v_pred). The cache for (M, N, lead) is filled in one batched
doubling DARE solve. `terminal="q"` (eq. 3 literally) has time-varying gains that would not fit
in memory for every pattern; it runs the exact per-order recursion instead (slow, exact).
"""

from __future__ import annotations

import itertools
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from . import params
from .errors import ParameterError, check_finite
from .fuel import fuel_rate
from .lqt import dare_batched, finite_horizon, simulate
from .string_model import full_model, reduced_model, reduced_state

__all__ = [
    "Weights",
    "SearchConfig",
    "Veh",
    "SearchResult",
    "PatternCache",
    "enumerate_patterns",
    "pattern_order",
    "pattern_weights",
    "gap_reference",
    "eta_to_merge",
    "fcfs_pattern",
    "search",
    "predict_order",
    "rollout_positions",
    "progress_penalty",
]

TIE_RTOL = 1e-9  # relative fuel difference treated as a tie
V_CREEP = 1e-3  # m/s  speed floor of a distance/speed ETA (a stopped vehicle: very late, not infinite)


@dataclass(frozen=True)
class Weights:
    """Diagonal LQ weights per origin. A gap's weight is that of its follower."""

    q_gap_main: float = params.Q_GAP_MAIN  # 1/m^2
    q_gap_ramp: float = params.Q_GAP_RAMP  # 1/m^2
    q_speed_main: float = params.Q_SPEED_MAIN  # 1/(m/s)^2
    q_speed_ramp: float = params.Q_SPEED_RAMP  # 1/(m/s)^2
    r_main: float = params.R_ACCEL_MAIN  # 1/(m/s^2)^2
    r_ramp: float = params.R_ACCEL_RAMP  # 1/(m/s^2)^2

    def validate(self, prefix: str = "weights") -> None:
        for name in ("q_gap_main", "q_gap_ramp", "q_speed_main", "q_speed_ramp"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{prefix}.{name}", "a finite number > 0", v)
        for name in ("r_main", "r_ramp"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{prefix}.{name}", "a finite number > 0 (R must be positive definite)", v)


@dataclass(frozen=True)
class SearchConfig:
    dt: float = params.DT  # s
    horizon_s: float = params.HORIZON_S  # s
    weights: Weights = field(default_factory=Weights)
    v_desired: float = params.V_DESIRED  # m/s
    gap_headway: float = params.GAP_HEADWAY  # s
    gap_ref_margin: float = params.GAP_REF_MARGIN  # -
    acc_min: float = params.ACC_MIN  # m/s^2
    acc_max: float = params.ACC_MAX  # m/s^2
    terminal: str = "dare"  # "dare" | "q"
    a_nominal: float = params.A_NOMINAL  # m/s^2, FCFS ETA of ramp vehicles
    gap_ref_speed: float = 0.0  # m/s, the gap reference uses max(v_i0, this); 0 = the paper's r (ControlConfig deploys v_desired)
    progress_weight: float = 0.0  # -, x cruise fuel per m for the distance short of v_desired x horizon; 0 = fuel only

    @property
    def steps(self) -> int:
        return int(round(self.horizon_s / self.dt))

    def validate(self, prefix: str = "") -> None:
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ParameterError(prefix + "dt", "a step > 0 s", self.dt)
        if not (math.isfinite(self.horizon_s) and self.horizon_s >= self.dt):
            raise ParameterError(prefix + "horizon_s", f"a horizon >= one step ({self.dt:g} s)", self.horizon_s)
        self.weights.validate(prefix + "weights")
        if not (self.acc_min < 0 < self.acc_max):
            raise ParameterError(prefix + "acc_min/acc_max", "acc_min < 0 < acc_max", (self.acc_min, self.acc_max))
        if not self.v_desired > 0:
            raise ParameterError(prefix + "v_desired", "a speed > 0 m/s", self.v_desired)
        if not self.gap_headway > 0:
            raise ParameterError(prefix + "gap_headway", "a time headway > 0 s", self.gap_headway)
        if not 0 <= self.gap_ref_margin <= 1:
            raise ParameterError(prefix + "gap_ref_margin", "a fraction in [0, 1]", self.gap_ref_margin)
        if self.terminal not in ("dare", "q"):
            raise ParameterError(prefix + "terminal", "one of dare|q", self.terminal)
        if not (math.isfinite(self.progress_weight) and self.progress_weight >= 0):
            raise ParameterError(prefix + "progress_weight", "a weight >= 0", self.progress_weight)
        if not (math.isfinite(self.gap_ref_speed) and self.gap_ref_speed >= 0):
            raise ParameterError(prefix + "gap_ref_speed", "a speed >= 0 m/s", self.gap_ref_speed)


@dataclass(frozen=True)
class Veh:
    """One vehicle as the search sees it (s: path coordinate, 0 at the merge point)."""

    vid: str
    origin: str  # "main" | "ramp"
    s: float  # m
    v: float  # m/s
    length: float = params.VEHICLE_LENGTH  # m
    v0: float | None = None  # m/s, speed defining Gap_min (default: v)

    @property
    def v_gap(self) -> float:
        return self.v if self.v0 is None else self.v0


@dataclass
class SearchResult:
    patterns: list[str]
    orders: list[tuple[str, ...]]
    fuel_ml: np.ndarray  # per pattern, eq. 8 fuel over the horizon, mL
    score_ml: np.ndarray  # per pattern, what the choice minimises: fuel_ml (+ progress_penalty)
    chosen: int
    policy: str
    lead: bool
    elapsed_s: float
    cache_hit: bool
    allowed: np.ndarray | None = None  # per pattern: may be chosen (None: all)

    @property
    def order(self) -> tuple[str, ...]:
        return self.orders[self.chosen]

    @property
    def pattern(self) -> str:
        return self.patterns[self.chosen]


def enumerate_patterns(n_main: int, n_ramp: int) -> list[str]:
    """All C(M+N, N) lane-order-preserving interleavings, sorted ('m' < 'r')."""
    total = n_main + n_ramp
    pats = []
    for pos in itertools.combinations(range(total), n_ramp):
        chars = ["m"] * total
        for p in pos:
            chars[p] = "r"
        pats.append("".join(chars))
    pats.sort()
    return pats


def pattern_order(pattern: str) -> np.ndarray:
    """Vehicle indices in merge order; mainline vehicles are 0..M-1, ramp vehicles M..M+N-1."""
    n_main = pattern.count("m")
    im, ir = 0, n_main
    out = np.empty(len(pattern), dtype=np.int64)
    for k, c in enumerate(pattern):
        if c == "m":
            out[k] = im
            im += 1
        else:
            out[k] = ir
            ir += 1
    return out


def pattern_weights(pattern: str, lead: bool, w: Weights) -> tuple[np.ndarray, np.ndarray]:
    """diag(Q) over (gaps, speeds) and diag(R) for one pattern; a gap carries its follower's weight."""
    qg = {"m": w.q_gap_main, "r": w.q_gap_ramp}
    qv = {"m": w.q_speed_main, "r": w.q_speed_ramp}
    rr = {"m": w.r_main, "r": w.r_ramp}
    followers = pattern if lead else pattern[1:]
    q = [qg[c] for c in followers] + [qv[c] for c in pattern]
    return np.array(q, dtype=float), np.array([rr[c] for c in pattern], dtype=float)


def gap_reference(v_gap: np.ndarray, cfg: SearchConfig) -> np.ndarray:
    """Gap reference (1 + margin) x headway x max(v_i0, gap_ref_speed) (follower's v_i0).

    With gap_ref_speed = 0 this is (1 + margin) x Gap_min. A floor at the merge speed keeps
    the slots a slow ramp vehicle (small v_i0) needs at the merge speed, where its gaps are
    judged by the vehicles around it (and by the lane changer that executes the merge).
    """
    v = np.maximum(np.asarray(v_gap, dtype=float), cfg.gap_ref_speed)
    return (1.0 + cfg.gap_ref_margin) * cfg.gap_headway * v


@dataclass
class _SizeGains:
    patterns: list[str]
    order_idx: np.ndarray  # (O, n)
    K: np.ndarray  # (O, n, m)
    Fr: np.ndarray  # (O, n, m)
    Fw: np.ndarray  # (O, n)
    KxT: np.ndarray = None  # (O, 2n, n): (K T)' with T = C of eq. 2, for the batched product

    def subset(self, patterns: Sequence[str]) -> _SizeGains:
        """The gains of these patterns only (in this order)."""
        at = {p: i for i, p in enumerate(self.patterns)}
        sel = [at[p] for p in patterns]
        return _SizeGains(list(patterns), self.order_idx[sel], self.K[sel], self.Fr[sel], self.Fw[sel], self.KxT[sel])

    def __post_init__(self) -> None:
        if self.KxT is None:
            n = self.K.shape[1]
            lead = self.K.shape[2] == 2 * n
            T = full_model(n, 1.0, lead).C  # C does not depend on dt
            self.KxT = np.ascontiguousarray(np.swapaxes(self.K @ T, 1, 2))


class PatternCache:
    """LRU cache of converged gains per (M, N, lead, config); pure memoisation."""

    def __init__(self, max_entries: int = 64) -> None:
        self.max_entries = max_entries
        self._d: OrderedDict[tuple, _SizeGains] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, n_main: int, n_ramp: int, lead: bool, cfg: SearchConfig) -> tuple[_SizeGains, bool]:
        key = (n_main, n_ramp, lead, cfg.dt, cfg.weights)
        got = self._d.get(key)
        if got is not None:
            self._d.move_to_end(key)
            self.hits += 1
            return got, True
        self.misses += 1
        got = _build_size(n_main, n_ramp, lead, cfg)
        self._d[key] = got
        while len(self._d) > self.max_entries:
            self._d.popitem(last=False)
        return got, False

    def __len__(self) -> int:
        return len(self._d)

    def nbytes(self) -> int:
        return sum(g.K.nbytes + g.KxT.nbytes + g.Fr.nbytes + g.Fw.nbytes for g in self._d.values())


def _build_size(n_main: int, n_ramp: int, lead: bool, cfg: SearchConfig) -> _SizeGains:
    pats = enumerate_patterns(n_main, n_ramp)
    n = n_main + n_ramp
    mdl = reduced_model(n, cfg.dt, lead)
    m = mdl.m
    O = len(pats)
    qd = np.empty((O, m))
    rd = np.empty((O, n))
    for o, p in enumerate(pats):
        qd[o], rd[o] = pattern_weights(p, lead, cfg.weights)
    Q = qd[:, :, None] * np.eye(m)
    R = rd[:, :, None] * np.eye(n)
    P = dare_batched(mdl.A, mdl.B, Q, R)
    A, B = mdl.A, mdl.B
    PB = P @ B  # (O, m, n)
    G = R + B.T @ PB  # (O, n, n)
    BtP = np.swapaxes(PB, 1, 2)  # (O, n, m)
    Ginv = np.linalg.inv(G)
    Kv = Ginv @ B.T  # (O, n, m): G^-1 B'
    K = Ginv @ (BtP @ A)
    Acl = A - B @ K  # (O, m, m)
    Mt = np.linalg.inv(np.eye(m) - np.swapaxes(Acl, 1, 2))  # (I - Acl')^-1
    KvM = Kv @ Mt
    Fr = KvM * qd[:, None, :]  # Kv M Q with Q diagonal
    Pw = P @ mdl.w_unit  # (O, m)
    AclT_Pw = np.einsum("oji,oj->oi", Acl, Pw)
    Fw = -(np.einsum("onm,om->on", KvM, AclT_Pw) + np.einsum("onm,om->on", Kv, Pw))
    idx = np.stack([pattern_order(p) for p in pats])
    return _SizeGains(patterns=pats, order_idx=idx, K=K, Fr=Fr, Fw=Fw)


def eta_to_merge(s: float, v: float, v_target: float, a_nom: float) -> float:
    """Kinematic ETA to s = 0: accelerate at a_nom up to v_target (or cruise), seconds."""
    d = -s
    if d <= 0:
        return d / max(v, V_CREEP)
    v = max(v, 0.0)
    if v >= v_target:
        return d / max(v, V_CREEP)
    d_acc = (v_target * v_target - v * v) / (2.0 * a_nom)
    if d_acc >= d:
        return (-v + math.sqrt(v * v + 2.0 * a_nom * d)) / a_nom
    return (v_target - v) / a_nom + (d - d_acc) / v_target


def fcfs_pattern(main: Sequence[Veh], ramp: Sequence[Veh], cfg: SearchConfig) -> str:
    """First come, first served by ETA, merging the two lane queues (ties: mainline first)."""
    em = [eta_to_merge(x.s, x.v, cfg.v_desired, cfg.a_nominal) for x in main]
    er = [eta_to_merge(x.s, x.v, cfg.v_desired, cfg.a_nominal) for x in ramp]
    i = j = 0
    out = []
    while i < len(em) or j < len(er):
        if j >= len(er) or (i < len(em) and em[i] <= er[j]):
            out.append("m")
            i += 1
        else:
            out.append("r")
            j += 1
    return "".join(out)


def _check_group(main: Sequence[Veh], ramp: Sequence[Veh], pred: Veh | None) -> None:
    if len(main) + len(ramp) == 0:
        raise ParameterError("group", "at least one vehicle", 0)
    for x in list(main) + list(ramp) + ([pred] if pred else []):
        check_finite(f"vehicle {x.vid} state (s, v, length)", [x.s, x.v, x.length, x.v_gap])
        if x.length < 0:
            raise ParameterError(f"vehicle {x.vid} length", "a length >= 0 m", x.length)
    for lane, xs in (("main", main), ("ramp", ramp)):
        for a, b in zip(xs, xs[1:]):
            if b.s > a.s:
                raise ParameterError(f"{lane} vehicles", "listed downstream first (s decreasing)", (a.vid, b.vid))


def _vehicle_arrays(main: Sequence[Veh], ramp: Sequence[Veh]) -> dict[str, np.ndarray]:
    allv = list(main) + list(ramp)
    return {
        "s": np.array([x.s for x in allv], dtype=float),
        "v": np.array([x.v for x in allv], dtype=float),
        "L": np.array([x.length for x in allv], dtype=float),
        "v0": np.array([x.v_gap for x in allv], dtype=float),
    }


def _initial_and_reference(
    idx: np.ndarray, arr: dict[str, np.ndarray], pred: Veh | None, cfg: SearchConfig
) -> tuple[np.ndarray, np.ndarray]:
    """z0 and r for every order (rows of idx)."""
    P0 = arr["s"][idx]
    V0 = arr["v"][idx]
    L0 = arr["L"][idx]
    z0 = reduced_state(P0, V0, L0, None if pred is None else pred.s, 0.0 if pred is None else pred.length)
    gref = gap_reference(arr["v0"][idx], cfg)
    parts = [gref if pred is not None else gref[:, 1:], np.full(V0.shape, cfg.v_desired)]
    return z0, np.concatenate(parts, axis=1)


def _forward_batch(
    gains: _SizeGains,
    idx: np.ndarray,
    arr: dict[str, np.ndarray],
    r: np.ndarray,
    pred: Veh | None,
    cfg: SearchConfig,
    record: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Clipped closed-loop prediction of every order at once; returns fuel (mL) per order and the
    sum of the vehicles' final positions (m) per order (progress_penalty's input).
    `record` (K'+1, n, O), K' <= steps, if given, receives the positions of the first K' steps,
    and the pass stops there (the fuel returned is then that of K' steps).

    Same arithmetic as lqt.simulate on the reduced model + fuel.fuel_rate, rearranged for
    speed: the law u = ff - K z is applied in full coordinates, z = T x + d_k (T and d_k from
    eq. 2, d_k holding the lengths and the constant-speed predecessor), so the state is
    (positions, speeds) stored as contiguous rows of all orders, the exact ZOH update needs
    no slicing, and fuel terms are accumulated elementwise (summed once at the end).
    """
    dt = cfg.dt
    h2 = 0.5 * dt * dt
    lead = pred is not None
    n = idx.shape[1]
    O = idx.shape[0]
    v_pred = 0.0 if pred is None else float(pred.v)
    ff = np.einsum("onm,om->on", gains.Fr, r) + gains.Fw * v_pred
    # d_0 per order: lead offset p_pred - L_pred, then minus each leader's length, 0 for speeds
    L = arr["L"][idx]
    d0 = np.zeros((O, gains.K.shape[2]))
    off = 1 if lead else 0
    if lead:
        d0[:, 0] = pred.s - pred.length
    d0[:, off : off + n - 1] = -L[:, :-1]
    c = ff - np.einsum("onm,om->on", gains.K, d0)  # u = c_k - Kx x
    if lead:  # d_k[0] grows by v_pred dt per step
        dc = np.ascontiguousarray((gains.K[:, :, 0] * (v_pred * dt)).T)
    c = np.ascontiguousarray(c.T)  # (n, O)
    KxT = gains.KxT  # (O, 2n, n)
    X = np.empty((2 * n, O))
    X[:n] = arr["s"][idx].T
    X[n:] = arr["v"][idx].T
    p = X[:n]
    v = X[n:]
    U = np.empty((n, O))
    X3 = X.T[:, None, :]
    U3 = U.T[:, None, :]
    lo = np.empty((n, O))
    t1 = np.empty((n, O))
    t2 = np.empty((n, O))
    acc = np.zeros((n, O))
    inv_dt = 1.0 / dt
    v_floor = -cfg.acc_min * dt  # above this speed, -v/dt < acc_min: the stop bound is inactive
    n_rec = 0 if record is None else record.shape[0]
    if n_rec:
        record[0] = p
    for k in range(n_rec - 1 if n_rec else cfg.steps):
        np.matmul(X3, KxT, out=U3)
        np.subtract(c, U, out=U)
        if v.min() < v_floor:
            np.multiply(v, -inv_dt, out=lo)
            np.maximum(lo, cfg.acc_min, out=lo)
            np.clip(U, lo, cfg.acc_max, out=U)
        else:
            np.clip(U, cfg.acc_min, cfg.acc_max, out=U)
        # eq. 8 at (v_k, u_k), Horner form; b0 is added once at the end
        np.multiply(v, params.FUEL_B3, out=t1)
        t1 += params.FUEL_B2
        t1 *= v
        t1 += params.FUEL_B1
        t1 *= v
        acc += t1
        np.multiply(v, params.FUEL_C2, out=t2)
        t2 += params.FUEL_C1
        t2 *= v
        t2 += params.FUEL_C0
        np.maximum(U, 0.0, out=t1)
        t2 *= t1
        acc += t2
        # exact ZOH: p += v dt + u dt^2/2, v += u dt
        np.multiply(v, dt, out=t1)
        p += t1
        np.multiply(U, h2, out=t1)
        p += t1
        np.multiply(U, dt, out=t1)
        v += t1
        if lead:
            c -= dc
        if k + 1 < n_rec:
            record[k + 1] = p
    fuel = (acc.sum(axis=0) + params.FUEL_B0 * n * (n_rec - 1 if n_rec else cfg.steps)) * dt
    return fuel, p.sum(axis=0)


def _exact_q_terminal(
    pats: list[str], z0: np.ndarray, r: np.ndarray, v_pred: float, n: int, lead: bool, cfg: SearchConfig
) -> tuple[np.ndarray, np.ndarray]:
    """terminal='q': per-order time-varying recursion (eq. 5-7 with S_N = Q), exact but slow."""
    mdl = reduced_model(n, cfg.dt, lead)
    w = mdl.w_unit * v_pred
    fuel = np.empty(len(pats))
    dist = np.empty(len(pats))
    vidx = np.arange(mdl.n_gaps, mdl.m)
    for o, p in enumerate(pats):
        qd, rd = pattern_weights(p, lead, cfg.weights)
        Q = np.diag(qd)
        q = qd * r[o]
        sol = finite_horizon(mdl.A, mdl.B, np.diag(rd), cfg.steps, Q, q, Q, q, w)
        X, U = simulate(mdl.A, mdl.B, sol.K, sol.ff, z0[o], w, cfg.acc_min, cfg.acc_max, vidx, cfg.dt)
        fuel[o] = float(np.sum(fuel_rate(X[:-1, vidx], U)) * cfg.dt)
        dist[o] = float(np.sum(X[:-1, vidx]) * cfg.dt + 0.5 * np.sum(U) * cfg.dt * cfg.dt)
    return fuel, dist


def progress_penalty(dist: np.ndarray, n: int, cfg: SearchConfig) -> np.ndarray:
    """Fuel (mL) the group would still burn, cruising at v_desired, to cover the distance it falls
    short of n x v_desired x horizon, times cfg.progress_weight.

    Eq. 8 integrated over a fixed horizon is smallest for the order that slows the group most
    (fuel per second falls with speed): an order that stops mainline vehicles behind a ramp queue
    "saves" fuel by not driving. The penalty scores every order at equal progress instead.
    """
    per_m = float(fuel_rate(np.array(cfg.v_desired), np.array(0.0))) / cfg.v_desired  # mL/m
    return cfg.progress_weight * per_m * (n * cfg.v_desired * cfg.horizon_s - np.asarray(dist))


def search(
    main: Sequence[Veh],
    ramp: Sequence[Veh],
    pred: Veh | None,
    cfg: SearchConfig,
    cache: PatternCache | None = None,
    policy: str = "optimal",
    main_tail: bool = False,
) -> SearchResult:
    """Score every order (policy 'optimal') or the FCFS order only (policy 'fcfs').

    main_tail (optimal policy, M >= 1): only orders whose last vehicle is a mainline one may
    be chosen (all are still scored and reported): the controller asks for it when
    uncontrolled mainline vehicles follow the group in the merge lane, which would otherwise
    close the slots behind the group's last mainline vehicle that ramp vehicles are planned into.
    """
    t0 = time.perf_counter()
    _check_group(main, ramp, pred)
    if policy not in ("optimal", "fcfs"):
        raise ParameterError("policy", "one of optimal|fcfs", policy)
    M, N = len(main), len(ramp)
    n = M + N
    lead = pred is not None
    arr = _vehicle_arrays(main, ramp)
    v_pred = 0.0 if pred is None else float(pred.v)
    hit = False
    if policy == "fcfs":
        pats = [fcfs_pattern(main, ramp, cfg)]
        idx = pattern_order(pats[0])[None, :]
        gains = None
    else:
        if cfg.terminal == "dare":
            cache = cache if cache is not None else PatternCache()
            gains, hit = cache.get(M, N, lead, cfg)
            pats, idx = gains.patterns, gains.order_idx
        else:
            pats = enumerate_patterns(M, N)
            idx = np.stack([pattern_order(p) for p in pats])
            gains = None
    z0, r = _initial_and_reference(idx, arr, pred, cfg)
    if cfg.terminal == "q":
        fuel, dist = _exact_q_terminal(pats, z0, r, v_pred, n, lead, cfg)
    else:
        if gains is None:  # fcfs with the DARE terminal: one pattern
            gains = _gather_one(pats[0], lead, cfg, cache)
        fuel, s_end = _forward_batch(gains, idx, arr, r, pred, cfg)
        dist = s_end - float(np.sum(arr["s"]))
    score = fuel + progress_penalty(dist, n, cfg) if cfg.progress_weight > 0 else fuel
    allowed = None
    if main_tail and policy == "optimal" and M >= 1:
        allowed = np.array([p.endswith("m") for p in pats])
    cand = score if allowed is None else np.where(allowed, score, np.inf)
    best = float(np.min(cand))
    chosen = int(np.flatnonzero(cand <= best + TIE_RTOL * abs(best))[0])
    vids = [x.vid for x in list(main) + list(ramp)]
    orders = [tuple(vids[i] for i in row) for row in idx]
    return SearchResult(
        patterns=list(pats),
        orders=orders,
        fuel_ml=fuel,
        score_ml=score,
        chosen=chosen,
        policy=policy,
        lead=lead,
        elapsed_s=time.perf_counter() - t0,
        cache_hit=hit,
        allowed=allowed,
    )


def _gather_one(pattern: str, lead: bool, cfg: SearchConfig, cache: PatternCache | None) -> _SizeGains:
    M, N = pattern.count("m"), pattern.count("r")
    if cache is not None:
        return cache.get(M, N, lead, cfg)[0].subset([pattern])
    return _build_one(pattern, lead, cfg)


def _build_one(pattern: str, lead: bool, cfg: SearchConfig) -> _SizeGains:
    from .lqt import steady_state

    n = len(pattern)
    mdl = reduced_model(n, cfg.dt, lead)
    qd, rd = pattern_weights(pattern, lead, cfg.weights)
    Q, R = np.diag(qd), np.diag(rd)
    P, K, G = steady_state(mdl.A, mdl.B, Q, R)
    Acl = mdl.A - mdl.B @ K
    Mt = np.linalg.inv(np.eye(mdl.m) - Acl.T)
    Kv = np.linalg.solve(G, mdl.B.T)
    Fr = (Kv @ Mt) * qd[None, :]
    Pw = P @ mdl.w_unit
    Fw = -(Kv @ Mt @ (Acl.T @ Pw) + Kv @ Pw)
    return _SizeGains([pattern], pattern_order(pattern)[None, :], K[None], Fr[None], Fw[None])


def rollout_positions(
    patterns: Sequence[str],
    main: Sequence[Veh],
    ramp: Sequence[Veh],
    pred: Veh | None,
    cfg: SearchConfig,
    steps: int,
    cache: PatternCache | None = None,
) -> np.ndarray:
    """Positions (steps+1, n, O) in merge order of the given orders' predictions, as `search`
    scores them (one batched pass; terminal='q': predict_order per order)."""
    steps = min(steps, cfg.steps)
    n = len(main) + len(ramp)
    out = np.empty((steps + 1, n, len(patterns)))
    if cfg.terminal != "dare":
        for o, pat in enumerate(patterns):
            out[:, :, o] = predict_order(pat, main, ramp, pred, cfg)["s"][: steps + 1]
        return out
    size = (cache if cache is not None else PatternCache()).get(len(main), len(ramp), pred is not None, cfg)[0]
    gains = size.subset(patterns)
    arr = _vehicle_arrays(main, ramp)
    _, r = _initial_and_reference(gains.order_idx, arr, pred, cfg)
    _forward_batch(gains, gains.order_idx, arr, r, pred, cfg, record=out)
    return out


def predict_order(
    pattern: str,
    main: Sequence[Veh],
    ramp: Sequence[Veh],
    pred: Veh | None,
    cfg: SearchConfig,
    cache: PatternCache | None = None,
) -> dict[str, np.ndarray]:
    """Predicted trajectory of one order: t (N+1,), s, v (N+1, n), u (N, n), fuel_ml, score_ml, in merge order."""
    n = len(pattern)
    lead = pred is not None
    arr = _vehicle_arrays(main, ramp)
    idx = pattern_order(pattern)
    z0, r = _initial_and_reference(idx[None, :], arr, pred, cfg)
    mdl = reduced_model(n, cfg.dt, lead)
    v_pred = 0.0 if pred is None else float(pred.v)
    w = mdl.w_unit * v_pred
    vidx = np.arange(mdl.n_gaps, mdl.m)
    if cfg.terminal == "dare":
        g = _gather_one(pattern, lead, cfg, cache)
        ff = g.Fr[0] @ r[0] + g.Fw[0] * v_pred
        X, U = simulate(mdl.A, mdl.B, g.K[0], np.broadcast_to(ff, (cfg.steps, n)), z0[0], w, cfg.acc_min, cfg.acc_max, vidx, cfg.dt)
    else:
        qd, rd = pattern_weights(pattern, lead, cfg.weights)
        Q = np.diag(qd)
        q = qd * r[0]
        sol = finite_horizon(mdl.A, mdl.B, np.diag(rd), cfg.steps, Q, q, Q, q, w)
        X, U = simulate(mdl.A, mdl.B, sol.K, sol.ff, z0[0], w, cfg.acc_min, cfg.acc_max, vidx, cfg.dt)
    V = X[:, vidx]
    s = np.empty_like(V)
    s[0] = arr["s"][idx]
    for k in range(cfg.steps):
        s[k + 1] = s[k] + V[k] * cfg.dt + 0.5 * U[k] * cfg.dt * cfg.dt
    t = np.arange(cfg.steps + 1) * cfg.dt
    fuel = float(np.sum(fuel_rate(V[:-1], U)) * cfg.dt)
    score = fuel + float(progress_penalty(np.sum(s[-1] - s[0]), n, cfg)) if cfg.progress_weight > 0 else fuel
    return {"t": t, "s": s, "v": V, "u": U, "fuel_ml": np.array(fuel), "score_ml": np.array(score)}
