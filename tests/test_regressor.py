"""The A-S regressor against the emulator's dynamics, and the kinematics it rests on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hil.controllers.regressor import PlatformModel, true_parameters
from hil.platform.dynamics import Dynamics
from hil.platform.kinematics import Kinematics, pose_rate_from_twist
from hil.platform.params import PlatformParams


def _states(params: PlatformParams, n: int, seed: int) -> list[tuple[np.ndarray, ...]]:
    """Random poses around the paper's workspace, twists and twist rates."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pose = np.array(params.home_pose, dtype=float)
        pose[:3] += rng.uniform(-0.3, 0.3, 3) + np.array([0.0, 0.0, 0.7])
        pose[3:] += rng.uniform(-0.15, 0.15, 3)
        out.append((pose, rng.normal(0.0, 0.5, 6), rng.normal(0.0, 3.0, 6)))
    return out


def test_regressor_times_true_masses_is_the_emulators_inverse_dynamics(
    params: PlatformParams,
) -> None:
    """The issue's check: Y(x, nu, nu_dot) theta_true == Dynamics.inverse_dynamics."""
    model = PlatformModel(params)
    dyn = Dynamics(params)
    theta = true_parameters(params)
    for pose, twist, twist_dot in _states(params, 200, seed=5):
        f = dyn.inverse_dynamics(pose, twist, twist_dot)
        y = model.regressor(pose, twist, twist_dot)
        assert y.shape == (6, 3)
        assert np.abs(y @ theta - f).max() <= 1e-9 * np.abs(f).max()


def test_regressor_is_linear_in_any_masses(params: PlatformParams) -> None:
    """Other masses (inertias scaled with them, as A-S assumes) give the same agreement."""
    scale = np.array([1.7, 0.6, 1.3])
    other = dataclasses.replace(
        params,
        platform_mass_kg=params.platform_mass_kg * scale[0],
        platform_inertia_kg_m2=np.asarray(params.platform_inertia_kg_m2) * scale[0],
        upper=dataclasses.replace(
            params.upper,
            mass_kg=params.upper.mass_kg * scale[1],
            inertia_transverse_kg_m2=params.upper.inertia_transverse_kg_m2 * scale[1],
        ),
        lower=dataclasses.replace(
            params.lower,
            mass_kg=params.lower.mass_kg * scale[2],
            inertia_transverse_kg_m2=params.lower.inertia_transverse_kg_m2 * scale[2],
        ),
    )
    model = PlatformModel(params)  # the structure of the nominal file
    dyn = Dynamics(other)
    for pose, twist, twist_dot in _states(params, 20, seed=6):
        f = dyn.inverse_dynamics(pose, twist, twist_dot)
        y = model.regressor(pose, twist, twist_dot) @ (true_parameters(params) * scale)
        assert np.abs(y - f).max() <= 1e-9 * np.abs(f).max()


def test_static_gravity_columns_have_the_documented_null_direction(
    params: PlatformParams,
) -> None:
    """With d_u = d_l the static forces see theta only through m_p + 6 m_u and m_l - m_u:
    (-6, 1, 1) is invisible at rest (what makes A-S's identification need accelerations)."""
    assert params.upper.com_from_joint_m == pytest.approx(params.lower.com_from_joint_m)
    model = PlatformModel(params)
    for pose, _, _ in _states(params, 10, seed=7):
        y = model.regressor(pose, np.zeros(6), np.zeros(6))
        assert np.abs(y @ np.array([-6.0, 1.0, 1.0])).max() < 1e-10 * np.abs(y).max()
        assert np.linalg.matrix_rank(y, tol=1e-8 * np.abs(y).max()) == 2
        # with accelerations the third direction shows
        y_acc = model.regressor(pose, np.zeros(6), np.array([1.0, 0.5, 2.0, 0.3, 0.2, 0.1]))
        assert np.linalg.matrix_rank(y_acc, tol=1e-8 * np.abs(y_acc).max()) == 3


def test_state_from_leg_measurements(params: PlatformParams) -> None:
    """Pose by forward kinematics of the six lengths, twist J^-1 q_dot, J_dot nu against the
    kinematics' own leg accelerations (q_ddot = J nu_dot + J_dot nu)."""
    model = PlatformModel(params)
    kin = Kinematics(params.base_joints_m, params.top_joints_m)
    for pose, twist, twist_dot in _states(params, 20, seed=8):
        q = kin.inverse(pose)
        found = model.forward_kinematics(q, params.home_pose)
        assert np.abs(found - pose).max() < 1e-9
        # warm start with the chord method (a nearby pose's J^-1)
        near = model.terms(pose + 1e-3, np.zeros(6)).jacobian_inv
        assert np.abs(model.forward_kinematics(q, pose + 1e-3, near) - pose).max() < 1e-9
        jac = kin.jacobian(pose)
        terms, nu = model.terms_from_leg_rates(pose, jac @ twist)
        assert np.abs(nu - twist).max() < 1e-12
        rate = pose_rate_from_twist(pose, twist)
        eps = 1e-6  # pose acceleration matching twist_dot, by differencing the twist map
        rate2 = pose_rate_from_twist(pose + eps * rate, twist + eps * twist_dot)
        accel = (rate2 - rate) / eps
        _, q_dot, q_ddot = kin.leg_rates(pose, rate, accel)
        assert np.abs(q_dot - jac @ twist).max() < 1e-12
        assert np.abs(jac @ twist_dot + terms.jdot_nu - q_ddot).max() < 1e-4
