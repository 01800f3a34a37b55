"""The simulator host's shared virtual clock.

Every simulated process (table motion, heater lag, later CAN bus time) reads and advances this one
clock, so a run can report the cycle time it would take on real hardware (``now_s()`` at the end).

``time_scale``:
  * ``0`` -- instant: virtual time moves only when a model or a caller advances it (a move that
    takes 4.2 s on the real table completes at once in wall time and adds 4.2 s here);
  * ``1`` -- real time: virtual time follows the wall clock (plus any explicit ``advance``);
  * any other positive value runs virtual time that many times faster than the wall clock.
"""
from __future__ import annotations

import asyncio
import threading
import time


class VirtualClock:
    """Virtual seconds since the simulator host started."""

    def __init__(self, time_scale: float = 0.0):
        if time_scale < 0:
            raise ValueError(f"time_scale must be >= 0, got {time_scale!r}")
        self.time_scale = float(time_scale)
        self._offset_s = 0.0
        self._wall0 = time.monotonic()
        self._lock = threading.RLock()

    @property
    def instant(self) -> bool:
        """True when time passes only by explicit advances (time_scale 0)."""
        return self.time_scale == 0.0

    def now_s(self) -> float:
        with self._lock:
            return self._offset_s + self.time_scale * (time.monotonic() - self._wall0)

    def advance(self, dt_s: float) -> float:
        """Jump virtual time forward by ``dt_s`` without waiting; returns the new ``now_s()``."""
        if dt_s < 0:
            raise ValueError(f"cannot advance the clock by a negative dt_s={dt_s!r}")
        with self._lock:
            self._offset_s += dt_s
            return self.now_s()

    def advance_to(self, t_s: float) -> float:
        """Advance to virtual time ``t_s`` if it lies ahead (never goes back)."""
        with self._lock:
            now = self.now_s()
            if t_s > now:
                self._offset_s += t_s - now
            return self.now_s()

    def sleep(self, dt_s: float) -> None:
        """Let ``dt_s`` virtual seconds pass: instant (advance) at time_scale 0, else a wall wait."""
        if self.instant:
            self.advance(dt_s)
        else:
            time.sleep(dt_s / self.time_scale)

    async def async_sleep(self, dt_s: float) -> None:
        """``sleep`` for code running on the simulator host's event loop."""
        if self.instant:
            self.advance(dt_s)
        else:
            await asyncio.sleep(dt_s / self.time_scale)
