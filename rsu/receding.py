"""Vehicle-level motion control (paper III-C): receding-horizon LQ tracker of one group.

Nominal law. The converged gains of the finite-horizon tracker, from scipy's DARE, with the
matching steady-state feed-forward (rsu/lqt.py); Q and R are those of the merge-order
prediction, so the executed motion is the predicted one (the prediction uses the DARE value
function as terminal weight, and the merge-order search scores the predecessor only within the
lead range, as here) until a re-solve, the safety filter or the world departs from it. The
current state is used at every step:
u = clip(-K z + F_r r + F_w v_pred) with z = (gaps, speeds) in merge order.

Constraints, checked on the predicted closed loop over `check_horizon_s` (eq. 3):
* |u| within [Acc_min, Acc_max] (and no reversing), by clipping;
* same-lane pairs (consecutive vehicles of one origin, and the predecessor when it shares
  the first vehicle's lane): gap >= Gap_min at every step;
* cross-lane pairs (consecutive in merge order, different origins): gap >= Gap_min once the
  ramp vehicle of the pair is at s >= `cross_enforce_s` (0 = the start of the merging area):
  from there it may change into the merge lane at any step, and the pair is then same-lane
  whether or not its mainline vehicle has reached the merging area yet.
Gap_min = headway x v_i0 (the follower's speed when its control began: at group formation, or when
the inflow hold of a held ramp leader began), bumper to bumper.

Re-solve when the prediction violates a constraint ("enlarge the current time window until
the constraints are satisfied"): for windows W = w0, 2 w0, ... up to `window_max_s`, solve
the finite-horizon tracker over W steps (same Q, R, DARE terminal) with quadratic penalties
added at the violated (pair, step) entries (escalated x10 while they persist) and input
weights raised where the bounds clip; the plan is then checked over the whole check horizon
(the nominal law after W). The first W whose plan satisfies everything is used (its
time-varying gains, with state feedback, until it expires or the state leaves the plan). If
no window up to the limit does, an `Unsatisfiable` event says so and the least-violating plan
is used. A constraint already violated now is reported as a `ConstraintViolation`; it is
then only required not to get worse until it is met again.

The check runs on the first step, every `check_period_s`, when the state departs from the
last prediction, and when the group or its predecessor changes; in between a step is one
matrix-vector product.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import params
from ._kernels import clipped_closed_loop
from .lqt import finite_horizon, steady_feedforward, steady_state
from .merge_order import SearchConfig, gap_reference, pattern_weights
from .string_model import full_model, reduced_model

LEAD_RANGE_HYSTERESIS = 1.2  # -  a predecessor in the cost leaves it only beyond 1.2 x the entry range
PENALTY_GROWTH = 10.0  # -      a pair's constraint penalty weight grows x10 per window that still violates
PENALTY_PAD_S = 0.5  # s        penalise this long around a violation: no whack-a-mole between steps
R_GROWTH = 4.0  # -             input weight growth at steps whose command the clip still cuts

__all__ = [
    "Member",
    "Pred",
    "TrackerConfig",
    "GroupTracker",
    "Violation",
    "ConstraintViolation",
    "Resolved",
    "Unsatisfiable",
    "find_violations",
    "lead_in_range",
]


@dataclass(frozen=True)
class Member:
    vid: str
    origin: str  # "main" | "ramp"
    length: float = params.VEHICLE_LENGTH  # m
    v0: float = params.V_DESIRED  # m/s, speed that defines the member's Gap_min


@dataclass(frozen=True)
class Pred:
    """Exogenous predecessor of the group's first vehicle, predicted at constant speed."""

    vid: str
    origin: str
    s: float
    v: float
    length: float = params.VEHICLE_LENGTH


@dataclass(frozen=True)
class TrackerConfig:
    search: SearchConfig = field(default_factory=SearchConfig)
    cross_enforce_s: float = 0.0  # m   cross-lane Gap_min holds once the pair's ramp vehicle is here
    check_horizon_s: float = 12.0  # s  prediction checked for constraints
    check_period_s: float = 1.0  # s    re-check at least this often
    check_dev_s_m: float = 0.5  # m     re-check when a position leaves the prediction by more
    check_dev_v: float = 0.3  # m/s     ... or a speed
    window_min_s: float = 2.0  # s      first re-solve window
    window_max_s: float = 20.0  # s     largest window tried before reporting Unsatisfiable
    penalty_iters: int = 6  # -         penalty escalations per window
    penalty_weight: float = 1.0  # 1/m^2 first penalty weight on a violated gap
    penalty_target_m: float = 0.5  # m  a penalised gap is pulled to Gap_min + this
    lead_range_s: float = 5.0  # s      the predecessor enters the LQ when its gap to the group
    #                                     front is below Gap_ref + lead_range_s x v_desired
    gap_tol_m: float = 1e-6  # m        numerical tolerance of the gap check


@dataclass(frozen=True)
class Violation:
    leader: str
    follower: str
    kind: str  # "same_lane" | "cross_lane" | "predecessor"
    k: int  # step of the prediction (0 = now)
    gap_m: float
    gap_min_m: float


@dataclass(frozen=True)
class ConstraintViolation:
    """A Gap_min constraint violated now (measured), not only predicted."""

    t: float
    group_id: int
    leader: str
    follower: str
    kind: str
    gap_m: float
    gap_min_m: float


@dataclass(frozen=True)
class Resolved:
    """A predicted violation fixed by re-solving over an enlarged window."""

    t: float
    group_id: int
    window_s: float
    iterations: int
    first_violation: Violation


@dataclass(frozen=True)
class Unsatisfiable:
    """No window up to window_max_s satisfies the constraints; the least-violating plan runs."""

    t: float
    group_id: int
    window_max_s: float
    worst: Violation
    n_violations: int


def lead_in_range(gap_m: float, v0_front: float, cfg: TrackerConfig, on: bool = False) -> bool:
    """Whether the predecessor enters the LQ cost: its bumper-to-bumper gap to the group's front is
    below Gap_ref(v0_front) + lead_range_s x v_desired (x LEAD_RANGE_HYSTERESIS while it is in). The
    merge-order search applies the same rule, so that the plan it scores is the one the tracker drives."""
    sc = cfg.search
    rng = gap_reference(v0_front, sc) + cfg.lead_range_s * sc.v_desired
    return gap_m < (LEAD_RANGE_HYSTERESIS * rng if on else rng)


def _pairs(members: list[Member], pred: Pred | None) -> list[tuple[int, int, str]]:
    """(leader index, follower index, kind); index -1 is the predecessor."""
    out = []
    for origin in ("main", "ramp"):
        idx = [i for i, m in enumerate(members) if m.origin == origin]
        out.extend((a, b, "same_lane") for a, b in zip(idx, idx[1:]))
    for i in range(1, len(members)):
        if members[i - 1].origin != members[i].origin:
            out.append((i - 1, i, "cross_lane"))
    if pred is not None:
        # eq. (3) pairs neighbours in merge order: the predecessor leads members[0] only. Before the
        # merge, its own-lane follower (when members[0] is of the other lane) is kept off it by the
        # safety filter, which watches each member's nearest same-lane leader; as a tracker constraint
        # too, that pair made Scenario 2 less safe (README, "RSU decision time").
        out.append((-1, 0, "same_lane" if pred.origin == members[0].origin else "predecessor"))
    return out


def _ramp_side(sa, sb, members: list[Member], pred: Pred | None, a: int, b: int):
    """Position(s) of the ramp-origin vehicle of a cross-lane pair (leader a, follower b)."""
    origin_a = pred.origin if a == -1 else members[a].origin
    return sa if origin_a == "ramp" else sb


def find_violations(
    S: np.ndarray,
    members: list[Member],
    pred: Pred | None,
    pred_s: np.ndarray | None,
    cfg: TrackerConfig,
) -> list[Violation]:
    """Gap_min violations of a predicted trajectory S (K+1, n) in merge order, pair by pair (in
    _pairs order), each pair's steps ascending.

    A pair violated at k = 0 only has to not get worse (it is reported separately).
    """
    found = _violation_mask(S, members, pred, pred_s, cfg)
    if found is None:
        return []
    pairs, gap, gmin, bad = found
    p_bad, k_bad = np.nonzero(bad.T)
    out = []
    for p, k in zip(p_bad.tolist(), (k_bad + 1).tolist()):
        a, b, kind = pairs[p]
        out.append(Violation(pred.vid if a == -1 else members[a].vid, members[b].vid, kind, k, float(gap[k, p]),
                             float(gmin[p])))
    return out


def keeps_gap_min(
    S: np.ndarray, members: list[Member], pred: Pred | None, pred_s: np.ndarray | None, cfg: TrackerConfig
) -> bool:
    """No violation in S (find_violations without building them)."""
    found = _violation_mask(S, members, pred, pred_s, cfg)
    return found is None or not found[3].any()


def _violation_mask(S, members, pred, pred_s, cfg):
    """(pairs, gap (K+1, P), Gap_min (P,), violated (K, P) at steps 1..K), or None without pairs."""
    pairs = [(a, b, kind) for a, b, kind in _pairs(members, pred) if a != -1 or pred_s is not None]
    if not pairs:
        return None
    n = S.shape[1]
    a_col = np.array([n if a == -1 else a for a, _, _ in pairs])  # column n: the predecessor
    b_col = np.array([b for _, b, _ in pairs])
    SA = (np.column_stack([S, pred_s]) if pred_s is not None else S)[:, a_col]
    SB = S[:, b_col]
    length = np.array([m.length for m in members] + [pred.length if pred is not None else 0.0])
    gap = SA - SB - length[a_col]
    gmin = cfg.search.gap_headway * np.array([members[b].v0 for b in b_col])
    same = np.array([kind == "same_lane" for _, _, kind in pairs])
    ramp_leads = np.array([(pred.origin if a == -1 else members[a].origin) == "ramp" for a, _, _ in pairs])
    active = same | (np.where(ramp_leads, SA, SB) >= cfg.cross_enforce_s)
    need = np.tile(gmin, (gap.shape[0], 1))
    now = active[0] & (gap[0] < gmin)
    need[:, now] = np.minimum(gmin, gap[0])[now]
    return pairs, gap, gmin, active[1:] & (gap[1:] < need[1:] - cfg.gap_tol_m)


@dataclass
class _Nominal:
    lead: bool
    K: np.ndarray  # (n, m) reduced
    Kx: np.ndarray  # (n, 2n) full: K T
    Fr: np.ndarray
    Fw: np.ndarray
    P: np.ndarray
    G: np.ndarray
    Q: np.ndarray
    R: np.ndarray


@dataclass
class _Plan:
    t0: float
    K: np.ndarray  # (W, n, 2n)
    ff: np.ndarray  # (W, n)


class GroupTracker:
    """Receding-horizon LQT of one group in its chosen merge order."""

    def __init__(self, group_id: int, members: list[Member], cfg: TrackerConfig) -> None:
        self.group_id = group_id
        self.cfg = cfg
        self.members = list(members)
        self._nominal: dict[bool, _Nominal] = {}
        self._plan: _Plan | None = None
        self._pred_traj: tuple[float, np.ndarray, np.ndarray] | None = None
        self._last_check_t = -math.inf
        self._lead_on = False
        self._pred_vid: str | None = None
        self.resolves = 0
        self.unsatisfiable = 0
        self.checks = 0
        self.violation_steps = 0
        self._violating: set[tuple[str, str]] = set()

    # -- membership ------------------------------------------------------------------------
    def drop(self, vid: str) -> None:
        self.members = [m for m in self.members if m.vid != vid]
        self._nominal.clear()
        self._plan = None
        self._last_check_t = -math.inf

    @property
    def pattern(self) -> str:
        return "".join("m" if m.origin == "main" else "r" for m in self.members)

    # -- gains -----------------------------------------------------------------------------
    def _gains(self, lead: bool) -> _Nominal:
        got = self._nominal.get(lead)
        if got is None:
            sc = self.cfg.search
            n = len(self.members)
            mdl = reduced_model(n, sc.dt, lead)
            qd, rd = pattern_weights(self.pattern, lead, sc.weights)
            Q, R = np.diag(qd), np.diag(rd)
            P, K, G = steady_state(mdl.A, mdl.B, Q, R)
            Acl = mdl.A - mdl.B @ K
            Mt = np.linalg.inv(np.eye(mdl.m) - Acl.T)
            Kv = np.linalg.solve(G, mdl.B.T)
            Fr = (Kv @ Mt) * qd[None, :]
            Pw = P @ mdl.w_unit
            Fw = -(Kv @ Mt @ (Acl.T @ Pw) + Kv @ Pw)
            T = full_model(n, sc.dt, lead).C
            got = _Nominal(lead, K, K @ T, Fr, Fw, P, G, Q, R)
            self._nominal[lead] = got
        return got

    def _reference(self, lead: bool) -> np.ndarray:
        sc = self.cfg.search
        v0 = np.array([m.v0 for m in self.members])
        g = gap_reference(v0, sc)
        return np.concatenate([g if lead else g[1:], np.full(len(self.members), sc.v_desired)])

    def _offset(self, lead: bool, pred: Pred | None, k: np.ndarray | int = 0) -> np.ndarray:
        """d_k of z = T x + d_k for steps k (array -> (len(k), m))."""
        L = np.array([m.length for m in self.members])
        n = len(self.members)
        ks = np.atleast_1d(np.asarray(k, dtype=float))
        parts = []
        if lead:
            parts.append((pred.s - pred.length + pred.v * self.cfg.search.dt * ks)[:, None])
        parts.append(np.broadcast_to(-L[:-1], (ks.size, n - 1)))
        parts.append(np.zeros((ks.size, n)))
        d = np.concatenate(parts, axis=1)
        return d if np.ndim(k) else d[0]

    def _nominal_law(self, lead: bool, pred: Pred | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Kx, c0, dc): nominal u_k = clip(c0 - k dc - Kx x_k) in full coordinates."""
        g = self._gains(lead)
        r = self._reference(lead)
        v_pred = pred.v if (lead and pred is not None) else 0.0
        ff = g.Fr @ r + g.Fw * v_pred
        c0 = ff - g.K @ self._offset(lead, pred, 0)
        dc = g.K[:, 0] * (v_pred * self.cfg.search.dt) if lead else np.zeros(len(self.members))
        return g.Kx, c0, dc

    # -- prediction ------------------------------------------------------------------------
    def _predict(
        self, x0: np.ndarray, lead: bool, pred: Pred | None, steps: int, plan: _Plan | None, j0: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closed loop from x0: plan steps j0.. first (u = ff_j - K_j x), then the nominal law
        (u = c0 - k dc - Kx x); u clipped to [max(Acc_min, -v/dt), Acc_max] (no reversing). Returns S, V, U."""
        sc = self.cfg.search
        n = len(self.members)
        fm = full_model(n, sc.dt)
        Kx, c0, dc = self._nominal_law(lead, pred)
        pK, pff = (plan.K, plan.ff) if plan is not None else (np.empty((0, n, 2 * n)), np.empty((0, n)))
        X, U = clipped_closed_loop(fm.A, fm.B, x0, steps, pK, pff, j0, Kx, c0, dc, sc.acc_min, sc.acc_max, sc.dt)
        return X[:, :n], X[:, n:], U

    def _pred_positions(self, pred: Pred | None, steps: int) -> np.ndarray | None:
        if pred is None:
            return None
        return pred.s + pred.v * self.cfg.search.dt * np.arange(steps + 1)

    # -- the step --------------------------------------------------------------------------
    def step(
        self, t: float, s: np.ndarray, v: np.ndarray, pred: Pred | None
    ) -> tuple[np.ndarray, list[object]]:
        """Accelerations (merge order) for the current state; events raised on the way."""
        sc = self.cfg.search
        events: list[object] = []
        x = np.concatenate([s, v])
        lead = self._lead_decision(s, pred)
        changed = (pred.vid if pred else None) != self._pred_vid or lead != self._lead_on
        self._lead_on, self._pred_vid = lead, (pred.vid if pred else None)
        pl = pred if lead else None
        events.extend(self._measured(t, s, pred))  # violated now, not only predicted
        plan = self._plan
        j = 0
        if plan is not None:
            j = int(round((t - plan.t0) / sc.dt))
            if j >= plan.K.shape[0] or changed:
                plan = self._plan = None
        if changed or self._needs_check(t, s, v, pred):
            plan, ev = self._check_and_resolve(t, x, lead, pred, plan, j)
            events.extend(ev)
            self._plan = plan
            j = 0 if plan is None else int(round((t - plan.t0) / sc.dt))
        if plan is not None:
            u = plan.ff[j] - plan.K[j] @ x
        else:
            Kx, c0, _ = self._nominal_law(lead, pl)
            u = c0 - Kx @ x
        lo = np.maximum(sc.acc_min, -v / sc.dt)
        return np.minimum(np.maximum(u, lo), sc.acc_max), events

    def _lead_decision(self, s: np.ndarray, pred: Pred | None) -> bool:
        if pred is None:
            return False
        front = int(np.argmax(s))  # the furthest downstream, as the merge-order search takes it
        return lead_in_range(pred.s - pred.length - s[front], self.members[front].v0, self.cfg, self._lead_on)

    def _measured(self, t: float, s: np.ndarray, pred: Pred | None) -> list[object]:
        out = []
        now: set[tuple[str, str]] = set()
        h = self.cfg.search.gap_headway
        for a, b, kind in _pairs(self.members, pred):
            if a == -1:
                sa, la, vid_a = pred.s, pred.length, pred.vid
            else:
                sa, la, vid_a = s[a], self.members[a].length, self.members[a].vid
            if kind != "same_lane" and _ramp_side(sa, s[b], self.members, pred, a, b) < self.cfg.cross_enforce_s:
                continue
            gap = sa - s[b] - la
            gmin = h * self.members[b].v0
            pair = (vid_a, self.members[b].vid)
            if gap < gmin - self.cfg.gap_tol_m:
                now.add(pair)
                if pair not in self._violating:  # reported when it starts; steps are counted
                    out.append(ConstraintViolation(t, self.group_id, vid_a, pair[1], kind, float(gap), float(gmin)))
        self.violation_steps += bool(now)
        self._violating = now
        return out

    def _needs_check(self, t: float, s: np.ndarray, v: np.ndarray, pred: Pred | None) -> bool:
        if t - self._last_check_t >= self.cfg.check_period_s - 1e-9 or self._pred_traj is None:
            return True
        t0, S, V = self._pred_traj
        k = int(round((t - t0) / self.cfg.search.dt))
        if k >= S.shape[0]:
            return True
        return bool(
            np.max(np.abs(S[k] - s)) > self.cfg.check_dev_s_m or np.max(np.abs(V[k] - v)) > self.cfg.check_dev_v
        )

    def _check_and_resolve(
        self, t: float, x0: np.ndarray, lead: bool, pred: Pred | None, plan: _Plan | None, j: int
    ) -> tuple[_Plan | None, list[object]]:
        """Check the law in force (the current plan, else the nominal law); re-solve if needed."""
        cfg, sc = self.cfg, self.cfg.search
        self.checks += 1
        self._last_check_t = t
        steps = int(round(cfg.check_horizon_s / sc.dt))
        pl = pred if lead else None
        pred_s = self._pred_positions(pred, steps)
        if plan is not None:
            S, V, _ = self._predict(x0, lead, pl, steps, plan, j)
            if not find_violations(S, self.members, pred, pred_s, cfg):
                self._pred_traj = (t, S, V)
                return plan, []
        S, V, U = self._predict(x0, lead, pl, steps, None, 0)
        viol = find_violations(S, self.members, pred, pred_s, cfg)
        if not viol:
            self._pred_traj = (t, S, V)
            return None, []
        self.resolves += 1
        best: tuple[float, _Plan, np.ndarray, np.ndarray, list[Violation]] | None = None
        W = max(1, int(round(cfg.window_min_s / sc.dt)))
        W_max = max(W, int(round(cfg.window_max_s / sc.dt)))
        while True:
            plan, it, S2, V2, v2 = self._solve_window(t, x0, lead, pred, W, max(W, steps), viol)
            if not v2:
                self._pred_traj = (t, S2, V2)
                return plan, [Resolved(t, self.group_id, W * sc.dt, it, viol[0])]
            worst = max(vv.gap_min_m - vv.gap_m for vv in v2)
            if best is None or worst < best[0]:
                best = (worst, plan, S2, V2, v2)
            if W >= W_max:
                break
            W = min(2 * W, W_max)
        self.unsatisfiable += 1
        _, plan, S2, V2, v2 = best
        self._pred_traj = (t, S2, V2)
        worst_v = max(v2, key=lambda vv: vv.gap_min_m - vv.gap_m)
        return plan, [Unsatisfiable(t, self.group_id, W_max * sc.dt, worst_v, len(v2))]

    def _solve_window(
        self,
        t: float,
        x0: np.ndarray,
        lead: bool,
        pred: Pred | None,
        W: int,
        steps: int,
        viol0: list[Violation],
    ) -> tuple[_Plan, int, np.ndarray, np.ndarray, list[Violation]]:
        """Penalty-augmented finite-horizon LQT over W steps; returns the plan and its check."""
        cfg, sc = self.cfg, self.cfg.search
        n = len(self.members)
        pl = pred if lead else None
        g = self._gains(lead)
        fm = full_model(n, sc.dt, lead)
        T = fm.C
        r = self._reference(lead)
        d = self._offset(lead, pl, np.arange(W + 1))  # (W+1, m)
        Qx = T.T @ g.Q @ T
        qx = (r[None, :] - d[:W]) @ (g.Q @ T)
        v_pred = pl.v if pl is not None else 0.0
        mdl = reduced_model(n, sc.dt, lead)
        V_ss, _ = steady_feedforward(mdl.A, mdl.B, g.P, g.K, g.G, g.Q @ r, mdl.w_unit * v_pred)
        S_N = T.T @ g.P @ T
        V_N = T.T @ (V_ss - g.P @ d[W])
        Qs = np.broadcast_to(Qx, (W, 2 * n, 2 * n)).copy()
        qs = qx.copy()
        Rs = np.broadcast_to(g.R, (W, n, n)).copy()
        band: dict[tuple[str, str], np.ndarray] = {}  # weight already on each step, per pair
        index = {m.vid: i for i, m in enumerate(self.members)}
        rho: dict[tuple[str, str], float] = {}  # penalty weight per pair, escalated x10
        pad = max(1, int(round(PENALTY_PAD_S / sc.dt)))
        pending = [vv for vv in viol0 if vv.k < W]  # beyond the window: a larger one is needed
        pred_s = self._pred_positions(pred, steps)
        plan = None
        v2: list[Violation] = []
        S2 = V2 = None
        it = 0
        for it in range(1, cfg.penalty_iters + 1):
            by_pair: dict[tuple[str, str], list[Violation]] = {}
            for vv in pending:
                by_pair.setdefault((vv.leader, vv.follower), []).append(vv)
            for (lead_vid, foll_vid), vs in by_pair.items():
                w_old = rho.get((lead_vid, foll_vid), 0.0)
                w_new = cfg.penalty_weight if w_old == 0.0 else PENALTY_GROWTH * w_old
                rho[(lead_vid, foll_vid)] = w_new
                c = np.zeros(2 * n)
                c[index[foll_vid]] = -1.0
                if lead_vid in index:
                    c[index[lead_vid]] = 1.0
                cc = np.outer(c, c)
                target = vs[0].gap_min_m + cfg.penalty_target_m
                ks = np.unique(np.concatenate([np.arange(vv.k - pad, vv.k + pad + 1) for vv in vs]))
                ks = ks[(ks >= 1) & (ks < W)]
                if lead_vid in index:
                    e = np.full(ks.size, -self.members[index[lead_vid]].length)
                else:
                    e = pred.s - pred.length + pred.v * sc.dt * ks
                # stage cost rho/2 (c'x_k + e - target)^2; the weight grows by w_new - (what each
                # step already carries), so every step of the band ends at w_new
                had = band.setdefault((lead_vid, foll_vid), np.zeros(W))
                dw = w_new - had[ks]
                Qs[ks] += dw[:, None, None] * cc
                qs[ks] += (dw[:, None] * c) * (target - e)[:, None]
                had[ks] = w_new
            sol = finite_horizon(fm.A, fm.B, Rs, W, Qs, qs, S_N, V_N)
            plan = _Plan(t0=t, K=sol.K, ff=sol.ff)
            S2, V2, U2 = self._predict(x0, lead, pl, steps, plan, 0)
            v2 = find_violations(S2, self.members, pred, pred_s, cfg)
            if not v2:
                break
            # soften inputs that hit a bound inside the window
            X2 = np.concatenate([S2[:W], V2[:W]], axis=1)
            unc = plan.ff - np.matmul(plan.K, X2[:, :, None])[:, :, 0]
            ks, iv = np.nonzero(np.abs(unc - U2[:W]) > 1e-9)
            Rs[ks, iv, iv] *= R_GROWTH
            pending = [vv for vv in v2 if vv.k < W]
            if not pending:
                break
        return plan, it, S2, V2, v2
