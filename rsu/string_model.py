"""The vehicle string, eq. 1-2: double integrators in merge order, discretised exactly.

Each vehicle is p' = v, v' = u (eq. 1). With the input held over a step dt (zero-order hold)
the exact discrete model is p+ = p + v dt + u dt^2/2, v+ = v + u dt.

Two equivalent coordinate sets are provided:

* full (eq. 2): x = (p_1..p_n, v_1..v_n), y = C x + d with the n-1 gaps and the n speeds;
  d holds the vehicle lengths, so a gap is bumper to bumper: g_i = p_{i-1} - p_i - L_{i-1}.
* reduced: z = (g, v), 2n-1 states (2n with a lead gap) and C = I. The cost of eq. 3 only
  sees y, and y evolves on its own, so the reduced model gives the same optimum with fewer
  states. It also makes the DARE well posed (the common position mode is unobservable).

Vehicle 0 is the first in merge order. An optional exogenous predecessor (the last vehicle of
the previous group, or whatever precedes the group in the merge lane) adds the lead gap
g_0 = p_pred - p_0 - L_pred; its speed is predicted constant and enters as the known affine
term w = (dt v_pred, 0, ..., 0) of z+ = A z + B u + w.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["FullModel", "ReducedModel", "full_model", "reduced_model", "reduced_state"]


@dataclass(frozen=True)
class FullModel:
    """x+ = A x + B u, y = C x + d (eq. 2)."""

    A: np.ndarray  # (2n, 2n)
    B: np.ndarray  # (2n, n)
    C: np.ndarray  # (n-1 [+1], 2n)
    n: int
    dt: float


@dataclass(frozen=True)
class ReducedModel:
    """z+ = A z + B u + w_unit * v_pred, z = (gaps, speeds), C = I."""

    A: np.ndarray  # (m, m)
    B: np.ndarray  # (m, n)
    w_unit: np.ndarray  # (m,) affine term per unit predecessor speed (zero without a lead)
    n: int
    n_gaps: int
    lead: bool
    dt: float

    @property
    def m(self) -> int:
        return self.n_gaps + self.n


def _frozen(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)  # the models are cached and shared: nobody may change them


@lru_cache(maxsize=256)
def full_model(n: int, dt: float, lead: bool = False) -> FullModel:
    """Exact ZOH discretisation of n double integrators; C gives gaps then speeds.

    With `lead`, C's first row is -p_0 (the predecessor's position enters the offset d).
    Cached (the controllers ask for the same few models thousands of times); arrays read-only.
    """
    fm = _full_model(n, dt, lead)
    _frozen(fm.A, fm.B, fm.C)
    return fm


def _full_model(n: int, dt: float, lead: bool) -> FullModel:
    eye = np.eye(n)
    A = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
    B = np.vstack([0.5 * dt * dt * eye, dt * eye])
    rows = []
    if lead:
        r = np.zeros(2 * n)
        r[0] = -1.0
        rows.append(r)
    for i in range(1, n):
        r = np.zeros(2 * n)
        r[i - 1], r[i] = 1.0, -1.0
        rows.append(r)
    for i in range(n):
        r = np.zeros(2 * n)
        r[n + i] = 1.0
        rows.append(r)
    return FullModel(A=A, B=B, C=np.array(rows).reshape(-1, 2 * n), n=n, dt=dt)


def full_output_offset(
    lengths: np.ndarray, pred_p: float | None = None, pred_len: float = 0.0
) -> np.ndarray:
    """d in y = C x + d: minus the leader's length for each gap (+ p_pred - L_pred for a lead)."""
    lengths = np.asarray(lengths, dtype=float)
    n = lengths.size
    d = [] if pred_p is None else [pred_p - pred_len]
    d.extend(-lengths[:-1])
    d.extend([0.0] * n)
    return np.asarray(d, dtype=float)


@lru_cache(maxsize=256)
def reduced_model(n: int, dt: float, lead: bool = False) -> ReducedModel:
    """Exact ZOH model in (gaps, speeds); gap i (follower i) uses v_{i-1} - v_i and u_{i-1} - u_i.
    Cached like `full_model`; arrays read-only."""
    mdl = _reduced_model(n, dt, lead)
    _frozen(mdl.A, mdl.B, mdl.w_unit)
    return mdl


def _reduced_model(n: int, dt: float, lead: bool) -> ReducedModel:
    off = 1 if lead else 0
    ng = n - 1 + off
    m = ng + n
    A = np.eye(m)
    B = np.zeros((m, n))
    h2 = 0.5 * dt * dt
    w = np.zeros(m)
    if lead:
        A[0, ng] = -dt
        B[0, 0] = -h2
        w[0] = dt
    for i in range(1, n):
        row = off + i - 1
        A[row, ng + i - 1] += dt
        A[row, ng + i] -= dt
        B[row, i - 1] = h2
        B[row, i] = -h2
    for i in range(n):
        B[ng + i, i] = dt
    return ReducedModel(A=A, B=B, w_unit=w, n=n, n_gaps=ng, lead=lead, dt=dt)


def reduced_state(
    p: np.ndarray,
    v: np.ndarray,
    lengths: np.ndarray,
    pred_p: float | None = None,
    pred_len: float = 0.0,
) -> np.ndarray:
    """z = (g, v) for vehicles given in merge order; works on stacks (..., n) too."""
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    lengths = np.asarray(lengths, dtype=float)
    gaps = p[..., :-1] - p[..., 1:] - lengths[..., :-1]
    parts = [gaps, v]
    if pred_p is not None:
        g0 = np.asarray(pred_p - pred_len, dtype=float) - p[..., :1]
        parts.insert(0, g0)
    return np.concatenate(parts, axis=-1)
