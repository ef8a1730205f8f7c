"""Merge-order search timing: the project's search vs a straightforward per-order reference.

For (M, N) = (2,1), (3,2), (4,3), (6,6), 20 s horizon at 0.1 s, a typical group with a
predecessor. The reference simulates each order on its own: eq. 1-2 full model, scipy DARE
for the terminal weight, a 200-step Riccati loop (eq. 5-7), a clipped forward pass, eq. 8
fuel -- written here independently of rsu/. "cold" = empty gain cache, "warm" = cache hit.
Also times one receding-horizon step for 12 vehicles (periodic constraint checks included,
no re-solve). Last printed line: one JSON object (also written to results/).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time
import tracemalloc

import numpy as np
import scipy.linalg as sla

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from rsu.merge_order import PatternCache, SearchConfig, Veh, search  # noqa: E402
from rsu.receding import GroupTracker, Member, Pred, TrackerConfig  # noqa: E402

SIZES = [(2, 1), (3, 2), (4, 3), (6, 6)]


def group(M: int, N: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    main = [Veh(f"m{i}", "main", -330.0 - 74.0 * i + rng.uniform(-10, 10), 33.0 + rng.uniform(-1.5, 0.5))
            for i in range(M)]
    ramp = [Veh(f"r{j}", "ramp", -200.0 - 36.0 * j + rng.uniform(-2, 2), 15.0 + rng.uniform(-1, 1))
            for j in range(N)]
    pred = Veh("p", "main", -250.0, 32.0)
    return main, ramp, pred


def reference(main, ramp, pred, cfg: SearchConfig):
    """Straightforward: every interleaving, one at a time, full coordinates."""
    b = (0.1569, 0.02450, -0.0007415, 0.00005975)
    c = (0.07224, 0.09681, 0.001075)
    dt, N, w = cfg.dt, cfg.steps, cfg.weights
    orders = []

    def rec(i, j, acc):
        if i == len(main) and j == len(ramp):
            orders.append(acc)
            return
        if i < len(main):
            rec(i + 1, j, acc + [main[i]])
        if j < len(ramp):
            rec(i, j + 1, acc + [ramp[j]])

    rec(0, 0, [])
    best = None
    for order in orders:
        n = len(order)
        A = np.eye(2 * n)
        A[:n, n:] = dt * np.eye(n)
        B = np.vstack([0.5 * dt * dt * np.eye(n), dt * np.eye(n)])
        rows, q, ref, d_len = [], [], [], []
        for i in range(n):  # lead gap (i = 0) and in-string gaps
            row = np.zeros(2 * n)
            row[i] = -1.0
            if i > 0:
                row[i - 1] = 1.0
            rows.append(row)
            q.append(w.q_gap_main if order[i].origin == "main" else w.q_gap_ramp)
            ref.append((1 + cfg.gap_ref_margin) * cfg.gap_headway * order[i].v_gap)
            d_len.append(-(pred.length if i == 0 else order[i - 1].length))
        for i in range(n):
            row = np.zeros(2 * n)
            row[n + i] = 1.0
            rows.append(row)
            q.append(w.q_speed_main if order[i].origin == "main" else w.q_speed_ramp)
            ref.append(cfg.v_desired)
            d_len.append(0.0)
        C, Qy, ref = np.array(rows), np.diag(q), np.array(ref)
        R = np.diag([w.r_main if x.origin == "main" else w.r_ramp for x in order])

        def d(k):
            out = np.array(d_len)
            out[0] += pred.s + pred.v * dt * k
            return out

        # output-space model for the terminal DARE value function (y has its own dynamics)
        Cp = np.linalg.pinv(C)
        Ay, By = C @ A @ Cp, C @ B
        wy = np.zeros(C.shape[0])
        wy[0] = pred.v * dt
        P = sla.solve_discrete_are(Ay, By, Qy, R)
        K = np.linalg.solve(R + By.T @ P @ By, By.T @ P @ Ay)
        Acl = Ay - By @ K
        Vss = np.linalg.solve(np.eye(len(ref)) - Acl.T, Qy @ ref - Acl.T @ P @ wy)
        S, V = C.T @ P @ C, C.T @ (Vss - P @ d(N))
        Ks, ffs = [None] * N, [None] * N
        for k in range(N - 1, -1, -1):
            G = R + B.T @ S @ B
            Ks[k] = np.linalg.solve(G, B.T @ S @ A)
            ffs[k] = np.linalg.solve(G, B.T @ V)
            Ac = A - B @ Ks[k]
            V = C.T @ Qy @ (ref - d(k)) + Ac.T @ V
            S = C.T @ Qy @ C + A.T @ S @ Ac
        x = np.array([o.s for o in order] + [o.v for o in order])
        fuel = 0.0
        for k in range(N):
            v = x[n:]
            u = np.clip(ffs[k] - Ks[k] @ x, np.maximum(cfg.acc_min, -v / dt), cfg.acc_max)
            fuel += float(np.sum(b[0] + v * (b[1] + v * (b[2] + v * b[3]))
                                 + np.maximum(u, 0) * (c[0] + v * (c[1] + v * c[2])))) * dt
            x = A @ x + B @ u
        pat = "".join("m" if o.origin == "main" else "r" for o in order)
        if best is None or fuel < best[1] * (1 - 1e-9) or (abs(fuel - best[1]) <= 1e-9 * best[1] and pat < best[0]):
            best = (pat, fuel)
    return best


def rh_step_ms() -> tuple[float, float]:
    """Mean and median wall time of GroupTracker.step for 12 vehicles tracking their own plan."""
    cfg = TrackerConfig()
    pattern = "mrmrmrmmrrmr"
    members = [Member(f"v{i}", "main" if c == "m" else "ramp", 5.0, 31.0 if c == "m" else 15.0)
               for i, c in enumerate(pattern)]
    tr = GroupTracker(1, members, cfg)
    # a compact string near its reference, so the run exercises the nominal law
    n = len(members)
    s = np.zeros(n)
    for i in range(1, n):
        s[i] = s[i - 1] - 5.0 - 1.1 * 2.0 * members[i].v0 - 3.0
    s -= 100.0
    v = np.full(n, 32.0)
    pred = Pred("p", "main", s[0] + 80.0, 32.0)
    dt = cfg.search.dt
    times = []
    for k in range(300):
        t0 = time.perf_counter()
        u, ev = tr.step(k * dt, s, v, pred)
        times.append(time.perf_counter() - t0)
        s = s + v * dt + 0.5 * u * dt * dt
        v = v + u * dt
        pred = Pred("p", "main", pred.s + pred.v * dt, pred.v)
    assert tr.resolves == 0, "benchmark scenario unexpectedly needed a re-solve"
    return 1e3 * statistics.fmean(times[1:]), 1e3 * statistics.median(times[1:])


def main() -> int:
    argparse.ArgumentParser(description=__doc__.split("\n")[0], epilog="No options: it runs every size.").parse_args()
    cfg = SearchConfig()
    out = []
    for M, N in SIZES:
        main_, ramp, pred = group(M, N)
        t0 = time.perf_counter()
        ref_pat, ref_fuel = reference(main_, ramp, pred, cfg)
        ref_s = time.perf_counter() - t0
        tracemalloc.start()  # peak memory of a cold decision, measured on its own run
        search(main_, ramp, pred, cfg, PatternCache())
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        colds = []
        for _ in range(3):  # best of 3 fresh caches: the machine is shared
            cache = PatternCache()
            t0 = time.perf_counter()
            res = search(main_, ramp, pred, cfg, cache)
            colds.append(time.perf_counter() - t0)
        cold = min(colds)
        warm_runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            res_w = search(main_, ramp, pred, cfg, cache)
            warm_runs.append(time.perf_counter() - t0)
        warm = statistics.median(warm_runs)
        same = res.pattern == ref_pat == res_w.pattern
        rel = abs(float(res.fuel_ml[res.chosen]) - ref_fuel) / ref_fuel
        print(f"({M},{N}) orders={len(res.patterns)} reference={ref_s:.3f}s cold={cold:.3f}s warm={warm * 1e3:.1f}ms "
              f"same_choice={same} chosen={res.pattern} fuel={ref_fuel:.3f}mL rel_diff={rel:.1e} peak={peak / 1e6:.1f}MB")
        out.append({"m": M, "n": N, "orders": len(res.patterns), "reference_s": round(ref_s, 4),
                    "warm_s": round(warm, 5), "cold_s": round(cold, 4), "same_choice": bool(same),
                    "peak_mb": round(peak / 1e6, 2)})
    mean_ms, p50_ms = rh_step_ms()
    print(f"receding-horizon step, 12 vehicles: mean {mean_ms:.3f} ms (periodic checks included), median {p50_ms:.3f} ms")
    result = {"sizes": out, "rh_step_ms": round(mean_ms, 4)}
    path = pathlib.Path(__file__).resolve().parent / "results" / "bench_merge_order.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))
    return 0 if all(s["same_choice"] for s in out) else 1


if __name__ == "__main__":
    sys.exit(main())
