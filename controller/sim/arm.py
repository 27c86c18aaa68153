"""Piper-like 6-DoF arm under joint position control with velocity and acceleration limits.

Each joint tracks its target like the Piper's internal MOVE J servo: a proportional velocity demand
``gain · (target − q)``, capped at ``max_velocity_rad_s`` and reached no faster than
``max_accel_rad_s2``. Targets arrive at the teleoperation rate (30 Hz); this smooths them into the
continuous motion the 200 Hz joint feedback reports.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from controller.config_loader import require


@dataclass(frozen=True, slots=True)
class ArmConfig:
    gain_per_s: float = 18.0
    """Position-loop bandwidth: ~55 ms time constant, a 30 Hz target stream is followed smoothly."""
    max_velocity_rad_s: tuple[float, ...] = (2.5, 2.5, 2.5, 3.0, 3.0, 3.0)
    max_accel_rad_s2: tuple[float, ...] = (12.0, 12.0, 12.0, 20.0, 20.0, 20.0)

    def validate(self) -> None:
        require(self.gain_per_s > 0, "gain_per_s", "must be > 0")
        require(
            len(self.max_velocity_rad_s) == 6 and all(v > 0 for v in self.max_velocity_rad_s),
            "max_velocity_rad_s",
            "needs 6 positive values",
        )
        require(
            len(self.max_accel_rad_s2) == 6 and all(a > 0 for a in self.max_accel_rad_s2),
            "max_accel_rad_s2",
            "needs 6 positive values",
        )


class ArmSim:
    """Joint positions and velocities of the six arm joints."""

    def __init__(self, config: ArmConfig, initial_rad: Sequence[float]) -> None:
        config.validate()
        self.config = config
        self.q = [float(v) for v in initial_rad]
        self.qd = [0.0] * 6
        self.target = list(self.q)
        self.enabled = True
        self._limits = tuple(zip(range(6), config.max_velocity_rad_s, config.max_accel_rad_s2,
                                 (2.0 * a for a in config.max_accel_rad_s2), strict=True))

    def command(self, joints_rad: Sequence[float]) -> None:
        self.target = [float(v) for v in joints_rad]

    def stop(self) -> None:
        """Emergency stop: hold the present position, zero velocity."""
        self.target = list(self.q)
        self.qd = [0.0] * 6

    def step(self, dt_s: float) -> bool:
        """Advance by ``dt_s``; False when the arm was and stays at rest (nothing moved)."""
        if not self.enabled:
            self.qd = [0.0] * 6
            return False
        q, qd, target = self.q, self.qd, self.target
        if q == target and not any(qd):
            return False
        k = self.config.gain_per_s
        for i, vmax, amax, two_amax in self._limits:
            qi, vi, ti = q[i], qd[i], target[i]
            error = ti - qi
            if error == 0.0 and vi == 0.0:
                continue
            amax_dt = amax * dt_s
            # Decelerate in time: never demand more speed than can be braked away within the error
            # (min(vmax, ·) written out, same result).
            limit = (two_amax * abs(error)) ** 0.5
            limit = limit if limit < vmax else vmax
            demand = k * error
            if demand > limit:
                demand = limit
            elif demand < -limit:
                demand = -limit
            dv = demand - vi
            if dv > amax_dt:
                dv = amax_dt
            elif dv < -amax_dt:
                dv = -amax_dt
            vi += dv
            qi += vi * dt_s
            # abs(ti - qi) < 1e-7 and abs(vi) < amax_dt, as chained comparisons (same truth, NaN
            # included; no call): this runs for every moving joint at 250 Hz.
            if -1e-7 < ti - qi < 1e-7 and -amax_dt < vi < amax_dt:
                qi, vi = ti, 0.0  # settled: snap so the arm can rest exactly
            q[i], qd[i] = qi, vi
        return True
