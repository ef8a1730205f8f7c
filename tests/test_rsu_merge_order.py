"""Merge-order search against an independent brute force (full coordinates, own matrices)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla

from rsu.controller import ControlConfig, Decision, GroupFormed, RampController, VehicleObs
from rsu.errors import ParameterError
from rsu.merge_order import (
    PatternCache,
    SearchConfig,
    Veh,
    Weights,
    enumerate_patterns,
    fcfs_pattern,
    predict_order,
    rollout_positions,
    search,
)

DT = 0.1


def _fuel(v, a):  # eq. 8 written out again, with the reference constants
    b0, b1, b2, b3 = 0.1569, 0.02450, -0.0007415, 0.00005975
    c0, c1, c2 = 0.07224, 0.09681, 0.001075
    return b0 + b1 * v + b2 * v**2 + b3 * v**3 + max(a, 0.0) * (c0 + c1 * v + c2 * v**2)


def _brute_force(main, ramp, pred, cfg: SearchConfig, with_positions: bool = False):
    """Every interleaving by recursion; each simulated on its own with a per-order Riccati loop.
    with_positions: each entry also holds the order (Veh tuple) and its positions (N+1, n)."""
    orders = []

    def rec(i, j, acc):
        if i == len(main) and j == len(ramp):
            orders.append(tuple(acc))
            return
        if i < len(main):
            rec(i + 1, j, acc + [main[i]])
        if j < len(ramp):
            rec(i, j + 1, acc + [ramp[j]])

    rec(0, 0, [])
    w = cfg.weights
    N = cfg.steps
    out = []
    for order in orders:
        n = len(order)
        lead = pred is not None
        # full model, eq. 1-2
        A = np.eye(2 * n)
        A[:n, n:] = DT * np.eye(n)
        B = np.vstack([0.5 * DT**2 * np.eye(n), DT * np.eye(n)])
        rows, qy, ref = [], [], []
        if lead:
            row = np.zeros(2 * n)
            row[0] = -1
            rows.append(row)
            qy.append(w.q_gap_main if order[0].origin == "main" else w.q_gap_ramp)
            ref.append((1 + cfg.gap_ref_margin) * cfg.gap_headway * max(order[0].v_gap, cfg.gap_ref_speed))
        for i in range(1, n):
            row = np.zeros(2 * n)
            row[i - 1], row[i] = 1, -1
            rows.append(row)
            qy.append(w.q_gap_main if order[i].origin == "main" else w.q_gap_ramp)
            ref.append((1 + cfg.gap_ref_margin) * cfg.gap_headway * max(order[i].v_gap, cfg.gap_ref_speed))
        for i in range(n):
            row = np.zeros(2 * n)
            row[n + i] = 1
            rows.append(row)
            qy.append(w.q_speed_main if order[i].origin == "main" else w.q_speed_ramp)
            ref.append(cfg.v_desired)
        C = np.array(rows)
        Qy = np.diag(qy)
        R = np.diag([w.r_main if x.origin == "main" else w.r_ramp for x in order])
        ref = np.array(ref)

        def offset(k):
            d = []
            if lead:
                d.append(pred.s + pred.v * DT * k - pred.length)
            d += [-order[i - 1].length for i in range(1, n)]
            return np.array(d + [0.0] * n)

        if cfg.terminal == "q":
            S = C.T @ Qy @ C
            V = C.T @ Qy @ (ref - offset(N))
        else:  # the DARE value function, built in the output coordinates y (C = I there)
            p = C.shape[0]
            Ay = np.eye(p)
            By = np.zeros((p, n))
            wy = np.zeros(p)
            for q_i in range(p):
                # y+ = C x+ + d_{k+1}: read the output dynamics off the full model
                Ay_row = C[q_i] @ A
                By[q_i] = C[q_i] @ B
                Ay[q_i] = np.linalg.lstsq(C.T, Ay_row, rcond=None)[0]
            if lead:
                wy[0] = pred.v * DT
            P = sla.solve_discrete_are(Ay, By, Qy, R)
            K = np.linalg.solve(R + By.T @ P @ By, By.T @ P @ Ay)
            Acl = Ay - By @ K
            Vss = np.linalg.solve(np.eye(p) - Acl.T, Qy @ ref - Acl.T @ P @ wy)
            S = C.T @ P @ C
            V = C.T @ (Vss - P @ offset(N))
        Ks, ffs = [None] * N, [None] * N
        for k in range(N - 1, -1, -1):
            G = R + B.T @ S @ B
            Ks[k] = np.linalg.solve(G, B.T @ S @ A)
            ffs[k] = np.linalg.solve(G, B.T @ V)
            Acl = A - B @ Ks[k]
            V = C.T @ Qy @ (ref - offset(k)) + Acl.T @ V
            S = C.T @ Qy @ C + A.T @ S @ Acl
        x = np.array([o.s for o in order] + [o.v for o in order])
        fuel = 0.0
        positions = [x[:n].copy()]
        for k in range(N):
            u = ffs[k] - Ks[k] @ x
            for i in range(n):
                lo = max(cfg.acc_min, -x[n + i] / DT)
                u[i] = min(max(u[i], lo), cfg.acc_max)
                fuel += _fuel(x[n + i], u[i]) * DT
            x = A @ x + B @ u
            positions.append(x[:n].copy())
        dist = float(np.sum(x[:n]) - sum(o.s for o in order))
        if with_positions:
            out.append(("".join("m" if o.origin == "main" else "r" for o in order), fuel, dist, order,
                        np.array(positions)))
        else:
            out.append(("".join("m" if o.origin == "main" else "r" for o in order), fuel, dist))
    return out


def _group(M, N, seed, lead):
    rng = np.random.default_rng(seed)
    main = [Veh(f"m{i}", "main", -330.0 - 74.0 * i + rng.uniform(-15, 15), 33.0 + rng.uniform(-2, 1),
                rng.uniform(4.5, 5.5)) for i in range(M)]
    ramp = [Veh(f"r{j}", "ramp", -200.0 - 38.0 * j + rng.uniform(-3, 3), 15.0 + rng.uniform(-2, 2),
                rng.uniform(4.5, 5.5)) for j in range(N)]
    pred = Veh("p", "main", -260.0 + rng.uniform(-20, 20), 31.0, 5.0) if lead else None
    return main, ramp, pred


CASES = [(M, N) for M in range(0, 6) for N in range(0, 7) if 1 <= M + N <= 6]


@pytest.mark.parametrize("M,N", CASES)
@pytest.mark.parametrize("lead", [False, True])
def test_search_matches_brute_force(M, N, lead):
    cfg = SearchConfig()
    main, ramp, pred = _group(M, N, seed=10 * M + N, lead=lead)
    res = search(main, ramp, pred, cfg, PatternCache())
    bf = _brute_force(main, ramp, pred, cfg)
    assert len(res.patterns) == math.comb(M + N, N) == len(bf)
    got = dict(zip(res.patterns, res.fuel_ml))
    for pat, fuel, _ in bf:
        assert got[pat] == pytest.approx(fuel, rel=1e-8)
    best = min(f for _, f, _ in bf)
    want = min(p for p, f, _ in bf if f <= best * (1 + 1e-9))
    assert res.pattern == want


@pytest.mark.parametrize("M,N,lead", [(2, 2, False), (3, 2, True), (1, 3, True)])
def test_search_matches_brute_force_with_the_deployed_config(M, N, lead):
    cfg = ControlConfig().search_config()  # gap references floored at v_desired (gap_ref_speed)
    assert cfg.gap_ref_speed > 0
    main, ramp, pred = _group(M, N, seed=7 * M + N, lead=lead)
    res = search(main, ramp, pred, cfg, PatternCache())
    bf = _brute_force(main, ramp, pred, cfg)
    got = dict(zip(res.patterns, res.fuel_ml))
    for pat, fuel, _ in bf:
        assert got[pat] == pytest.approx(fuel, rel=1e-8)
    assert res.pattern == min(bf, key=lambda e: (e[1], e[0]))[0]


@pytest.mark.parametrize("terminal,M,N", [("dare", 2, 2), ("dare", 3, 1), ("q", 1, 2)])
def test_rollout_positions_match_brute_force(terminal, M, N):
    cfg = SearchConfig(terminal=terminal)
    main, ramp, pred = _group(M, N, seed=4, lead=True)
    bf = _brute_force(main, ramp, pred, cfg, with_positions=True)
    S = rollout_positions([e[0] for e in bf][::-1], main, ramp, pred, cfg, 120, PatternCache())
    assert S.shape == (121, M + N, len(bf))
    for o, e in enumerate(bf[::-1]):
        np.testing.assert_allclose(S[:, :, o], e[4][:121], rtol=0, atol=1e-7)


def _keeps_gap_min(order, S, k_check, headway=2.0):
    """Eq. 3 on positions S (K+1, n) of `order` (Veh tuple), steps 1..k_check: same-lane neighbours
    always, cross-lane neighbours in merge order once the ramp one is at s >= 0 (the merging area);
    a pair already short at step 0 must only not get shorter."""
    pairs = []
    for lane in ("main", "ramp"):
        idx = [i for i, o in enumerate(order) if o.origin == lane]
        pairs += [(a, b, True) for a, b in zip(idx, idx[1:])]
    pairs += [(i - 1, i, False) for i in range(1, len(order)) if order[i - 1].origin != order[i].origin]
    for a, b, same in pairs:
        g_min = headway * order[b].v_gap
        gap = S[: k_check + 1, a] - S[: k_check + 1, b] - order[a].length
        ramp_s = S[: k_check + 1, a if order[a].origin == "ramp" else b]
        active = np.ones(k_check + 1, bool) if same else ramp_s >= 0.0
        need = gap[0] if active[0] and gap[0] < g_min else g_min
        if np.any(active[1:] & (gap[1:] < need - 1e-6)):
            return False
    return True


def test_the_decision_takes_the_cheapest_order_whose_plan_keeps_gap_min():
    # eq. 3 holds Gap_min as a hard constraint: of the cheapest `order_checks` orders (brute force,
    # its own rollouts), the first whose plan keeps it over the tracker's check horizon; none: the cheapest
    ccfg = ControlConfig(order_checks=8)
    scfg = ccfg.search_config()
    assert scfg.progress_weight == 0.0  # the score is the fuel
    k_check = round(ccfg.check_horizon_s / DT)
    rng = np.random.default_rng(7)
    used = skipped = 0
    for _ in range(14):
        M, N = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        veh = {f"r{j}": ("ramp", -199.0 - 38.0 * j + rng.uniform(-3, 3), 15.0 + rng.uniform(-2, 2)) for j in range(N)}
        veh |= {f"m{j}": ("main", -345.0 - 70.0 * j + rng.uniform(-25, 15), rng.uniform(28, 33)) for j in range(M)}
        ctl = RampController(ccfg)
        ctl.set_demand(1600 / 3600)
        out = ctl.step(0.0, {vid: VehicleObs(vid, o, x, v, 0.0, 0, 0.0, 5.0) for vid, (o, x, v) in veh.items()})
        formed = [e for e in out.events if isinstance(e, GroupFormed)]
        dec = [e for e in out.events if isinstance(e, Decision)]
        if not dec or len(formed[0].main) != M or not formed[0].main:
            continue  # every mainline vehicle a member: the tail rule is off, no predecessor
        assert ctl.stats()["main_tail_rule"] == 0 and formed[0].predecessor is None
        main = [Veh(vid, "main", veh[vid][1], veh[vid][2], 5.0, veh[vid][2]) for vid in formed[0].main]
        ramp = [Veh(vid, "ramp", veh[vid][1], veh[vid][2], 5.0, veh[vid][2]) for vid in formed[0].ramp]
        ranked = sorted(_brute_force(main, ramp, None, scfg, with_positions=True), key=lambda e: (e[1], e[0]))
        ok = [e for e in ranked[: ccfg.order_checks] if _keeps_gap_min(e[3], e[4], k_check)]
        want = ok[0] if ok else ranked[0]
        assert dec[0].chosen == tuple(x.vid for x in want[3])
        # announced per order: broke Gap_min if tried (up to the chosen one), else feasible
        tried = ranked[: ranked.index(want) + 1] if ok else ranked[: ccfg.order_checks]
        flags = dict(zip(dec[0].orders, dec[0].feasible))
        for e in ranked:
            assert flags[tuple(x.vid for x in e[3])] == (e not in tried or e is want and bool(ok))
        used += 1
        skipped += want is not ranked[0]
    assert used >= 6 and skipped >= 1, (used, skipped)
    with pytest.raises(ParameterError, match="order_checks"):
        ControlConfig(order_checks=-1)


def test_the_gap_check_of_the_choice_sees_the_predecessor_the_tracker_checks():
    # README's pair: ramp first is cheaper (174.1 against 182.3 mL) and its plan breaks Gap_min behind
    # the ramp car; main first keeps it. A slow car 60 m ahead, beyond the lead range (not in the plan's
    # cost), is still a constraint of the tracker: main first then breaks Gap_min behind it too.
    from rsu.receding import Pred

    ctl = RampController(ControlConfig(order_checks=8))
    vm, vr = [Veh("m0", "main", -260.0, 30.0, 5.0, 30.0)], [Veh("r0", "ramp", -200.0, 15.0, 5.0, 15.0)]
    res = search(vm, vr, None, ctl._scfg, ctl._cache)
    assert res.pattern == "rm" and res.fuel_ml[res.patterns.index("mr")] > res.fuel_ml[res.chosen]
    k_check = round(ctl.cfg.check_horizon_s / DT)
    plans = {e[0]: e for e in _brute_force(vm, vr, None, ctl._scfg, with_positions=True)}
    assert not _keeps_gap_min(plans["rm"][3], plans["rm"][4], k_check)
    assert _keeps_gap_min(plans["mr"][3], plans["mr"][4], k_check)
    got, _, feasible = ctl._feasible(res, vm, vr, None, None)
    assert got.pattern == "mr" and dict(zip(res.patterns, feasible)) == {"rm": False, "mr": True}
    slow = Pred("p", "main", 60.0, 2.0, 5.0)
    s_p = slow.s + slow.v * DT * np.arange(k_check + 1)
    gap = s_p - slow.length - plans["mr"][4][: k_check + 1, 0]  # m0 right behind it in order mr
    assert (gap < 2.0 * 30.0).any()  # the oracle: order mr breaks Gap_min behind the slow car
    got, _, feasible = ctl._feasible(res, vm, vr, None, slow)
    assert got.pattern == "rm" and ctl.stats()["order_gap_none"] == 1  # neither keeps it: the cheapest
    assert feasible == (False, False)


@pytest.mark.parametrize("M,N", [(2, 2), (3, 3), (1, 4)])
def test_progress_penalty_scores_equal_progress(M, N):
    # brute-force positions: score = fuel + cruise fuel per m x shortfall against n x v_desired x horizon
    cfg = SearchConfig(progress_weight=1.0)
    main, ramp, pred = _group(M, N, seed=5 + M, lead=True)
    res = search(main, ramp, pred, cfg, PatternCache())
    per_m = _fuel(cfg.v_desired, 0.0) / cfg.v_desired  # mL/m
    n = M + N
    want = {p: f + per_m * (n * cfg.v_desired * cfg.horizon_s - d) for p, f, d in _brute_force(main, ramp, pred, cfg)}
    got = dict(zip(res.patterns, res.score_ml))
    for pat, sc in want.items():
        assert got[pat] == pytest.approx(sc, rel=1e-8)
    assert dict(zip(res.patterns, res.fuel_ml)) == pytest.approx({p: f for p, f, _ in _brute_force(main, ramp, pred, cfg)}, rel=1e-8)
    assert res.pattern == min(want, key=lambda p: (want[p], p))
    plan = predict_order(res.pattern, main, ramp, pred, cfg, PatternCache())
    assert float(plan["score_ml"]) == pytest.approx(want[res.pattern], rel=1e-6)


@pytest.mark.parametrize("M,N", [(1, 1), (2, 1), (2, 2)])
def test_search_q_terminal_matches_brute_force(M, N):
    cfg = SearchConfig(terminal="q")
    main, ramp, pred = _group(M, N, seed=3, lead=True)
    res = search(main, ramp, pred, cfg)
    bf = {p: f for p, f, _ in _brute_force(main, ramp, pred, cfg)}
    for pat, fuel in zip(res.patterns, res.fuel_ml):
        assert fuel == pytest.approx(bf[pat], rel=1e-8)
    assert res.pattern == min(bf, key=lambda p: (bf[p], p))


def test_patterns_are_all_lane_preserving_interleavings():
    for M, N in [(0, 3), (3, 0), (2, 3), (4, 4)]:
        pats = enumerate_patterns(M, N)
        assert len(pats) == len(set(pats)) == math.comb(M + N, N)
        assert all(p.count("m") == M and p.count("r") == N for p in pats)
        assert pats == sorted(pats)


def test_predicted_trajectory_matches_score_and_bounds():
    cfg = SearchConfig()
    main, ramp, pred = _group(3, 2, seed=5, lead=True)
    cache = PatternCache()
    res = search(main, ramp, pred, cfg, cache)
    tr = predict_order(res.pattern, main, ramp, pred, cfg, cache)
    assert float(tr["fuel_ml"]) == pytest.approx(res.fuel_ml[res.chosen], rel=1e-9)
    assert tr["u"].min() >= cfg.acc_min - 1e-12 and tr["u"].max() <= cfg.acc_max + 1e-12
    assert tr["s"].shape == (cfg.steps + 1, 5)


def test_cache_hit_gives_identical_result():
    cfg = SearchConfig()
    main, ramp, pred = _group(3, 3, seed=1, lead=False)
    cache = PatternCache()
    a = search(main, ramp, pred, cfg, cache)
    b = search(main, ramp, pred, cfg, cache)
    assert not a.cache_hit and b.cache_hit
    assert np.array_equal(a.fuel_ml, b.fuel_ml)


def test_fcfs_orders_by_eta_and_keeps_lane_order():
    cfg = SearchConfig()
    main = [Veh("m0", "main", -100.0, 33.0), Veh("m1", "main", -400.0, 33.0)]
    ramp = [Veh("r0", "ramp", -200.0, 15.0), Veh("r1", "ramp", -240.0, 15.0)]
    # m0 arrives in 3 s, r0 in ~10 s, r1 later, m1 in ~12 s
    assert fcfs_pattern(main, ramp, cfg) == "mrrm"
    res = search(main, ramp, None, cfg, policy="fcfs")
    assert res.patterns == ["mrrm"] and res.order == ("m0", "r0", "r1", "m1")


def test_errors_name_the_parameter():
    cfg = SearchConfig()
    with pytest.raises(ParameterError, match="group"):
        search([], [], None, cfg)
    with pytest.raises(ParameterError, match="vehicle m0"):
        search([Veh("m0", "main", float("nan"), 30.0)], [], None, cfg)
    with pytest.raises(ParameterError, match="weights.q_gap_main"):
        SearchConfig(weights=Weights(q_gap_main=-1.0)).validate()
    with pytest.raises(ParameterError, match="weights.r_ramp"):
        SearchConfig(weights=Weights(r_ramp=0.0)).validate()
    with pytest.raises(ParameterError, match="horizon_s"):
        SearchConfig(horizon_s=0.05).validate()
    with pytest.raises(ParameterError, match="policy"):
        search([Veh("m0", "main", -10.0, 30.0)], [], None, cfg, policy="random")


def test_controller_warm_up_fills_the_largest_sizes_and_changes_no_result():
    from rsu.controller import ControlConfig, RampController

    ctl = RampController(ControlConfig(max_main=4, max_ramp=4, cache_entries=8))
    key = lambda m, r, lead: (m, r, lead, ctl._scfg.dt, ctl._scfg.weights)  # noqa: E731
    # sizes with m + r >= 7: (4,4) C(8,4) = 70 orders, (3,4) and (4,3) 35, each with and without a
    # predecessor; half the cache (4) takes the largest: (4,4) x 2, then (3,4) x 2 -- and leaves the
    # largest the most recently used, so that the LRU evicts them last
    assert ctl.warm_up(min_vehicles=7) == 4
    assert list(ctl._cache._d) == [key(3, 4, True), key(3, 4, False), key(4, 4, True), key(4, 4, False)]
    for m, r in ((1, 1), (2, 1), (3, 1), (4, 1), (1, 2), (2, 2)):  # six sizes met at run time: two go
        search(*_group(m, r, seed=m, lead=False), ctl._scfg, ctl._cache)
    assert len(ctl._cache) == 8 and key(3, 4, True) not in ctl._cache._d and key(3, 4, False) not in ctl._cache._d
    assert key(4, 4, False) in ctl._cache._d and key(4, 4, True) in ctl._cache._d
    for lead in (False, True):
        main, ramp, pred = _group(4, 4, seed=3, lead=lead)
        warm = search(main, ramp, pred, ctl._scfg, ctl._cache)
        cold = search(main, ramp, pred, ctl._scfg, PatternCache())
        assert warm.cache_hit and not cold.cache_hit
        assert warm.chosen == cold.chosen and np.array_equal(warm.fuel_ml, cold.fuel_ml)
    calls = iter(range(10))
    assert RampController().warm_up(stop=lambda: next(calls) >= 2) == 2  # stops when told (a time budget)
    assert RampController().warm_up(min_vehicles=13) == 0  # no size that large (6 + 6 at most)
    assert RampController(ControlConfig(terminal="q")).warm_up() == 0  # the "q" terminal reads no cache
