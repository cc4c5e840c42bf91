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

from hil.platform.errors import StateError
from hil.platform.params import DriveParams
from plant_emulator import kernel
from plant_emulator.brake import LegConstraints
from plant_emulator.plant import Plant

FloatArray = NDArray[np.float64]


def quantize(values: FloatArray, resolution: float) -> FloatArray:
    """Round to the nearest multiple of ``resolution`` (``0``: unchanged)."""
    if resolution <= 0:
        return values.copy()
    return np.round(values / resolution) * resolution


@kernel._jit
def _hold_command(  # pragma: no cover - compiled
    f: np.ndarray,
    limit: float,
    setpoint: np.ndarray,
    force: np.ndarray,
    saturated: np.ndarray,
    lag_off: bool,
) -> bool:
    """Saturate ``f`` into ``setpoint`` (and ``force`` without a lag), count saturations;
    ``False`` (nothing changed) if a value is not finite. ``np.clip`` for finite values."""
    n = f.shape[0]
    for i in range(n):
        if not math.isfinite(f[i]):
            return False
    for i in range(n):
        x = f[i]
        if abs(x) > limit:
            saturated[i] += 1
        x = -limit if x < -limit else (limit if x > limit else x)
        setpoint[i] = x
        if lag_off:
            force[i] = x
    return True


@kernel._jit
def _quantize_into(  # pragma: no cover - compiled
    values: np.ndarray, resolution: float, out: np.ndarray
) -> None:
    """:func:`quantize` without the temporaries (``np.round`` of a float is ``np.rint``)."""
    for i in range(values.shape[0]):
        out[i] = np.rint(values[i] / resolution) * resolution if resolution > 0 else values[i]


class LegDrives:
    """Six drives: command hold, saturation, optional lag, quantized (noisy) measurement."""

    def __init__(self, params: DriveParams, leg_count: int = 6) -> None:
        self.params = params
        self.leg_count = leg_count
        self.setpoint_n = np.zeros(leg_count)
        self.force_n = np.zeros(leg_count)  # force the drive applies now (after the lag)
        self.saturated_count = np.zeros(leg_count, dtype=np.int64)
        self._rng = np.random.default_rng(params.noise_seed)
        self._pos = np.zeros(leg_count)  # measure() writes here first (no per-cycle arrays)
        self._vel = np.zeros(leg_count)

    def command(self, forces_n: ArrayLike) -> FloatArray:
        """Take a new force command; returns the saturated setpoint now held."""
        self.hold(forces_n)
        return self.setpoint_n.copy()

    def hold(self, forces_n: ArrayLike) -> None:
        """:meth:`command` without returning a copy (the emulator's per-cycle call)."""
        f = np.asarray(forces_n, dtype=float)
        p = self.params
        if f.shape != (self.leg_count,) or not _hold_command(
            f, p.force_limit_n, self.setpoint_n, self.force_n, self.saturated_count,
            p.force_lag_s == 0,
        ):  # fmt: skip
            raise StateError(f"force command: expected {self.leg_count} finite values, got {f}")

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
        pos, vel = self.measure_into(lengths_m, velocities_m_s)
        return pos.copy(), vel.copy()

    def measure_into(
        self, lengths_m: FloatArray, velocities_m_s: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`measure` into arrays owned by the drives, overwritten by the next call."""
        p = self.params
        pos = np.asarray(lengths_m, dtype=float)
        vel = np.asarray(velocities_m_s, dtype=float)
        if pos.shape != self._pos.shape or vel.shape != self._vel.shape:
            raise StateError(
                f"measure: expected {self.leg_count} lengths and velocities, got shapes "
                f"{pos.shape} and {vel.shape}"
            )
        if p.position_noise_m > 0:
            pos = pos + self._rng.normal(0.0, p.position_noise_m, pos.shape)
        if p.velocity_noise_m_s > 0:
            vel = vel + self._rng.normal(0.0, p.velocity_noise_m_s, vel.shape)
        _quantize_into(pos, p.position_resolution_m, self._pos)
        _quantize_into(vel, p.velocity_resolution_m_s, self._vel)
        return self._pos, self._vel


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

    def hold(self, forces_n: ArrayLike) -> None:
        """:meth:`command` without the returned copy (the emulator's per-cycle call)."""
        self.drives.hold(forces_n)

    def advance(self, dt_s: float) -> None:
        """Advance the plant by one control period under the held (lagged) command.

        ``leg_force_n`` may then be an array that the next call overwrites in place."""
        if not (isinstance(dt_s, int | float) and math.isfinite(dt_s) and dt_s > 0):
            raise StateError(f"dt_s: value {dt_s!r} must be a finite number > 0")
        drives, plant, constraints = self.drives, self.plant, self.constraints
        constrained = constraints.active
        lag = drives.params.force_lag_s != 0
        if not lag and not constrained:
            plant._step(drives.force_n, float(dt_s))  # the drive model checked the forces
            self.leg_force_n = drives.force_n
            return
        n = plant.substeps
        h = dt_s / n
        for _ in range(n):
            # without a lag the held force is read, not copied: forces() does not write it
            f = drives.advance(h) if lag else drives.force_n
            if constrained:  # the solver reads the plant's state arrays, never writes them
                f = constraints.forces(plant.dynamics, plant._pose, plant._twist, f, h)
            plant._step(f, h, 1)
            if constrained:
                constraints.after_step(self._leg_lengths_now)
            self.leg_force_n = f

    def _leg_lengths_now(self) -> FloatArray:
        return self.plant.leg_state()[0]

    def feedback(self) -> tuple[FloatArray, FloatArray]:
        """The drives' measured leg positions and velocities."""
        return self.drives.measure(self.plant.leg_lengths, self.plant.leg_velocities)
