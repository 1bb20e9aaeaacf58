"""Virtual time for the simulated rig: sleeping advances it at once, or at ``speed`` × real time."""

from __future__ import annotations

import time


class VirtualClock:
    """A clock whose ``sleep`` advances virtual time instantly (``speed=None``) or paced.

    With ``speed = X`` the clock keeps virtual time at X times real time, measured from the
    moment pacing starts, so a demo or an interruption test sees a run unfold live.
    """

    def __init__(self, t_s: float = 0.0, speed: float | None = None):
        if speed is not None and not speed > 0:
            raise ValueError("speed must be positive")
        self._t_s = float(t_s)
        self.speed = speed
        self._real0 = time.perf_counter()
        self._virtual0 = self._t_s

    def now(self) -> float:
        return self._t_s

    def sleep(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError("cannot sleep a negative time")
        self._t_s += duration_s
        if self.speed is not None:
            target = self._real0 + (self._t_s - self._virtual0) / self.speed
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)

    def set(self, t_s: float) -> None:
        """Jump to ``t_s`` (resume restores the virtual time of the last finished step)."""
        self._t_s = float(t_s)
        self._real0 = time.perf_counter()
        self._virtual0 = self._t_s
