"""Drive model: zero-order hold, saturation, first-order lag, quantized and noisy feedback."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.platform.params import PlatformParams
from plant_emulator.drive import DrivenPlant, LegDrives, quantize
from plant_emulator.plant import Plant


def test_command_is_held_and_saturated(params: PlatformParams) -> None:
    drives = LegDrives(params.drive)
    limit = params.drive.force_limit_n
    held = drives.command([1.0, -2.0, limit * 2, -limit * 3, 0.0, limit])
    assert held.tolist() == [1.0, -2.0, limit, -limit, 0.0, limit]
    assert drives.saturated_count.tolist() == [0, 0, 1, 1, 0, 0]
    for _ in range(5):  # held between commands
        assert drives.advance(1e-3).tolist() == held.tolist()


def test_first_order_lag_matches_the_exponential(params: PlatformParams) -> None:
    tau = 0.01
    drives = LegDrives(replace(params.drive, force_lag_s=tau))
    drives.command(np.full(6, 1000.0))
    dt = 1e-3
    for k in range(1, 31):
        mean = drives.advance(dt)
        exact_end = 1000.0 * (1 - np.exp(-k * dt / tau))
        exact_mean = 1000.0 - 1000.0 * tau / dt * (
            np.exp(-(k - 1) * dt / tau) - np.exp(-k * dt / tau)
        )
        assert drives.force_n == pytest.approx(np.full(6, exact_end), rel=1e-12)
        assert mean == pytest.approx(np.full(6, exact_mean), rel=1e-12)


def test_lag_off_by_default(params: PlatformParams) -> None:
    assert params.drive.force_lag_s == 0.0
    drives = LegDrives(params.drive)
    drives.command(np.full(6, 123.0))
    assert drives.advance(1e-3).tolist() == [123.0] * 6


def test_feedback_is_quantized_to_the_wire_resolution(params: PlatformParams) -> None:
    drives = LegDrives(params.drive)
    pos, vel = drives.measure(np.full(6, 3.1234567891), np.full(6, -0.123456789))
    assert np.allclose(pos, 3.123457, atol=1e-12)
    assert np.allclose(vel, -0.12346, atol=1e-12)
    assert quantize(np.array([0.25]), 0.5).tolist() == [0.0]  # round half to even
    assert quantize(np.array([0.26]), 0.5).tolist() == [0.5]


def test_noise_off_by_default_and_seeded_when_on(params: PlatformParams) -> None:
    l, v = np.full(6, 3.2), np.zeros(6)
    quiet = LegDrives(params.drive)
    assert np.array_equal(quiet.measure(l, v)[0], quiet.measure(l, v)[0])
    noisy = replace(params.drive, position_noise_m=1e-5, velocity_noise_m_s=1e-4, noise_seed=42)
    a, b = LegDrives(noisy), LegDrives(noisy)
    ma, mb = a.measure(l, v), b.measure(l, v)
    assert np.array_equal(ma[0], mb[0]) and np.array_equal(ma[1], mb[1])  # same seed, same noise
    samples = np.array([a.measure(l, v)[0] - 3.2 for _ in range(2000)])
    assert samples.std() == pytest.approx(1e-5, rel=0.1)
    other = LegDrives(replace(noisy, noise_seed=43)).measure(l, v)[0]
    assert not np.array_equal(other, ma[0])


def test_driven_plant_applies_the_lagged_force(params: PlatformParams) -> None:
    """With a lag the platform responds later than without: same command, smaller motion."""
    fast = DrivenPlant(Plant(params, substeps=4))
    slow = DrivenPlant(
        Plant(params, substeps=4), LegDrives(replace(params.drive, force_lag_s=0.02))
    )
    f = fast.plant.equilibrium_forces() + 500.0
    for dp in (fast, slow):
        dp.drives.force_n = dp.plant.equilibrium_forces()
        dp.command(f)
        for _ in range(20):
            dp.advance(1e-3)
    rise_fast = fast.plant.pose[2] - params.home_pose[2]
    rise_slow = slow.plant.pose[2] - params.home_pose[2]
    assert rise_fast > rise_slow > 0
    pos, vel = fast.feedback()
    assert np.allclose(pos, fast.plant.leg_lengths, atol=5e-7)
    assert np.allclose(vel, fast.plant.leg_velocities, atol=5e-6)
