"""The progress line of a DEM scene while it computes (``labflux run`` shows it under its bar)."""

from __future__ import annotations

import math
import time

from labflux import physics


class SceneProgressLine:
    """Turns the runner's per-chunk callback into a line: simulated time, Φ's error against the
    target, and the wall time left, extrapolated with the error falling as 1/√(window)."""

    def __init__(self, scene, emit, clock=None):
        self.scene, self.emit = scene, emit
        self.clock = clock or time.perf_counter
        self.t0 = self.clock()
        self._first = None  # (wall, simulated time) at the first report: the settle is behind it

    def settle(self, t_s: float, settle_s: float) -> None:
        """While the bed settles (hole closed): how far, and the time left at the pace so far."""
        wall = self.clock() - self.t0
        left = wall * (settle_s - t_s) / t_s if t_s > 0 else math.inf
        line = f"DEM {self.scene.name}: settling the bed, {t_s:.2f} of {settle_s:.2f} s"
        if math.isfinite(left):
            line += f", about {_fmt_wall(left)} left"
        self.emit(line)

    def __call__(self, eng, est) -> None:
        wall = self.clock() - self.t0
        if self._first is None:
            self._first = (wall, eng.t)
        w0, t0 = self._first
        wall_per_sim_s = (wall - w0) / (eng.t - t0) if eng.t > t0 else wall / max(eng.t, 1e-12)
        target = self.scene.run.target_precision
        line = f"DEM {self.scene.name}: {eng.t:.2f} s simulated"
        if est.counted > 0 and math.isfinite(est.relative_error):
            m = physics.grain_mass_kg(self.scene.d_m, self.scene.grains.density_kg_m3)
            line += f", Φ = {est.rate_per_s * m * 1e3:.2f} g/s, error {100 * est.relative_error:.1f} %"
            if target is not None:
                line += f" (target {100 * target:.1f} %)"
                if est.relative_error > target and est.window_s > 0:
                    more_s = est.window_s * ((est.relative_error / target) ** 2 - 1.0)
                    left_s = min(more_s, max(self.scene.run.max_duration_s - eng.t, 0.0)) * wall_per_sim_s
                    line += f", about {_fmt_wall(left_s)} left"
        line += f", {_fmt_wall(wall)} so far"
        self.emit(line)


def _fmt_wall(s: float) -> str:
    return f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"
