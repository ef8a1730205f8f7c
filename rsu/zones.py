"""Ramp-level data collection (paper III-A): zones, mainline buffer (eq. 4), ramp leader.

Coordinates: s in metres along each vehicle's path, 0 at the merge point, negative upstream.

* Ramp buffer: [trigger_s - ramp_buffer_len, trigger_s]; the control zone is
  [trigger_s, 0]; the merging area is [0, merge_length].
* Mainline buffer (eq. 4): L_main = (q_main / q_suggested) n / d_main, n = ramp vehicles of
  the group. It ends at the mainline point whose ETA to the merge equals the ramp leader's
  (the leader accelerating at a_nominal to the desired speed, mainline vehicles at their
  measured mean speed), so that the group's mainline vehicles are those that arrive at the
  merge interleaved with its ramp vehicles; vehicles downstream of it arrive first and are
  the group's predecessors. d_main is measured (lane-0 vehicles in `density_window_m` before
  the merge point), falling back to q_main / v_main with fewer than two vehicles.
* Ramp leader (paper III): the first ramp vehicle that has not passed the buffer's
  downstream boundary and is not controlled -- the leading ramp vehicle if no ramp vehicle is
  controlled, else the first one behind the last controlled ramp vehicle. Ramp vehicles
  already past the trigger but before the merge when first seen (e.g. after an RSU restart)
  are taken as leaders too, so they trigger a decision at once rather than go unnoticed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from . import params
from .errors import ParameterError
from .merge_order import eta_to_merge

__all__ = ["Zones", "main_buffer_length", "main_buffer_end", "ramp_leader", "mainline_density"]

DENSITY_WINDOW_M = 1000.0  # m  lane-0 stretch before the merge over which d_main is measured
#                            (a run passes min(this, its mainline's upstream length))


@dataclass(frozen=True)
class Zones:
    trigger_s: float = params.RAMP_TRIGGER_S  # m  downstream boundary of the ramp buffer
    ramp_buffer_len: float = params.RAMP_BUFFER_LEN  # m
    merge_length: float = params.MERGE_LENGTH  # m  merging area [0, merge_length]
    density_window_m: float = DENSITY_WINDOW_M  # m  lane-0 window for measuring d_main
    main_buffer_max_m: float = 2000.0  # m         cap on L_main
    main_buffer_end_s: float | None = None  # m    fixed mainline buffer end (None: ETA rule)

    def validate(self, prefix: str = "zones.") -> None:
        if not (math.isfinite(self.trigger_s) and self.trigger_s < 0):
            raise ParameterError(prefix + "trigger_s", "a position < 0 m (upstream of the merge)", self.trigger_s)
        if not (math.isfinite(self.ramp_buffer_len) and self.ramp_buffer_len > 0):
            raise ParameterError(prefix + "ramp_buffer_len", "a length > 0 m", self.ramp_buffer_len)
        if not (math.isfinite(self.merge_length) and self.merge_length > 0):
            raise ParameterError(prefix + "merge_length", "a length > 0 m", self.merge_length)
        if not self.density_window_m > 0:
            raise ParameterError(prefix + "density_window_m", "a length > 0 m", self.density_window_m)
        if not self.main_buffer_max_m > 0:
            raise ParameterError(prefix + "main_buffer_max_m", "a length > 0 m", self.main_buffer_max_m)
        if self.main_buffer_end_s is not None and not self.main_buffer_end_s < 0:
            raise ParameterError(prefix + "main_buffer_end_s", "a position < 0 m or null", self.main_buffer_end_s)

    @property
    def ramp_buffer(self) -> tuple[float, float]:
        return (self.trigger_s - self.ramp_buffer_len, self.trigger_s)


def main_buffer_length(q_main: float, q_suggested: float, n_ramp: int, d_main: float, cap: float) -> float:
    """Eq. 4: L_main = (q_main / q_suggested) n / d_main, metres (capped at `cap`)."""
    if q_suggested <= 0:
        raise ParameterError("q_suggested", "a flow > 0 veh/s", q_suggested)
    if d_main <= 0:
        return cap
    return min(cap, (q_main / q_suggested) * n_ramp / d_main)


def mainline_density(s_main: Sequence[float], window_m: float) -> float | None:
    """Vehicles per metre among lane-0 positions in [-window_m, 0]; None if fewer than two."""
    k = sum(1 for s in s_main if -window_m <= s <= 0.0)
    return k / window_m if k >= 2 else None


def main_buffer_end(zones: Zones, leader_s: float, leader_v: float, v_main: float, v_des: float, a_nom: float) -> float:
    """Mainline point whose ETA to the merge equals the ramp leader's (or the fixed setting)."""
    if zones.main_buffer_end_s is not None:
        return zones.main_buffer_end_s
    eta = eta_to_merge(leader_s, leader_v, v_des, a_nom)
    return -max(v_main, params.V_FLOW_FLOOR) * max(eta, 0.0)


def ramp_leader(
    ramp: Iterable[tuple[str, float]], controlled: set[str], last_controlled_s: float | None
) -> str | None:
    """Paper III: the first uncontrolled ramp vehicle behind the last controlled one (s < 0)."""
    best = None
    best_s = -math.inf
    for vid, s in ramp:
        if vid in controlled or s >= 0.0:
            continue
        if last_controlled_s is not None and s >= last_controlled_s:
            continue
        if s > best_s:
            best, best_s = vid, s
    return best
