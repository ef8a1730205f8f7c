"""Linear quadratic trackers: finite horizon (eq. 5-7) and receding horizon (converged gains).

Problem (eq. 3, written in state coordinates, with an optional known affine term w_k):

    min  sum_{k<N} [ 1/2 x_k' Q_k x_k - q_k' x_k + 1/2 u_k' R_k u_k ] + 1/2 x_N' S_N x_N - V_N' x_N
    s.t. x_{k+1} = A x_k + B u_k + w_k

For the tracker of eq. 3, Q_k = C'QC and q_k = C'Q r_k (y = Cx). Backward recursion
(eq. 5-7 with the affine term):

    G_k   = R_k + B' S_{k+1} B
    K_k   = G_k^-1 B' S_{k+1} A                                   (eq. 7, feedback)
    ff_k  = G_k^-1 B' (V_{k+1} - S_{k+1} w_k)                      (eq. 7, K^v_k V_{k+1})
    S_k   = Q_k + A' S_{k+1} (A - B K_k)                           (eq. 6)
    V_k   = q_k + (A - B K_k)' (V_{k+1} - S_{k+1} w_k)             (eq. 6)
    u_k   = -K_k x_k + ff_k

The feed-forward uses V_{k+1}: the paper prints V_i, a slip (see paper_results.json). Eq. 6 is
printed as S_i = C'QC + A'S_{i+1} - S_{i+1}B(R + B'S_{i+1}B)^-1 B'S_{i+1}A and called the
algebraic Riccati equation: the A of the second term and the A' of the third are missing, and
it is the Riccati difference equation; the form above is the standard one (it equals
C'QC + A'S_{k+1}A - A'S_{k+1}B G_k^-1 B'S_{k+1}A).

Terminal weight. eq. 5 leaves Q_N free. `terminal="dare"` (the project default) uses the
infinite-horizon value function: S_N = P (the DARE solution) and V_N = V_ss (the fixed point
of the V recursion). Then (S, V, K, ff) sit at their fixed point for every k, so the
finite-horizon prediction is exactly what the receding-horizon controller (converged gains)
will do -- the consistency the paper asks for in III-C. `terminal="q"` is eq. 3 literally
(S_N = C'QC, V_N = C'Q r_N); its gains are time-varying towards the end of the horizon (default
weights, 20 s, no predecessor: they differ from the converged ones by 0.3-0.5 % 10 s before the end and
7-8 % 5 s before it; with a predecessor in the cost, by 3 % and 11-12 %).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ._kernels import riccati_backward

__all__ = [
    "FiniteHorizon",
    "finite_horizon",
    "tracking_terms",
    "simulate",
    "steady_state",
    "steady_feedforward",
    "dare_batched",
]


@dataclass(frozen=True)
class FiniteHorizon:
    """Time-varying law u_k = -K[k] x_k + ff[k], k = 0..N-1, and the cost-to-go at k = 0."""

    K: np.ndarray  # (N, n, m)
    ff: np.ndarray  # (N, n)
    S0: np.ndarray  # (m, m)
    V0: np.ndarray  # (m,)


def _per_step(a: np.ndarray | None, N: int, shape: tuple[int, ...]) -> np.ndarray:
    if a is None:
        return np.zeros((N,) + shape)
    a = np.asarray(a, dtype=float)
    if a.shape == shape:
        return np.broadcast_to(a, (N,) + shape)
    if a.shape != (N,) + shape:
        raise ValueError(f"expected shape {shape} or {(N,) + shape}, got {a.shape}")
    return a


def finite_horizon(
    A: np.ndarray,
    B: np.ndarray,
    R: np.ndarray,
    N: int,
    Q: np.ndarray,
    q: np.ndarray | None,
    S_N: np.ndarray,
    V_N: np.ndarray,
    w: np.ndarray | None = None,
) -> FiniteHorizon:
    """Backward recursion (eq. 5-7) for time-varying Q_k, q_k, R_k, w_k (k < N); it runs compiled
    (rsu/_kernels.py), and the tests check it against a stacked least-squares and a direct QP solve."""
    m, n = B.shape
    Qs, qs = _per_step(Q, N, (m, m)), _per_step(q, N, (m,))
    Rs, ws = _per_step(R, N, (n, n)), _per_step(w, N, (m,))
    K, ff, S, V, k_bad = riccati_backward(A, B, Rs, Qs, qs, S_N, V_N, ws, w is not None)
    if k_bad >= 0:
        raise np.linalg.LinAlgError(f"finite_horizon: R_k + B'S_k+1 B is singular at k = {k_bad}")
    return FiniteHorizon(K=K, ff=ff, S0=S, V0=V)


def tracking_terms(
    C: np.ndarray, Qy: np.ndarray, r: np.ndarray, d: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(Q_x, q_x) for the stage cost 1/2 (Cx + d - r)' Qy (Cx + d - r); r, d may be (N, p)."""
    Qx = C.T @ Qy @ C
    e = np.asarray(r, dtype=float) - (0.0 if d is None else np.asarray(d, dtype=float))
    qx = e @ (Qy @ C)  # works for (p,) and (N, p): C' Qy e
    return Qx, qx


def simulate(
    A: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    ff: np.ndarray,
    x0: np.ndarray,
    w: np.ndarray | None = None,
    u_min: float = -np.inf,
    u_max: float = np.inf,
    v_index: np.ndarray | None = None,
    dt: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Forward pass of u_k = clip(-K_k x_k + ff_k) on x+ = A x + B u + w.

    The lower bound is max(u_min, -v/dt) for the speeds at `v_index` (a vehicle stops, it does
    not reverse). K may be (N, n, m) or one (n, m) gain with ff (N, n) or (n,).
    Returns X (N+1, m) and U (N, n).
    """
    ff = np.asarray(ff, dtype=float)
    N = ff.shape[0] if ff.ndim == 2 else K.shape[0]
    m, n = B.shape
    X = np.empty((N + 1, m))
    U = np.empty((N, n))
    X[0] = x0
    const_K = K.ndim == 2
    for k in range(N):
        Kk = K if const_K else K[k]
        fk = ff if ff.ndim == 1 else ff[k]
        u = fk - Kk @ X[k]
        lo = u_min
        if v_index is not None and dt is not None:
            lo = np.maximum(u_min, -X[k, v_index] / dt)
        u = np.minimum(np.maximum(u, lo), u_max)
        U[k] = u
        nxt = A @ X[k] + B @ u
        if w is not None:
            nxt += w if w.ndim == 1 else w[k]
        X[k + 1] = nxt
    return X, U


def steady_state(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Converged (receding-horizon) gains: P from scipy's DARE, K = G^-1 B'PA, G = R + B'PB."""
    P = sla.solve_discrete_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    G = R + B.T @ P @ B
    K = np.linalg.solve(G, B.T @ P @ A)
    return P, K, G


def steady_feedforward(
    A: np.ndarray,
    B: np.ndarray,
    P: np.ndarray,
    K: np.ndarray,
    G: np.ndarray,
    q: np.ndarray,
    w: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fixed point of the V recursion for constant q, w, and the matching feed-forward.

    V_ss = (I - Acl')^-1 (q - Acl' P w),  ff = G^-1 B' (V_ss - P w),  Acl = A - B K.
    """
    m = A.shape[0]
    w = np.zeros(m) if w is None else np.asarray(w, dtype=float)
    Acl = A - B @ K
    Pw = P @ w
    V = np.linalg.solve(np.eye(m) - Acl.T, q - Acl.T @ Pw)
    ff = np.linalg.solve(G, B.T @ (V - Pw))
    return V, ff


def dare_batched(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    tol: float = 1e-13,
    max_iter: int = 60,
) -> np.ndarray:
    """Stabilising DARE solutions for a stack of problems (structure-preserving doubling).

    Solves X = Q + A' X A - A' X B (R + B' X B)^-1 B' X A for every leading index, vectorised
    with numpy (one inverse and a few batched products per iteration; quadratic convergence).
    Chu, Fan, Lin & Wang (2004), "Structure-preserving algorithms for periodic discrete-time
    algebraic Riccati equations", Int. J. Control 77(8). Tests check it against scipy.
    """
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    nb, m = Q.shape[0], Q.shape[1]
    Ak = np.broadcast_to(A, (nb, m, m)).copy()
    Bb = np.broadcast_to(B, (nb,) + B.shape)
    Gk = Bb @ np.linalg.solve(R, np.swapaxes(Bb, 1, 2))  # B R^-1 B'
    Hk = Q.copy()
    eye = np.eye(m)
    for _ in range(max_iter):
        Winv = np.linalg.inv(eye + Gk @ Hk)
        WA = Winv @ Ak
        At = np.swapaxes(Ak, 1, 2)
        inc = At @ (Hk @ WA)
        Hk += inc
        scale = max(1.0, float(Hk.max()), float(-Hk.min()))
        if max(float(inc.max()), float(-inc.min())) < tol * scale:
            break
        Gk += Ak @ (Winv @ Gk) @ At
        Ak = Ak @ WA
    else:  # pragma: no cover - only for non-stabilisable input
        raise np.linalg.LinAlgError("dare_batched: doubling did not converge")
    Hk = 0.5 * (Hk + np.swapaxes(Hk, 1, 2))
    return Hk
