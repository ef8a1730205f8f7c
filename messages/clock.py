"""The clock every process reads simulated time from. No control decision reads the wall clock.

- `LockstepClock`: simulated time is whatever the harness's last `Tick`/`Sense` said; it only moves
  when the harness advances it, so runs are deterministic whatever the real latency.
- `WallClock`: simulated time = (wall time - epoch) x speed. The harness fixes `epoch` at start and
  gives it to every process, so all agree (one host, or hosts synchronised by NTP/PTP).
"""

from __future__ import annotations

import threading
import time

CLOCKS = ("lockstep", "realtime")
# How far ahead of a receiver's clock a message's own time may be: realtime hosts' clocks differ by
# their NTP error (ms on a LAN). Beyond it a message is refused as "future" (a forgery, a broken
# clock): a command dated later would count as fresh for ever, a BSM would move the RSU's period.
CLOCK_SKEW_TOL_S = 0.05  # s


class LockstepClock:
    """Simulated time, advanced by the lockstep protocol."""

    mode = "lockstep"
    skew_tol_s = CLOCK_SKEW_TOL_S  # sim s (nothing is delivered before its time in lockstep)

    def __init__(self, t: float = 0.0):
        self._t = float(t)

    def now(self) -> float:
        return self._t

    def advance(self, t: float) -> None:
        if t > self._t:
            self._t = float(t)


class WallClock:
    """Simulated time paced to the wall clock; `speed` > 1 runs faster than real time."""

    mode = "realtime"

    def __init__(self, epoch: float, speed: float = 1.0):
        if not speed > 0:
            from messages.errors import UserError

            raise UserError("speed", "a number > 0", speed)
        self.epoch = float(epoch)
        self.speed = float(speed)
        self.skew_tol_s = CLOCK_SKEW_TOL_S * self.speed  # sim s: the hosts' clock error at this speed

    def now(self) -> float:
        return max(0.0, (time.time() - self.epoch) * self.speed)

    def advance(self, t: float) -> None:  # the wall clock advances itself
        pass

    def sleep_until(self, t: float, stop: threading.Event | None = None) -> None:
        """Sleep until simulated time t (returns early if `stop` is set)."""
        wait = (t - self.now()) / self.speed
        if wait > 0:
            if stop is not None:
                stop.wait(wait)
            else:
                time.sleep(wait)
