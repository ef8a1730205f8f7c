"""LQ trackers against independent oracles: one stacked least-squares solve, scipy's DARE."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from rsu.lqt import dare_batched, finite_horizon, simulate, steady_feedforward, steady_state, tracking_terms
from rsu.string_model import full_model, full_output_offset, reduced_model, reduced_state


def _stacked_lsq(A, B, Qy, R, C, d, r, x0, N, Qn=None, w=None):
    """Oracle: minimise eq. 3 over all inputs at once, as one weighted least-squares problem.

    x_k = A^k x0 + sum_j A^(k-1-j) (B u_j + w); residuals sqrt(Q)(C x_k + d - r_k) for
    k = 0..N (Qn at N) and sqrt(R) u_k.
    """
    m, n = B.shape
    Qn = Qy if Qn is None else Qn
    w = np.zeros(m) if w is None else w
    Phi = np.zeros(((N + 1) * m, N * n))
    psi = np.zeros((N + 1) * m)
    Ak = [np.linalg.matrix_power(A, k) for k in range(N + 1)]
    for k in range(N + 1):
        psi[k * m:(k + 1) * m] = Ak[k] @ x0 + sum(Ak[k - 1 - j] @ w for j in range(k))
        for j in range(k):
            Phi[k * m:(k + 1) * m, j * n:(j + 1) * n] = Ak[k - 1 - j] @ B
    rows, rhs = [], []
    for k in range(N + 1):
        W = sla.sqrtm(Qn if k == N else Qy).real
        rows.append(W @ C @ Phi[k * m:(k + 1) * m])
        rhs.append(W @ (r[k] - d - C @ psi[k * m:(k + 1) * m]))
    Rh = sla.sqrtm(R).real
    for j in range(N):
        blk = np.zeros((n, N * n))
        blk[:, j * n:(j + 1) * n] = Rh
        rows.append(blk)
        rhs.append(np.zeros(n))
    U = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0].reshape(N, n)
    X = np.array([psi[k * m:(k + 1) * m] + Phi[k * m:(k + 1) * m] @ U.ravel() for k in range(N + 1)])
    return X, U


@pytest.mark.parametrize("n,N,seed", [(2, 5, 0), (3, 12, 1), (4, 30, 2), (5, 20, 3)])
def test_finite_horizon_matches_stacked_least_squares(n, N, seed):
    rng = np.random.default_rng(seed)
    dt = 0.1
    fm = full_model(n, dt)
    C = fm.C
    p = C.shape[0]
    Qy = np.diag(rng.uniform(0.01, 1.0, p))
    R = np.diag(rng.uniform(0.1, 1.0, n))
    L = rng.uniform(4.0, 6.0, n)
    d = full_output_offset(L)
    x0 = np.concatenate([-np.sort(rng.uniform(0, 200, n)), rng.uniform(10, 30, n)])
    r = np.tile(np.concatenate([rng.uniform(20, 60, n - 1), np.full(n, 33.0)]), (N + 1, 1))
    r += rng.normal(0, 1.0, r.shape)  # a time-varying reference too
    Qx, qx = tracking_terms(C, Qy, r, d)
    sol = finite_horizon(fm.A, fm.B, R, N, Qx, qx[:N], Qx, qx[N])
    X, U = simulate(fm.A, fm.B, sol.K, sol.ff, x0)
    Xo, Uo = _stacked_lsq(fm.A, fm.B, Qy, R, C, d, r, x0, N)
    assert np.allclose(U, Uo, rtol=1e-6, atol=1e-6 * np.abs(Uo).max())
    assert np.allclose(X, Xo, rtol=1e-6, atol=1e-6 * np.abs(Xo).max())


@pytest.mark.parametrize("n,N", [(2, 8), (4, 25)])
def test_affine_term_lead_gap_matches_least_squares(n, N):
    """Reduced model with the constant-speed predecessor (affine w) against the oracle."""
    rng = np.random.default_rng(7)
    mdl = reduced_model(n, 0.1, lead=True)
    Qy = np.diag(rng.uniform(0.01, 0.5, mdl.m))
    R = np.diag(rng.uniform(0.2, 1.0, n))
    z0 = np.concatenate([rng.uniform(-20, 80, mdl.n_gaps), rng.uniform(12, 33, n)])
    r = np.tile(np.concatenate([np.full(mdl.n_gaps, 40.0), np.full(n, 33.0)]), (N + 1, 1))
    w = mdl.w_unit * 28.0
    I = np.eye(mdl.m)
    Qx, qx = tracking_terms(I, Qy, r)
    sol = finite_horizon(mdl.A, mdl.B, R, N, Qx, qx[:N], Qx, qx[N], w)
    Z, U = simulate(mdl.A, mdl.B, sol.K, sol.ff, z0, w)
    Zo, Uo = _stacked_lsq(mdl.A, mdl.B, Qy, R, I, np.zeros(mdl.m), r, z0, N, w=w)
    assert np.allclose(U, Uo, rtol=1e-6, atol=1e-6 * np.abs(Uo).max())
    assert np.allclose(Z, Zo, rtol=1e-6, atol=1e-6 * np.abs(Zo).max())


def test_zoh_discretisation_is_exact():
    """One step of the model equals the closed-form double-integrator solution."""
    fm = full_model(3, 0.25)
    x = np.array([-10.0, -50.0, -90.0, 20.0, 25.0, 30.0])
    u = np.array([1.0, -2.0, 0.5])
    x1 = fm.A @ x + fm.B @ u
    assert np.allclose(x1[:3], x[:3] + x[3:] * 0.25 + 0.5 * u * 0.25**2)
    assert np.allclose(x1[3:], x[3:] + u * 0.25)
    mdl = reduced_model(3, 0.25, lead=True)
    z = reduced_state(x[:3], x[3:], np.full(3, 5.0), pred_p=20.0, pred_len=4.0)
    z1 = mdl.A @ z + mdl.B @ u + mdl.w_unit * 22.0
    z_ref = reduced_state(x1[:3], x1[3:], np.full(3, 5.0), pred_p=20.0 + 22.0 * 0.25, pred_len=4.0)
    assert np.allclose(z1, z_ref)


def test_receding_gains_equal_finite_horizon_far_from_end():
    mdl = reduced_model(4, 0.1)
    Q = np.diag([0.01, 0.02, 0.01, 0.11, 0.01, 0.11, 0.05])
    R = np.diag([0.44, 0.3, 0.44, 0.3])
    P, K, G = steady_state(mdl.A, mdl.B, Q, R)
    N = 3000
    sol = finite_horizon(mdl.A, mdl.B, R, N, Q, None, Q, np.zeros(mdl.m))
    assert np.allclose(sol.K[0], K, rtol=1e-8, atol=1e-10)
    assert np.allclose(sol.S0, P, rtol=1e-8, atol=1e-10)
    assert not np.allclose(sol.K[-1], K, rtol=1e-3)  # near the end they differ (sanity)
    # the steady feed-forward is the far-from-end feed-forward for a constant reference
    r = np.concatenate([np.full(3, 40.0), np.full(4, 33.0)])
    q = Q @ r
    sol = finite_horizon(mdl.A, mdl.B, R, N, Q, q, Q, q)
    _, ff = steady_feedforward(mdl.A, mdl.B, P, K, G, q)
    assert np.allclose(sol.ff[0], ff, rtol=1e-7)


def test_dare_terminal_is_a_fixed_point():
    """With S_N = P, V_N = V_ss the recursion stays put: time-invariant gains, exactly."""
    mdl = reduced_model(3, 0.1, lead=True)
    Q = np.diag(np.linspace(0.01, 0.2, mdl.m))
    R = np.diag([0.4, 0.3, 0.5])
    P, K, G = steady_state(mdl.A, mdl.B, Q, R)
    r = np.concatenate([np.full(mdl.n_gaps, 35.0), np.full(3, 33.0)])
    w = mdl.w_unit * 30.0
    V, ff = steady_feedforward(mdl.A, mdl.B, P, K, G, Q @ r, w)
    sol = finite_horizon(mdl.A, mdl.B, R, 200, Q, Q @ r, P, V, w)
    assert np.allclose(sol.K, K[None], atol=1e-10)
    assert np.allclose(sol.ff, ff[None], atol=1e-8)


def test_batched_dare_matches_scipy():
    rng = np.random.default_rng(3)
    mdl = reduced_model(5, 0.1, lead=True)
    Qs = np.array([np.diag(rng.uniform(0.005, 0.3, mdl.m)) for _ in range(6)])
    Rs = np.array([np.diag(rng.uniform(0.1, 1.0, 5)) for _ in range(6)])
    P = dare_batched(mdl.A, mdl.B, Qs, Rs)
    for i in range(6):
        ref = sla.solve_discrete_are(mdl.A, mdl.B, Qs[i], Rs[i])
        assert np.allclose(P[i], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_a_singular_step_raises_linalg_error():
    """R_k + B'S_{k+1}B singular (here R = 0 and S_N = 0) is an error, not a plan full of NaN."""
    fm = full_model(2, 0.1)
    with pytest.raises(np.linalg.LinAlgError, match="singular"):
        finite_horizon(fm.A, fm.B, np.zeros((2, 2)), 5, np.zeros((4, 4)), None, np.zeros((4, 4)), np.zeros(4))


def _direct_qp(A, B, Qs, qs, Rs, S_N, V_N, x0, w):
    """Oracle for time-varying weights: the inputs that minimise the stacked quadratic cost
    sum_k 1/2 x'Q_k x - q_k'x + 1/2 u'R_k u + 1/2 x_N'S_N x_N - V_N'x_N (x+ = A x + B u + w_k),
    by one linear solve."""
    m, n = B.shape
    N = len(Rs)
    Phi = np.zeros(((N + 1) * m, N * n))
    psi = np.zeros((N + 1) * m)
    x = x0.copy()
    psi[:m] = x
    for k in range(N):
        x = A @ x + w[k]
        psi[(k + 1) * m:(k + 2) * m] = x
        for j in range(k + 1):
            Phi[(k + 1) * m:(k + 2) * m, j * n:(j + 1) * n] = np.linalg.matrix_power(A, k - j) @ B
    Qbar = sla.block_diag(*Qs, S_N)
    qbar = np.concatenate([*qs, V_N])
    H = Phi.T @ Qbar @ Phi + sla.block_diag(*Rs)
    g = Phi.T @ (Qbar @ psi - qbar)
    U = np.linalg.solve(H, -g).reshape(N, n)
    return U


@pytest.mark.parametrize("m,n,N,seed", [(3, 1, 6, 0), (5, 2, 10, 1), (8, 3, 15, 2)])
def test_finite_horizon_with_dense_model_and_time_varying_weights_matches_a_direct_solve(m, n, N, seed):
    """A dense A, B (no string-model zeros; a few exact zeros put in) and per-step Q_k, q_k, R_k, w_k."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0, 0.4, (m, m)) + np.eye(m)
    B = rng.normal(0, 1.0, (m, n))
    A[rng.random((m, m)) < 0.2] = 0.0
    B[0, 0] = 0.0
    Qs = [(lambda F: F @ F.T)(rng.normal(size=(m, m))) + 0.1 * np.eye(m) for _ in range(N)]
    Rs = [np.diag(rng.uniform(0.2, 2.0, n)) for _ in range(N)]
    qs = [rng.normal(size=m) for _ in range(N)]
    S_N, V_N = np.eye(m) * 2.0, rng.normal(size=m)
    w = rng.normal(0, 0.1, (N, m))
    x0 = rng.normal(size=m)
    sol = finite_horizon(A, B, np.array(Rs), N, np.array(Qs), np.array(qs), S_N, V_N, w)
    X, U = simulate(A, B, sol.K, sol.ff, x0, w)
    Uo = _direct_qp(A, B, Qs, qs, Rs, S_N, V_N, x0, w)
    assert np.allclose(U, Uo, rtol=1e-7, atol=1e-8 * np.abs(Uo).max())


def _closed_loop_oracle(A, B, x0, steps, planK, planff, j0, Kx, c0, dc, acc_min, acc_max, dt):
    """The clipped closed loop written plainly in numpy (the law of receding._predict)."""
    n = len(c0)
    X, U = [np.array(x0, float)], []
    for k in range(steps):
        x = X[-1]
        j = j0 + k
        u = planff[j] - planK[j] @ x if j < len(planK) else c0 - k * dc - Kx @ x
        u = np.minimum(np.maximum(u, np.maximum(acc_min, -x[n:] / dt)), acc_max)
        U.append(u)
        X.append(A @ x + B @ u)
    return np.array(X), np.array(U)


@pytest.mark.parametrize("with_plan", [False, True])
def test_the_compiled_closed_loop_matches_the_plain_numpy_law(with_plan):
    """Both bounds and the no-reversing floor are hit (strong gains, a slow vehicle), the plan runs
    out inside the horizon, and the nominal law takes over with its time-varying offset."""
    from rsu._kernels import clipped_closed_loop

    rng = np.random.default_rng(3)
    n, dt, steps = 3, 0.1, 60
    fm = full_model(n, dt)
    Kx = rng.normal(0, 0.8, (n, 2 * n))
    c0, dc = rng.normal(0, 3.0, n), rng.normal(0, 0.05, n)
    W = 25 if with_plan else 0
    planK = rng.normal(0, 0.8, (W, n, 2 * n))
    planff = rng.normal(0, 3.0, (W, n))
    x0 = np.concatenate([[0.0, -30.0, -60.0], [0.4, 20.0, 31.0]])
    X, U = clipped_closed_loop(np.array(fm.A), np.array(fm.B), x0, steps, planK, planff, 4 if with_plan else 0,
                               Kx, c0, dc, -3.0, 2.0, dt)
    Xo, Uo = _closed_loop_oracle(fm.A, fm.B, x0, steps, planK, planff, 4 if with_plan else 0, Kx, c0, dc, -3.0, 2.0, dt)
    assert np.allclose(U, Uo, rtol=1e-12, atol=1e-12) and np.allclose(X, Xo, rtol=1e-12, atol=1e-9)
    assert (U == 2.0).any() and (U == -3.0).any()  # both bounds were active
    assert ((U > -3.0) & (U < 0.0) & np.isclose(U, -Xo[:-1, n:] / dt)).any()  # the no-reversing floor too


def test_the_compiled_lu_solve_pivots_takes_several_right_hand_sides_and_reports_singular_matrices():
    """Against numpy's LAPACK solve: a matrix that needs row swaps (zero leading pivot), and one that
    is singular only after elimination."""
    from rsu import _kernels

    _kernels.warm_up()
    G = np.array([[0.0, 2.0, 1.0], [1.0, 1.0, 0.0], [4.0, -1.0, 3.0]])
    rhs = np.arange(12.0).reshape(3, 4)
    out = np.empty((3, 4))
    assert _kernels._lu_solve(G.copy(), rhs.copy(), out)
    assert np.allclose(out, np.linalg.solve(G, rhs), rtol=1e-13, atol=1e-13)
    S = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 7.0], [3.0, 6.0, 1.0]])  # column 2 = 2 x column 1
    assert not _kernels._lu_solve(S, rhs.copy(), out)


def test_the_kernels_refuse_arrays_of_the_wrong_shape():
    """The compiled loops do not check bounds: the wrappers do, with the argument's name."""
    fm = full_model(2, 0.1)
    with pytest.raises(ValueError, match="S_N: expected shape"):
        finite_horizon(fm.A, fm.B, np.eye(2), 5, np.eye(4), None, np.eye(5), np.zeros(4))
    with pytest.raises(ValueError, match="V_N: expected shape"):
        finite_horizon(fm.A, fm.B, np.eye(2), 5, np.eye(4), None, np.eye(4), np.zeros(3))
    from rsu._kernels import clipped_closed_loop

    with pytest.raises(ValueError, match="x0: expected shape"):
        clipped_closed_loop(fm.A, fm.B, np.zeros(3), 5, np.empty((0, 2, 4)), np.empty((0, 2)), 0, np.zeros((2, 4)),
                            np.zeros(2), np.zeros(2), -3.0, 2.0, 0.1)


def test_processes_that_run_no_tracker_do_not_import_numba():
    """Agents and pool workers (and the CLI's other commands) stay light: numba loads on first use."""
    import subprocess
    import sys

    code = "import sys, vehicle_agent.process, sim_harness.cli; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
