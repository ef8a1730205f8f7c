"""Named model constants (SI units), with their sources.

Paper values come from Section IV of Zhao, Wu, Wang & Barth (see
`shared/reference/paper_results.json`, which converts the US units). Everything else is a
design choice of this project and says so.
"""

from __future__ import annotations

# --- Paper, Section IV (converted: 1 mph = 0.44704 m/s, 1 ft/s^2 = 0.3048 m/s^2) ---------
V_DESIRED = 32.99  # m/s   desired mainline/merging speed, 73.8 mph
V_RAMP_ENTRY = 14.98  # m/s ramp vehicles' speed entering the control zone, 33.5 mph
ACC_MAX = 2.499  # m/s^2   Acc_max = 8.2 ft/s^2
ACC_MIN = -2.987  # m/s^2  Acc_min = -9.8 ft/s^2
GAP_HEADWAY = 2.0  # s     Gap_min = 2 s x v_i0 (v_i0: the follower's speed when its control began:
#                            group formation, or the inflow hold of a held ramp leader)
MERGE_CAPACITY = 1800.0 / 3600.0  # veh/s/lane  merging-area capacity, 1800 pcu/h/ln

# --- Fuel model, eq. 8: f = b0 + b1 v + b2 v^2 + b3 v^3 + a (c0 + c1 v + c2 v^2) ------------
# f in mL/s, v in m/s, a in m/s^2. Constants used across public re-implementations of this
# polynomial model for CAV merging (Kamal et al. 2011, reused by Rios-Torres & Malikopoulos);
# the paper's reference [29] gives only the form.
FUEL_B0 = 0.1569  # mL/s
FUEL_B1 = 0.02450  # mL/m
FUEL_B2 = -0.0007415  # mL s/m^2
FUEL_B3 = 0.00005975  # mL s^2/m^3
FUEL_C0 = 0.07224  # mL s/m   (per m/s^2 of acceleration)
FUEL_C1 = 0.09681  # mL s^2/m^2 (per m/s^2, per m/s)
FUEL_C2 = 0.001075  # mL s^3/m^3 (per m/s^2, per (m/s)^2)
ML_PER_GALLON = 3785.411784  # mL/gal (US)
M_PER_MILE = 1609.344  # m/mi

# --- IDM (eq. 9-10): Treiber, Hennecke & Helbing (2000), Phys. Rev. E 62, 1805, Table I ----
# ("highway" set), except v0, which is the paper's desired speed. Used only to predict the ramp
# leader's ETA (a held leader's command, `hold_accel`, is clipped to the paper's limits).
IDM_V0 = V_DESIRED  # m/s  desired speed
IDM_T = 1.6  # s           desired time headway
IDM_S0 = 2.0  # m          minimum standstill spacing (bumper to bumper)
IDM_A = 0.73  # m/s^2      maximum acceleration
IDM_B = 1.67  # m/s^2      comfortable deceleration
IDM_DELTA = 4.0  # -       acceleration exponent

# --- Defaults chosen by this project (see rsu/controller.py ControlConfig) -----------------
DT = 0.1  # s              control step (SUMO step, BSM rate 10 Hz)
HORIZON_S = 20.0  # s      finite horizon of the merge-order prediction
VEHICLE_LENGTH = 5.0  # m  default vehicle length when a BSM carries none

# LQ weights (Q, R), tuned separately for mainline and ramp vehicles (paper III-B-2).
# Units: gap weight per m^2, speed weight per (m/s)^2, input weight per (m/s^2)^2; only the
# ratios matter. How they were chosen (`python -m rsu.tuning` reproduces the sweep):
# * Start from Bryson's rule, q = 1/e_max^2: e_max = 10 m of gap, 3 m/s of mainline speed,
#   1.5 m/s^2 of acceleration.
# * Ramp vehicles enter 18 m/s below the desired speed; with the mainline speed weight the
#   speed error dominates their cost and they sit at Acc_max. Their speed weight is lower
#   (e_max ~ 6 m/s), so the gap terms place them in their slot and the speed follows.
# * Gap weights are equal for both origins (the hard Gap_min binds either), and the gap
#   reference carries a margin (GAP_REF_MARGIN) so that a tracker approaching its reference
#   asymptotically does not sit on the hard constraint.
# The sweep runs the full controller in closed loop on 3+2, 4+3 and a dense 2+2 group. All
# nine candidates kept every Gap_min; this one spent the least time at an acceleration bound
# (3-5 % of commanded steps, vs 4-14 %) with fuel per km within 2.5 % of the best candidate.
Q_GAP_MAIN = 0.01  # 1/m^2
Q_GAP_RAMP = 0.01  # 1/m^2
Q_SPEED_MAIN = 0.11  # 1/(m/s)^2
Q_SPEED_RAMP = 0.03  # 1/(m/s)^2
R_ACCEL_MAIN = 0.44  # 1/(m/s^2)^2
R_ACCEL_RAMP = 0.44  # 1/(m/s^2)^2
PROGRESS_WEIGHT = 0.0  # -  rsu/merge_order.progress_penalty; 0 = the paper: an order scores its horizon fuel (eq. 8) alone
GAP_REF_MARGIN = 0.10  # -  the gap reference is (1 + margin) x Gap_min; 0 = the paper's r
GAP_REF_SPEED = V_DESIRED  # m/s  ... with Gap_min's speed floored at this (closed loop): a ramp
#                                vehicle that entered control slowly (v_i0 ~ 5-15 m/s) still gets the
#                                slot it needs at the merge speed, where SUMO's lane changer wants
#                                ~1.75 s x v + 2.5 m front and back (vType tau) to execute the merge

# Zones along the 1-D path coordinate s (0 = merge point, negative upstream): the defaults of an
# RSU started on its own (no --config). A harness run passes its scenario's zones instead (built-in
# scenarios: ramp buffer [-400, -250], control zone [-250, 0]; sim_harness.closed_loop.rsu_config).
# For a ramp of ~400 m: the first ~100 m are left to the entry, then a 100 m buffer zone and a
# 200 m control zone, which is what a ramp vehicle needs to reach the mainline speed at the
# paper's Acc_max from its 15 m/s entry speed ((33^2 - 15^2) / (2 x 2.5) = 173 m).
RAMP_TRIGGER_S = -200.0  # m  downstream boundary of the ramp buffer (decision trigger)
RAMP_BUFFER_LEN = 100.0  # m  ramp buffer [-300, -200]
MERGE_LENGTH = 300.0  # m     merging area [0, 300]: an acceleration lane of the order of
#                                AASHTO's lengths for a 70 mph freeway (design value)
V_FLOW_FLOOR = 1.0  # m/s  speed floor of the flow/speed ratios (density q/v, buffer length v x ETA):
#                           a stopped mainline would make them blow up
A_NOMINAL = 1.0  # m/s^2     nominal acceleration of a ramp vehicle, used only to place the
#                              mainline buffer at the ramp trigger's ETA-equivalent point
Q_SUGGESTED_MIN = 240.0 / 3600.0  # veh/s  floor of the default q_suggested rule: a common
#                                  minimum single-lane metering rate (one car per 15 s)
