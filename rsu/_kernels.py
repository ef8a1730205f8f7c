"""Compiled inner loops of the LQ trackers (numba): the backward Riccati recursion and the clipped
closed-loop forward pass.

Both are step-by-step recursions over small matrices (2n <= ~20), where numpy spends its time in
per-call overhead, not arithmetic: the RSU runs ~150 000 recursion steps per 300 s of Scenario 1.
The callers (lqt.finite_horizon, receding.GroupTracker._predict) state the laws; these functions
only run them, with plain loops: at these sizes they beat BLAS calls, and they compile in ~4 s
(the same code through numba's LAPACK/BLAS bindings took ~9 s).

numba is imported, and the loops compiled or loaded from its disk cache, on first use (`warm_up`),
so that the processes that never run a tracker (agents, pool workers, the CLI's other commands) do
not pay its ~0.4 s and ~90 MB. The cache is kept beside this file (per checkout; numba recompiles
when the file changes); `python -m rsu._kernels` fills it ahead (make setup), and the RSU warms up
before it goes live, so no control step pays a compile.
"""

from __future__ import annotations

import numpy as np

from . import params

_KERNELS = ("_lu_solve", "_col_nonzeros", "_riccati", "_closed_loop")  # helpers first: see _load
_loaded = False


def _load() -> None:
    """Replace each loop by its compiled version, in dependency order: numba resolves a kernel's
    calls to the helpers through the module globals when it compiles it."""
    global _loaded
    from numba import njit  # noqa: PLC0415 - deferred on purpose (module docstring)

    g = globals()
    for name in _KERNELS:
        try:
            g[name] = njit(cache=True)(g[name])
        except RuntimeError:  # no writable cache location (numba: "no locator available"): compile per process
            g[name] = njit(g[name])
    _loaded = True
    _exercise()


def _array(a) -> np.ndarray:
    """A C-contiguous, writable float64 array: the one argument type the loops are compiled for
    (a read-only or broadcast array would make numba compile them again, ~1 s each)."""
    a = np.ascontiguousarray(a, dtype=float)
    return a if a.flags.writeable else a.copy()


def _shape(name: str, a: np.ndarray, shape: tuple[int, ...]) -> None:
    if a.shape != shape:  # the loops do not check bounds
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")


def riccati_backward(A, B, Rs, Qs, qs, S_N, V_N, ws, affine: bool):
    """The backward recursion of lqt.finite_horizon (eq. 5-7), for per-step Rs (N, n, n), Qs (N, m, m),
    qs (N, m), ws (N, m). Returns (K, ff, S_0, V_0, k_singular): k_singular >= 0 is the step whose
    R_k + B'S_{k+1}B is singular (-1: none)."""
    A, B, Rs, Qs, qs, S_N, V_N, ws = map(_array, (A, B, Rs, Qs, qs, S_N, V_N, ws))
    m, n = B.shape
    N = Rs.shape[0]
    for name, a, shape in (("A", A, (m, m)), ("R", Rs, (N, n, n)), ("Q", Qs, (N, m, m)), ("q", qs, (N, m)),
                           ("S_N", S_N, (m, m)), ("V_N", V_N, (m,)), ("w", ws, (N, m))):
        _shape(name, a, shape)
    warm_up()
    return _riccati(A, B, Rs, Qs, qs, S_N, V_N, ws, bool(affine))


def clipped_closed_loop(A, B, x0, steps: int, planK, planff, j0: int, Kx, c0, dc, acc_min: float,
                        acc_max: float, dt: float):
    """The prediction of receding.GroupTracker._predict: x = (s, v) of n vehicles, x+ = A x + B u with
    u = ff_j - K_j x for the plan steps j = j0.. (planK (W, n, 2n), planff (W, n)), then the nominal
    law u = c0 - k dc - Kx x; u clipped to [max(acc_min, -v/dt), acc_max]. Returns X (steps+1, 2n)
    and U (steps, n)."""
    A, B, x0, planK, planff, Kx, c0, dc = map(_array, (A, B, x0, planK, planff, Kx, c0, dc))
    n = c0.shape[0]
    W = planK.shape[0]
    for name, a, shape in (("A", A, (2 * n, 2 * n)), ("B", B, (2 * n, n)), ("x0", x0, (2 * n,)),
                           ("plan K", planK, (W, n, 2 * n)), ("plan ff", planff, (W, n)), ("Kx", Kx, (n, 2 * n)),
                           ("dc", dc, (n,))):
        _shape(name, a, shape)
    warm_up()
    return _closed_loop(A, B, x0, int(steps), planK, planff, int(j0), Kx, c0, dc, float(acc_min),
                        float(acc_max), float(dt))


def _lu_solve(G, rhs, out):
    """out = G^-1 rhs by Gaussian elimination with partial pivoting (G, rhs overwritten).
    Returns False when a pivot is exactly zero (G singular), as LAPACK's gesv reports."""
    n = G.shape[0]
    c = rhs.shape[1]
    for p in range(n):
        piv = p
        big = abs(G[p, p])
        for i in range(p + 1, n):
            if abs(G[i, p]) > big:
                big, piv = abs(G[i, p]), i
        if big == 0.0:
            return False
        if piv != p:
            for j in range(n):
                G[p, j], G[piv, j] = G[piv, j], G[p, j]
            for j in range(c):
                rhs[p, j], rhs[piv, j] = rhs[piv, j], rhs[p, j]
        for i in range(p + 1, n):
            f = G[i, p] / G[p, p]
            for j in range(p + 1, n):
                G[i, j] -= f * G[p, j]
            for j in range(c):
                rhs[i, j] -= f * rhs[p, j]
    for i in range(n - 1, -1, -1):
        for j in range(c):
            acc = rhs[i, j]
            for q in range(i + 1, n):
                acc -= G[i, q] * out[q, j]
            out[i, j] = acc / G[i, i]
    return True


def _col_nonzeros(M):
    """(rows, count): rows[j, :count[j]] are the rows where column j of M is non-zero."""
    r, c = M.shape
    rows = np.empty((c, r), dtype=np.int64)
    count = np.zeros(c, dtype=np.int64)
    for j in range(c):
        for i in range(r):
            if M[i, j] != 0.0:
                rows[j, count[j]] = i
                count[j] += 1
    return rows, count


def _riccati(A, B, Rs, Qs, qs, S_N, V_N, ws, affine):
    """Products with A and B skip their zero entries (the string models' A and B have two non-zeros
    per column), so a step costs ~m^2 n instead of ~m^3: S Acl is formed as S A - (S B) K."""
    N = Rs.shape[0]
    m, n = B.shape
    a_rows, a_cnt = _col_nonzeros(A)  # column j of A
    b_rows, b_cnt = _col_nonzeros(B)  # column j of B
    bt_rows, bt_cnt = _col_nonzeros(B.T.copy())  # row i of B
    K = np.empty((N, n, m))
    ff = np.empty((N, n))
    S = S_N.copy()
    V = V_N.copy()
    SB = np.empty((m, n))
    G = np.empty((n, n))
    rhs = np.empty((n, m + 1))
    sol = np.empty((n, m + 1))
    Vw = np.empty(m)
    Acl = np.empty((m, m))
    SAcl = np.empty((m, m))
    T = np.empty((m, m))
    for k in range(N - 1, -1, -1):
        for i in range(m):
            for j in range(n):
                acc = 0.0
                for t in range(b_cnt[j]):
                    q = b_rows[j, t]
                    acc += S[i, q] * B[q, j]
                SB[i, j] = acc
            acc = V[i]
            if affine:
                for q in range(m):
                    acc -= S[i, q] * ws[k, q]
            Vw[i] = acc
        for i in range(n):
            for j in range(n):
                acc = Rs[k, i, j]
                for t in range(b_cnt[i]):
                    q = b_rows[i, t]
                    acc += B[q, i] * SB[q, j]
                G[i, j] = acc
            for j in range(m):  # B'SA = (SB)'A
                acc = 0.0
                for t in range(a_cnt[j]):
                    q = a_rows[j, t]
                    acc += SB[q, i] * A[q, j]
                rhs[i, j] = acc
            acc = 0.0
            for t in range(b_cnt[i]):
                q = b_rows[i, t]
                acc += B[q, i] * Vw[q]
            rhs[i, m] = acc
        if not _lu_solve(G, rhs, sol):
            return K, ff, S, V, k
        for i in range(n):
            for j in range(m):
                K[k, i, j] = sol[i, j]
            ff[k, i] = sol[i, m]
        for i in range(m):
            for j in range(m):
                acc = A[i, j]
                for t in range(bt_cnt[i]):
                    q = bt_rows[i, t]
                    acc -= B[i, q] * K[k, q, j]
                Acl[i, j] = acc
                acc = 0.0  # (S Acl)_ij = (S A)_ij - (SB K)_ij
                for t in range(a_cnt[j]):
                    q = a_rows[j, t]
                    acc += S[i, q] * A[q, j]
                for q in range(n):
                    acc -= SB[i, q] * K[k, q, j]
                SAcl[i, j] = acc
        for i in range(m):  # V = q_k + Acl' Vw; T = A' S Acl
            acc = qs[k, i]
            for q in range(m):
                acc += Acl[q, i] * Vw[q]
            V[i] = acc
            for j in range(m):
                acc = 0.0
                for t in range(a_cnt[i]):
                    q = a_rows[i, t]
                    acc += A[q, i] * SAcl[q, j]
                T[i, j] = acc
        for i in range(m):  # S = Q_k + T, symmetrised
            for j in range(i, m):
                sym = 0.5 * ((Qs[k, i, j] + T[i, j]) + (Qs[k, j, i] + T[j, i]))
                S[i, j] = sym
                S[j, i] = sym
    return K, ff, S, V, -1


def _closed_loop(A, B, x0, steps, planK, planff, j0, Kx, c0, dc, acc_min, acc_max, dt):
    """The loop of clipped_closed_loop."""
    n = c0.shape[0]
    m = 2 * n
    X = np.empty((steps + 1, m))
    U = np.empty((steps, n))
    X[0] = x0
    W = planK.shape[0]
    for k in range(steps):
        j = j0 + k
        for i in range(n):
            if j < W:
                u = planff[j, i]
                for q in range(m):
                    u -= planK[j, i, q] * X[k, q]
            else:
                u = c0[i] - k * dc[i]
                for q in range(m):
                    u -= Kx[i, q] * X[k, q]
            lo = max(acc_min, -X[k, n + i] / dt)
            if u < lo:
                u = lo
            if u > acc_max:
                u = acc_max
            U[k, i] = u
        for i in range(m):
            acc = 0.0
            for q in range(m):
                acc += A[i, q] * X[k, q]
            for q in range(n):
                acc += B[i, q] * U[k, q]
            X[k + 1, i] = acc
    return X, U


def warm_up() -> None:
    """Import numba and compile the loops, or load them from its disk cache (once per process)."""
    if not _loaded:
        _load()


def _exercise() -> None:
    """One call of each loop with the argument types the wrappers pass: this is what compiles them."""
    m, n = 4, 2
    A, B = np.eye(m), np.ones((m, n))
    K, ff, _, _, _ = _riccati(A, B, np.ones((3, n, n)), np.ones((3, m, m)), np.ones((3, m)), np.eye(m),
                              np.zeros(m), np.zeros((3, m)), False)
    _closed_loop(A, B, np.zeros(m), 4, K, ff, 0, K[0].copy(), np.zeros(n), np.zeros(n), params.ACC_MIN,
                 params.ACC_MAX, params.DT)


if __name__ == "__main__":
    warm_up()
