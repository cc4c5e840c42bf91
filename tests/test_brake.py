"""Holding brakes and the stopping ramp: invariants of the constraint-force solver."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.platform.params import PlatformParams
from plant_emulator.brake import LegMode, leg_dynamics, leg_dynamics_compiled
from plant_emulator.drive import DrivenPlant, LegDrives
from plant_emulator.plant import Plant

PERIOD_S = 1e-3


def _driven(
    params: PlatformParams, *, twist: list[float] | None = None, **drive: float
) -> DrivenPlant:
    plant = Plant(params, substeps=2)
    plant.set_state(params.home_pose, twist)
    return DrivenPlant(plant, LegDrives(replace(params.drive, **drive)))


def _brake_all(dp: DrivenPlant) -> None:
    lengths = dp.plant.leg_lengths
    for i in range(6):
        dp.constraints.engage(i, float(lengths[i]))


def _moving_state(params: PlatformParams) -> tuple[np.ndarray, np.ndarray]:
    pose = np.array(params.home_pose) + np.array([0.05, -0.03, 0.2, 0.02, -0.03, 0.05])
    return pose, np.array([0.1, -0.2, 0.15, 0.3, -0.2, 0.25])


def test_compiled_leg_dynamics_match_the_numpy_reference(params: PlatformParams) -> None:
    plant = Plant(params)
    pose, twist = _moving_state(params)
    f = np.linspace(3000.0, 5000.0, 6)
    ref = leg_dynamics(plant.dynamics, pose, twist, f)
    fast = leg_dynamics_compiled(plant.dynamics, pose, twist, f)
    for a, b in zip(ref, fast, strict=True):
        assert np.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_leg_accelerations_match_a_finite_difference_of_the_leg_rates(
    params: PlatformParams,
) -> None:
    """``l_ddot = J nu_dot + c``: the velocity-product term ``c`` is right."""
    plant = Plant(params, substeps=1)
    pose, twist = _moving_state(params)
    f = np.full(6, 4500.0)
    _, leg_acc, _, rates = leg_dynamics(plant.dynamics, pose, twist, f)
    h = 1e-6
    plant.set_state(pose, twist)
    plant.step(f, h)
    assert np.allclose((plant.leg_velocities - rates) / h, leg_acc, rtol=1e-5, atol=1e-5)


def test_six_braked_legs_hold_the_platform_at_rest(params: PlatformParams) -> None:
    dp = _driven(params)
    _brake_all(dp)
    start = dp.plant.pose
    for _ in range(1000):
        dp.advance(PERIOD_S)
    moved = np.abs(dp.plant.pose - start)
    assert moved[:3].max() < 1e-6 and moved[3:].max() < 1e-6
    assert np.allclose(dp.leg_force_n, dp.plant.equilibrium_forces(), rtol=0, atol=1.0)
    assert dp.constraints.braked() == (True,) * 6 and not dp.constraints.slipping.any()


def test_without_brakes_the_same_platform_falls(params: PlatformParams) -> None:
    """The premise of the holding test: with no force and no brake the platform drops."""
    dp = _driven(params)
    for _ in range(100):
        dp.advance(PERIOD_S)
    assert params.home_pose[2] - dp.plant.pose[2] > 0.01


def test_a_moving_platform_stops_when_all_brakes_engage(params: PlatformParams) -> None:
    dp = _driven(params, twist=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    dp.drives.force_n = dp.plant.equilibrium_forces()  # cruising: the drives hold the weight
    _brake_all(dp)
    slipped = False
    for _ in range(200):
        dp.advance(PERIOD_S)
        slipped |= bool(dp.constraints.slipping.any())
        assert np.all(np.abs(dp.leg_force_n - dp.drives.force_n) <= 20000.0 + 1e-6)
    assert slipped  # stopping 1.6 t at 0.1 m/s within a substep needs more than the cap
    assert np.abs(dp.plant.twist).max() < 1e-6
    assert np.abs(dp.plant.leg_velocities).max() < 1e-6
    # it stopped above where it started (it was moving up) and stays there
    z = dp.plant.pose[2]
    assert z > params.home_pose[2]
    for _ in range(200):
        dp.advance(PERIOD_S)
    assert abs(dp.plant.pose[2] - z) < 1e-6


def test_a_brake_weaker_than_the_load_slips_at_its_cap(params: PlatformParams) -> None:
    cap = 1000.0  # well below the 4079 N static load of a leg
    dp = _driven(params, brake_hold_n=cap)
    _brake_all(dp)
    start = dp.plant.leg_lengths
    for _ in range(50):
        dp.advance(PERIOD_S)
        assert np.allclose(dp.leg_force_n, cap, rtol=0, atol=1e-9)
        assert dp.constraints.slipping.all()
    assert np.all(dp.plant.leg_lengths < start - 1e-3)  # every leg moved down


def test_one_braked_leg_and_five_free_legs_at_equilibrium_hold(params: PlatformParams) -> None:
    dp = _driven(params)
    eq = dp.plant.equilibrium_forces()
    dp.command(eq)
    dp.constraints.engage(2, float(dp.plant.leg_lengths[2]))
    start = dp.plant.pose
    for _ in range(1000):
        dp.advance(PERIOD_S)
    assert np.abs(dp.plant.pose - start).max() < 1e-6
    assert dp.leg_force_n[2] == pytest.approx(eq[2], abs=1.0)
    assert dp.constraints.braked() == (False, False, True, False, False, False)


def test_one_braked_leg_takes_the_load_the_others_do_not_carry(params: PlatformParams) -> None:
    """Five free legs pushing 200 N less than equilibrium: the braked leg cannot hold the
    platform alone, but its length stays where it engaged (it carries what it can)."""
    dp = _driven(params)
    eq = dp.plant.equilibrium_forces()
    dp.command(eq)
    dp.constraints.engage(0, float(dp.plant.leg_lengths[0]))
    lock = dp.plant.leg_lengths[0]
    dp.command(np.where(np.arange(6) == 0, eq, eq - 200.0))
    for _ in range(100):
        dp.advance(PERIOD_S)
    assert abs(dp.plant.leg_lengths[0] - lock) < 1e-6
    assert np.all(dp.plant.leg_lengths[1:] < lock - 1e-4)  # the free legs sank


def test_the_ramp_decelerates_at_the_set_rate_then_brakes(params: PlatformParams) -> None:
    decel = 2.0
    dp = _driven(params, twist=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0], quick_stop_decel_m_s2=decel)
    v0 = dp.plant.leg_velocities
    for i in range(6):
        dp.constraints.start_ramp(i, float(v0[i]))
    rates = [v0]
    for _ in range(100):
        dp.advance(PERIOD_S)
        rates.append(dp.plant.leg_velocities)
    dv = np.abs(np.diff(np.array(rates), axis=0))
    assert dv.max() <= decel * PERIOD_S * (1 + 1e-4)
    stop_periods = abs(v0[0]) / (decel * PERIOD_S)
    assert dv[: int(stop_periods) - 1].min() > 0.9 * decel * PERIOD_S  # it does brake at decel
    assert dp.constraints.modes() == (LegMode.BRAKED,) * 6
    assert np.abs(dp.plant.leg_velocities).max() < 1e-3
    assert np.all(np.abs(dp.leg_force_n) <= params.drive.force_limit_n)


def test_with_every_leg_free_the_constraint_path_is_off(
    params: PlatformParams,
) -> None:
    """With every leg free the constraint path is off: the plant sees the drive force."""
    a, b = _driven(params), _driven(params)
    f = a.plant.equilibrium_forces() + 100.0
    a.command(f)
    b.command(f)
    b.constraints.engage(0, 3.0)
    b.constraints.release(0)
    assert not b.constraints.active
    for _ in range(10):
        a.advance(PERIOD_S)
        b.advance(PERIOD_S)
    assert np.array_equal(a.plant.pose, b.plant.pose)


def test_a_diverged_braked_plant_is_a_state_error_not_a_linalg_traceback(
    params: PlatformParams,
) -> None:
    """A substep of 0.5 s (beyond the run's limit of 0.1 s, hil.runs.run_config.MAX_SUBSTEP_S) lets
    a braked, moving platform diverge until the brakes' system is singular: that is a
    StateError (one line at the command line), not numpy's LinAlgError. At 0.1 s it holds."""
    from hil.platform.errors import StateError
    from hil.runs.run_config import MAX_SUBSTEP_S

    twist = [0.0, 0.0, 0.3, 0.1, 0.0, 0.0]
    diverging = Plant(params, substeps=1)
    diverging.set_state(params.home_pose, twist)
    dp = DrivenPlant(diverging, LegDrives(params.drive))
    _brake_all(dp)
    with pytest.raises(StateError, match="brakes: the constraint system of 6 held leg"):
        for _ in range(50):
            dp.advance(0.5)
    holding = Plant(params, substeps=1)
    holding.set_state(params.home_pose, twist)
    dp = DrivenPlant(holding, LegDrives(params.drive))
    _brake_all(dp)
    for _ in range(50):
        dp.advance(MAX_SUBSTEP_S)
    assert np.allclose(holding.twist, 0.0, atol=1e-6)
