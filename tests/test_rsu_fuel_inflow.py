"""Fuel model (eq. 8) at hand-computed points; IDM (eq. 9-10) against closed forms and ODE solves."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rsu.errors import ParameterError
from rsu.fuel import fuel_ml, fuel_rate, ml_to_gal, mpg
from rsu.inflow import (
    IdmParams,
    default_q_suggested,
    hold_accel,
    idm_accel,
    idm_equilibrium_gap,
    idm_eta,
    t_proper,
)


def test_fuel_cruise_points():
    # 30 m/s: 0.1569 + 0.0245*30 - 0.0007415*900 + 0.00005975*27000 = 1.8378 mL/s
    assert fuel_rate(30.0, 0.0) == pytest.approx(1.8378, abs=1e-12)
    # 20 m/s: 0.1569 + 0.49 - 0.2966 + 0.478 = 0.8283 mL/s
    assert fuel_rate(20.0, 0.0) == pytest.approx(0.8283, abs=1e-12)
    assert fuel_rate(0.0, 0.0) == pytest.approx(0.1569)  # idle


def test_fuel_acceleration_term_and_braking():
    # 10 m/s, 1 m/s^2: cruise 0.1569+0.245-0.07415+0.05975 = 0.3875; accel 0.07224+0.9681+0.1075
    assert fuel_rate(10.0, 1.0) == pytest.approx(0.3875 + 1.14784, abs=1e-12)
    assert fuel_rate(10.0, -2.0) == pytest.approx(0.3875, abs=1e-12)  # no credit while braking
    v = np.array([10.0, 20.0])
    a = np.array([1.0, -1.0])
    assert fuel_ml(v, a, 0.5) == pytest.approx(0.5 * (0.3875 + 1.14784 + 0.8283))


def test_units():
    assert ml_to_gal(3785.411784) == pytest.approx(1.0)
    # 1 mile on 1/38 gallon is 38 mpg
    assert mpg(1609.344, 3785.411784 / 38.0) == pytest.approx(38.0)
    # cruising at 30 m/s: about 38 mpg
    assert mpg(30.0, fuel_rate(30.0, 0.0)) == pytest.approx(38.4, abs=0.1)
    assert mpg(100.0, 0.0) == math.inf


@pytest.mark.parametrize("v", [5.0, 15.0, 25.0, 30.0])
def test_idm_equilibrium_gap_closed_form(v):
    p = IdmParams()
    s_e = idm_equilibrium_gap(v, p)
    assert s_e == pytest.approx((p.s0 + v * p.T) / math.sqrt(1 - (v / p.v0) ** p.delta))
    assert idm_accel(v, s_e, 0.0, p) == pytest.approx(0.0, abs=1e-12)
    # a follower released near equilibrium behind a constant-speed leader settles there (ODE)
    def rhs(t, y):
        gap, vf = y
        return [v - vf, idm_accel(vf, gap, vf - v, p)]

    sol = solve_ivp(rhs, (0, 400), [s_e + 10.0, v], rtol=1e-9, atol=1e-9)
    assert sol.y[0, -1] == pytest.approx(s_e, rel=1e-4)


@pytest.mark.parametrize("v,gap,dv,want", [
    # Treiber, Hennecke & Helbing (2000) Table I (T 1.6 s, s0 2 m, a 0.73, b 1.67 m/s^2, delta 4), v0 = 32.99 m/s:
    # s* = 2 + 20 x 1.6 + 20 x 5 / (2 sqrt(0.73 x 1.67)) = 79.2846 m; a (1 - (20/32.99)^4 - (s*/30)^2)
    (20.0, 30.0, 5.0, 0.73 * (1 - (20 / 32.99) ** 4 - (79.28458 / 30.0) ** 2)),
    # leader pulling away: v T + v dv / (2 sqrt(a b)) < 0, so s* = s0 (Treiber's max(0, .))
    (10.0, 25.0, -15.0, 0.73 * (1 - (10 / 32.99) ** 4 - (2.0 / 25.0) ** 2)),
    (32.99, None, 0.0, 0.0),
])
def test_idm_accel_against_hand_values(v, gap, dv, want):
    assert idm_accel(v, gap, dv, IdmParams()) == pytest.approx(want, rel=1e-5, abs=1e-12)


def test_idm_eta_matches_ode_solution():
    p = IdmParams()
    def rhs(t, y):
        return [y[1], idm_accel(y[1], None, 0.0, p)]

    hit = lambda t, y: y[0] - (-200.0)
    hit.terminal = True
    sol = solve_ivp(rhs, (0, 100), [-350.0, 12.0], events=hit, rtol=1e-10, atol=1e-10)
    eta_ref = sol.t_events[0][0]
    assert idm_eta(-350.0, 12.0, -200.0, None, p, dt=0.05) == pytest.approx(eta_ref, rel=2e-3)
    # behind a slow leader it takes longer
    assert idm_eta(-350.0, 12.0, -200.0, (-320.0, 5.0, 5.0), p) > eta_ref


def test_t_proper_hold_and_default_rule():
    assert t_proper(2, 0.1) == pytest.approx(20.0)
    with pytest.raises(ParameterError, match="q_suggested"):
        t_proper(1, 0.0)
    # 100 m to go, 10 s left: target speed 10 m/s; at 15 m/s the hold law brakes at 0.5*(10-15)
    assert hold_accel(-300.0, 15.0, -200.0, 10.0, idm_a=1.0) == pytest.approx(-2.5)
    assert hold_accel(-300.0, 5.0, -200.0, 10.0, idm_a=0.3) == pytest.approx(0.3)  # IDM caps
    assert hold_accel(-210.0, 30.0, -200.0, 10.0, idm_a=1.0) == pytest.approx(-2.987)  # bound
    assert hold_accel(-300.0, 30.0, -200.0, 1.0, idm_a=1.0) == pytest.approx(1.0)  # late: IDM
    assert default_q_suggested(1600 / 3600) == pytest.approx(240 / 3600)  # floor
    assert default_q_suggested(1200 / 3600) == pytest.approx(600 / 3600)
    with pytest.raises(ParameterError, match="v"):
        idm_equilibrium_gap(40.0, IdmParams())
