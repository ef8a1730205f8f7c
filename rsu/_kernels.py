"""Compiled inner loops of the LQ trackers (numba): the backward Riccati recursion and the clipped
closed-loop forward pass.

Both are step-by-step recursions over small matrices (2n <= ~20), where numpy spends its time in
per-call overhead, not arithmetic: the RSU runs ~150 000 recursion steps per 300 s of Scenario 1.
The callers (lqt.finite_horizon, receding.GroupTracker._predict) state the laws; these functions
only run them, with plain loops: at these sizes they beat BLAS calls, and they compile in ~4 s
(the same code through numba's LAPACK/BLAS bindings took ~9 s). Compiled once per machine into
numba's disk cache: `python -m rsu._kernels` does it ahead (make setup), and the RSU loads them
before it goes live, so no control step pays a compile.
"""

from __future__ import annotations

import numpy as np
from numba import njit


def kernel_array(a) -> np.ndarray:
    """A C-contiguous, writable float64 array: the one argument type the kernels are compiled for
    (a read-only or broadcast array would make numba compile them again, ~1 s each)."""
    a = np.ascontiguousarray(a, dtype=float)
    return a if a.flags.writeable else a.copy()


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def riccati_backward(A, B, Rs, Qs, qs, S_N, V_N, ws, affine):
    """Backward recursion of lqt.finite_horizon (eq. 5-7). Returns (K, ff, S_0, V_0, k_singular);
    k_singular >= 0 is the step whose R_k + B'S_{k+1}B is singular (-1: none).

    Products with A and B skip their zero entries (the string models' A and B have two non-zeros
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


@njit(cache=True)
def clipped_closed_loop(A, B, x0, steps, planK, planff, j0, Kx, c0, dc, acc_min, acc_max, dt):
    """Forward pass of receding.GroupTracker._predict: plan steps j0.. first (u = ff_j - K_j x),
    then the nominal law u = c0 - k dc - Kx x; u clipped to [max(acc_min, -v/dt), acc_max].
    x = (s, v) for n = len(c0) vehicles. Returns X (steps+1, 2n) and U (steps, n)."""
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
    """Compile (or load from the disk cache) both kernels, for the argument types lqt and receding
    pass them (C-contiguous, writable float64 arrays)."""
    m, n = 4, 2
    A, B = np.eye(m), np.ones((m, n))
    K, ff, _, _, _ = riccati_backward(A, B, np.ones((3, n, n)), np.ones((3, m, m)), np.ones((3, m)), np.eye(m),
                                      np.zeros(m), np.zeros((3, m)), False)
    clipped_closed_loop(A, B, np.zeros(m), 4, K, ff, 0, K[0].copy(), np.zeros(n), np.zeros(n), -3.0, 2.0, 0.1)


if __name__ == "__main__":
    warm_up()
