"""The runtime's clocks: simulated time (every event handed over before its tick) and the wall
clock."""

from __future__ import annotations

import math
import time


# ----------------------------------------------------------------------------------- clocks
class SimClock:
    """Simulated time: it moves only when told (``sleep_until``), never by processing."""

    realtime = False

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        self._t = max(self._t, float(t))

    def wall(self, t: float) -> float:  # noqa: ARG002 - no wall clock behind it
        return math.nan


class WallClock:
    """The wall clock, mapped onto the stream's time: ``now() = t0 + (perf_counter() - w0)``.

    Args:
      t0: the stream time [s] that the moment of construction (or ``start``) maps to.
    """

    realtime = True

    def __init__(self, t0: float = 0.0) -> None:
        self.start(t0)

    def start(self, t0: float) -> None:
        """Restarts the mapping: now() is ``t0`` at this moment."""
        self.t0 = float(t0)
        self.w0 = time.perf_counter()

    def now(self) -> float:
        return self.t0 + (time.perf_counter() - self.w0)

    def wall(self, t: float) -> float:
        """The perf_counter() value at which stream time ``t`` comes."""
        return self.w0 + (float(t) - self.t0)

    def sleep_until(self, t: float) -> None:
        while True:
            dt = self.wall(t) - time.perf_counter()
            if dt <= 0:
                return
            time.sleep(min(dt, 0.05))
