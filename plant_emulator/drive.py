"""Drive model of the six legs: what a real force-controlled drive does with a command.

* the commanded force is held between cycles (zero-order hold) and saturated at the drive's
  force limit (``drive.force_limit_n``);
* optionally it passes a first-order lag ``tau f_dot = f_cmd - f`` (``drive.force_lag_s``,
  0 = off); over each integration step the plant receives the exact mean of the lagged force;
* the drive reports leg position and velocity as the wire carries them: rounded to
  ``position_resolution_m`` / ``velocity_resolution_m_s``, optionally with seeded Gaussian noise;
* each leg has a holding brake and a stopping ramp (:mod:`plant_emulator.brake`,
  :attr:`DrivenPlant.constraints`): a braked or ramping leg gets the force that imposes its leg
  velocity instead of the drive's. Per CiA 402 state (:mod:`plant_emulator.drive_state`, run by
  :mod:`plant_emulator.node`): operation enabled in mode CST -> free, the drive's force acts
  (after the brake-release time); quick stop / fault reaction -> the stopping ramp, then
  braked; every other state (and operation enabled in another mode) -> braked, drive force 0.
  With every leg free a period costs what it did before the brakes existed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plant_emulator.brake import LegConstraints
from plant_emulator.errors import StateError
from plant_emulator.params import DriveParams
from plant_emulator.plant import Plant

FloatArray = NDArray[np.float64]


def quantize(values: FloatArray, resolution: float) -> FloatArray:
    """Round to the nearest multiple of ``resolution`` (``0``: unchanged)."""
    if resolution <= 0:
        return values.copy()
    return np.round(values / resolution) * resolution


class LegDrives:
    """Six drives: command hold, saturation, optional lag, quantized (noisy) measurement."""

    def __init__(self, params: DriveParams, leg_count: int = 6) -> None:
        self.params = params
        self.leg_count = leg_count
        self.setpoint_n = np.zeros(leg_count)
        self.force_n = np.zeros(leg_count)  # force the drive applies now (after the lag)
        self.saturated_count = np.zeros(leg_count, dtype=np.int64)
        self._rng = np.random.default_rng(params.noise_seed)

    def command(self, forces_n: ArrayLike) -> FloatArray:
        """Take a new force command; returns the saturated setpoint now held."""
        f = np.asarray(forces_n, dtype=float)
        if f.shape != (self.leg_count,) or not np.all(np.isfinite(f)):
            raise StateError(f"force command: expected {self.leg_count} finite values, got {f}")
        limit = self.params.force_limit_n
        self.saturated_count += np.abs(f) > limit
        self.setpoint_n = np.clip(f, -limit, limit)
        if self.params.force_lag_s == 0:
            self.force_n = self.setpoint_n.copy()
        return self.setpoint_n.copy()

    def advance(self, dt_s: float) -> FloatArray:
        """Advance the force lag by ``dt_s``; returns the mean applied force over that step."""
        tau = self.params.force_lag_s
        if tau == 0:
            return self.force_n.copy()
        decay = math.exp(-dt_s / tau)
        start = self.force_n
        mean = self.setpoint_n + (start - self.setpoint_n) * (tau / dt_s) * (1.0 - decay)
        self.force_n = self.setpoint_n + (start - self.setpoint_n) * decay
        return mean

    def measure(
        self, lengths_m: FloatArray, velocities_m_s: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """What the drives report: quantized, optionally noisy, leg position and velocity."""
        p = self.params
        pos = np.asarray(lengths_m, dtype=float)
        vel = np.asarray(velocities_m_s, dtype=float)
        if p.position_noise_m > 0:
            pos = pos + self._rng.normal(0.0, p.position_noise_m, pos.shape)
        if p.velocity_noise_m_s > 0:
            vel = vel + self._rng.normal(0.0, p.velocity_noise_m_s, vel.shape)
        return quantize(pos, p.position_resolution_m), quantize(vel, p.velocity_resolution_m_s)


class DrivenPlant:
    """A :class:`Plant` behind six :class:`LegDrives`: the emulator's physics without a bus.

    ``constraints`` holds the legs' brake / ramp modes (all free at construction, the old
    behaviour); ``leg_force_n`` is the total force each leg exerted over the last substep
    (the drive's, plus the brake's or the ramp's share)."""

    def __init__(self, plant: Plant, drives: LegDrives | None = None) -> None:
        self.plant = plant
        self.drives = drives if drives is not None else LegDrives(plant.params.drive)
        p = self.drives.params
        self.constraints = LegConstraints(
            brake_hold_n=p.brake_hold_n,
            force_limit_n=p.force_limit_n,
            quick_stop_decel_m_s2=p.quick_stop_decel_m_s2,
            leg_count=self.drives.leg_count,
        )
        self.leg_force_n = self.drives.force_n.copy()

    def command(self, forces_n: ArrayLike) -> FloatArray:
        return self.drives.command(forces_n)

    def advance(self, dt_s: float) -> None:
        """Advance the plant by one control period under the held (lagged) command."""
        constrained = self.constraints.active
        if self.drives.params.force_lag_s == 0 and not constrained:
            self.plant.step(self.drives.force_n, dt_s)
            self.leg_force_n = self.drives.force_n
            return
        n = self.plant.substeps
        h = dt_s / n
        plant = self.plant
        saved = plant.substeps
        plant.substeps = 1
        try:
            for _ in range(n):
                f = self.drives.advance(h)
                if constrained:
                    f = self.constraints.forces(plant.dynamics, plant.pose, plant.twist, f, h)
                plant.step(f, h)
                if constrained:
                    self.constraints.after_step(lambda: plant.leg_lengths)
                self.leg_force_n = f
        finally:
            plant.substeps = saved

    def feedback(self) -> tuple[FloatArray, FloatArray]:
        """The drives' measured leg positions and velocities."""
        return self.drives.measure(self.plant.leg_lengths, self.plant.leg_velocities)
