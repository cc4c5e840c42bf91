"""Kinematics checked against independent constructions and finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from hil.platform.errors import KinematicsError
from hil.platform.kinematics import (
    Kinematics,
    euler_rate_matrix,
    pose_rate_from_twist,
    rotation,
    twist_from_pose_rate,
)
from hil.platform.params import PlatformParams
from tests.conftest import paper_pose


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture()
def kin(params: PlatformParams) -> Kinematics:
    return Kinematics(params.base_joints_m, params.top_joints_m)


def _random_poses(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.array([-0.3, -0.3, 2.3, -0.15, -0.15, -0.15])
    hi = np.array([0.3, 0.3, 3.0, 0.15, 0.15, 0.15])
    return lo + (hi - lo) * rng.random((n, 6))


def test_rotation_is_rz_ry_rx_about_fixed_axes() -> None:
    a, b, g = 0.3, -0.2, 0.7
    assert np.allclose(rotation([a, b, g]), _rz(g) @ _ry(b) @ _rx(a), atol=1e-15)


def test_home_leg_length(kin: Kinematics, params: PlatformParams) -> None:
    # independent: base (3, -2.5 deg), top (1, -50 deg) lifted by 2 m
    b = 3 * np.array([np.cos(np.radians(-2.5)), np.sin(np.radians(-2.5)), 0])
    t = np.array([np.cos(np.radians(-50)), np.sin(np.radians(-50)), 2.0])
    assert np.allclose(kin.inverse(params.home_pose), np.linalg.norm(t - b))
    assert np.allclose(kin.inverse(params.home_pose), 3.15380, atol=5e-6)


def test_paper_trajectory_leg_range(kin: Kinematics) -> None:
    lengths = np.array([kin.inverse(paper_pose(t)) for t in np.linspace(0, 6, 601)])
    assert lengths.min() == pytest.approx(3.409, abs=1e-3)
    assert lengths.max() == pytest.approx(4.114, abs=1e-3)


def test_inverse_then_forward_returns_the_pose(kin: Kinematics, params: PlatformParams) -> None:
    for pose in _random_poses(50):
        back = kin.forward(kin.inverse(pose), params.home_pose)
        assert np.allclose(back, pose, atol=1e-9)


def test_euler_rate_matrix_matches_rotation_derivative() -> None:
    angles = np.array([0.1, -0.2, 0.3])
    rates = np.array([0.4, -0.7, 0.2])
    d = 1e-6
    r_dot = (rotation(angles + d * rates) - rotation(angles - d * rates)) / (2 * d)
    w_skew = r_dot @ rotation(angles).T
    omega = np.array([w_skew[2, 1], w_skew[0, 2], w_skew[1, 0]])
    assert np.allclose(euler_rate_matrix(angles) @ rates, omega, atol=1e-9)
    pose = np.r_[0, 0, 2, angles]
    twist = twist_from_pose_rate(pose, np.r_[1, 2, 3, rates])
    assert np.allclose(pose_rate_from_twist(pose, twist), np.r_[1, 2, 3, rates])


def test_jacobian_matches_finite_differences(kin: Kinematics) -> None:
    rng = np.random.default_rng(2)
    d = 1e-6
    for pose in _random_poses(10):
        rate = rng.normal(size=6)
        fd = (kin.inverse(pose + d * rate) - kin.inverse(pose - d * rate)) / (2 * d)
        assert np.allclose(kin.jacobian(pose) @ twist_from_pose_rate(pose, rate), fd, atol=1e-8)


def test_leg_rates_match_finite_differences(kin: Kinematics) -> None:
    rng = np.random.default_rng(3)
    pose0, rate, accel = _random_poses(1)[0], rng.normal(size=6) * 0.3, rng.normal(size=6)

    def pose_at(t: float) -> np.ndarray:
        return pose0 + rate * t + 0.5 * accel * t * t

    d = 1e-4
    l, l_dot, l_ddot = kin.leg_rates(pose0, rate, accel)
    lm, l0, lp = (kin.inverse(pose_at(t)) for t in (-d, 0.0, d))
    assert np.allclose(l, l0)
    assert np.allclose(l_dot, (lp - lm) / (2 * d), atol=1e-7)
    assert np.allclose(l_ddot, (lp - 2 * l0 + lm) / d**2, atol=1e-5)


def test_forward_kinematics_outside_workspace_fails_clearly(
    kin: Kinematics, params: PlatformParams
) -> None:
    with pytest.raises(KinematicsError, match=r"did not converge|singularity"):
        kin.forward(np.array([3.0, 3.0, 3.0, 9.0, 9.0, 9.0]), params.home_pose)


def test_forward_kinematics_reports_its_iteration_cap(
    kin: Kinematics, params: PlatformParams
) -> None:
    target = kin.inverse(np.array([0.2, -0.1, 2.8, 0.1, 0.05, -0.1]))
    with pytest.raises(KinematicsError, match="after 1 iterations"):
        kin.forward(target, params.home_pose, max_iterations=1)
