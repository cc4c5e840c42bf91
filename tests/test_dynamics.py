"""The coupled dynamics, validated by invariants and independent derivations.

Independent pieces written here, not taken from hil.platform.dynamics:
* kinetic energy of all 13 bodies from finite-differenced body positions and orientations;
* gravity potential of all 13 bodies;
* Lagrange's equations by finite differences of that Lagrangian;
* statics by virtual work (f_i = dV/dl_i).
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.platform.dynamics import Dynamics
from hil.platform.kinematics import Kinematics, euler_rate_matrix, rotation, twist_from_pose_rate
from hil.platform.params import PlatformParams
from plant_emulator.plant import Plant
from tests.conftest import paper_pose

G = 9.81


def _bodies(p: PlatformParams, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Independent body positions: platform centre, lower and upper leg centres, leg axes."""
    rot = rotation(pose[3:])
    tops = pose[:3] + p.top_joints_m @ rot.T
    s = tops - p.base_joints_m
    n = s / np.linalg.norm(s, axis=1)[:, None]
    lower = p.base_joints_m + p.lower.com_from_joint_m * n
    upper = tops - p.upper.com_from_joint_m * n
    return lower, upper, n


def _kinetic_fd(p: PlatformParams, pose: np.ndarray, pose_rate: np.ndarray) -> float:
    """Kinetic energy from central differences of every body's position and orientation."""
    d = 1e-6
    lo_m, up_m, n_m = _bodies(p, pose - d * pose_rate)
    lo_p, up_p, n_p = _bodies(p, pose + d * pose_rate)
    _, _, n0 = _bodies(p, pose)
    v_lo = (lo_p - lo_m) / (2 * d)
    v_up = (up_p - up_m) / (2 * d)
    n_dot = (n_p - n_m) / (2 * d)
    w_leg = np.cross(n0, n_dot)  # angular velocity of the leg axis (no spin)
    r_dot = (rotation(pose[3:] + d * pose_rate[3:]) - rotation(pose[3:] - d * pose_rate[3:])) / (
        2 * d
    )
    rot = rotation(pose[3:])
    w_skew = r_dot @ rot.T
    w = np.array([w_skew[2, 1], w_skew[0, 2], w_skew[1, 0]])
    i_world = rot @ p.platform_inertia_kg_m2 @ rot.T
    t = 0.5 * p.platform_mass_kg * pose_rate[:3] @ pose_rate[:3] + 0.5 * w @ i_world @ w
    t += 0.5 * p.lower.mass_kg * (v_lo * v_lo).sum() + 0.5 * p.upper.mass_kg * (v_up * v_up).sum()
    i_perp = p.lower.inertia_transverse_kg_m2 + p.upper.inertia_transverse_kg_m2
    t += 0.5 * i_perp * (w_leg * w_leg).sum()
    return float(t)


def _potential(p: PlatformParams, pose: np.ndarray) -> float:
    lower, upper, _ = _bodies(p, pose)
    z = p.platform_mass_kg * pose[2] + p.lower.mass_kg * lower[:, 2].sum()
    return float(G * (z + p.upper.mass_kg * upper[:, 2].sum()))


def _sample_poses() -> list[np.ndarray]:
    poses = [paper_pose(t) for t in np.linspace(0.0, 6.0, 25)]
    rng = np.random.default_rng(7)
    for _ in range(10):
        poses.append(paper_pose(rng.uniform(0, 6)) + rng.normal(0, 0.05, 6))
    return poses


@pytest.fixture()
def dyn(params: PlatformParams) -> Dynamics:
    return Dynamics(params)


def test_mass_matrix_is_the_kinetic_energy_of_all_bodies(
    dyn: Dynamics, params: PlatformParams
) -> None:
    rng = np.random.default_rng(11)
    for pose in _sample_poses()[::3]:
        m = dyn.terms(pose, np.zeros(6)).mass
        for _ in range(4):
            rate = rng.normal(size=6)
            nu = twist_from_pose_rate(pose, rate)
            assert 0.5 * nu @ m @ nu == pytest.approx(_kinetic_fd(params, pose, rate), rel=1e-7)


def test_mass_matrix_symmetric_positive_definite_over_the_trajectory(dyn: Dynamics) -> None:
    for pose in _sample_poses():
        m = dyn.terms(pose, np.zeros(6)).mass
        assert np.allclose(m, m.T, rtol=0, atol=1e-9 * np.abs(m).max())
        assert np.linalg.eigvalsh(m).min() > 1.0  # kg or kg m^2: clearly positive


def test_equations_of_motion_are_lagrange_of_the_independent_lagrangian(
    dyn: Dynamics, params: PlatformParams
) -> None:
    """B^T (M B_dot q_dot + h) equals d/dt dT/dq_dot - dT/dq + dV/dq, by finite differences.

    With q the pose and nu = B(q) q_dot, the model M nu_dot + h = J^T f becomes
    M_q q_ddot + B^T (M B_dot q_dot + h) = B^T J^T f with M_q = B^T M B, and Lagrange says the
    q_ddot-free part is M_q_dot q_dot - 1/2 d(q_dot^T M_q q_dot)/dq + dV/dq. M itself was
    checked against the independent kinetic energy above; V is the independent potential.
    """

    def b_of(q: np.ndarray) -> np.ndarray:
        b = np.eye(6)
        b[3:, 3:] = euler_rate_matrix(q[3:])
        return b

    def m_q(q: np.ndarray) -> np.ndarray:
        b = b_of(q)
        return b.T @ dyn.terms(q, np.zeros(6)).mass @ b

    rng = np.random.default_rng(5)
    d = 1e-6
    for pose in _sample_poses()[::4]:
        q_dot = rng.normal(size=6)
        b = b_of(pose)
        nu = b @ q_dot
        b_dot = (b_of(pose + d * q_dot) - b_of(pose - d * q_dot)) / (2 * d)
        t = dyn.terms(pose, nu)
        model = b.T @ (t.mass @ (b_dot @ q_dot) + t.bias)
        m_dot = (m_q(pose + d * q_dot) - m_q(pose - d * q_dot)) / (2 * d)
        grad_t = np.empty(6)
        grad_v = np.empty(6)
        for i in range(6):
            e = np.zeros(6)
            e[i] = d
            grad_t[i] = (q_dot @ m_q(pose + e) @ q_dot - q_dot @ m_q(pose - e) @ q_dot) / (2 * d)
            grad_v[i] = (_potential(params, pose + e) - _potential(params, pose - e)) / (2 * d)
        velocity_terms = m_dot @ q_dot - 0.5 * grad_t
        gravity_model = b.T @ dyn.terms(pose, np.zeros(6)).bias
        # gravity and the velocity-product terms separately, each to its own scale
        assert np.allclose(gravity_model, grad_v, rtol=1e-7, atol=1e-6 * np.abs(grad_v).max())
        assert np.abs(velocity_terms).max() > 10.0  # a real test of the velocity terms
        assert np.allclose(
            model - gravity_model,
            velocity_terms,
            rtol=1e-5,
            atol=1e-5 * np.abs(velocity_terms).max(),
        )


def test_potential_energy_matches_independent_formula(
    dyn: Dynamics, params: PlatformParams
) -> None:
    for pose in _sample_poses()[::5]:
        assert dyn.potential_energy(pose) == pytest.approx(_potential(params, pose), rel=1e-12)


def test_static_equilibrium_at_home_matches_virtual_work(params: PlatformParams) -> None:
    """f_i = dV/dl_i: the potential as a function of the leg lengths, by finite differences."""
    kin = Kinematics(params.base_joints_m, params.top_joints_m)
    home = params.home_pose
    d = 1e-6
    jq = np.empty((6, 6))  # dl/dq by finite differences of the leg lengths
    grad_v = np.empty(6)
    for i in range(6):
        e = np.zeros(6)
        e[i] = d
        jq[:, i] = (kin.inverse(home + e) - kin.inverse(home - e)) / (2 * d)
        grad_v[i] = (_potential(params, home + e) - _potential(params, home - e)) / (2 * d)
    f_virtual_work = np.linalg.solve(jq.T, grad_v)  # dV/dq = (dl/dq)^T f
    f_model = Plant(params).equilibrium_forces()
    assert np.allclose(f_model, f_virtual_work, rtol=1e-6)
    assert np.allclose(f_model, 4079.0, atol=1.0)
    # the platform's own share: m_p g / (6 n_z) for the level, symmetric home pose
    n_z = home[2] / kin.inverse(home)[0]
    assert params.platform_mass_kg * G / (6 * n_z) == pytest.approx(3137.5, abs=0.2)


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_equilibrium_forces_hold_the_platform(params: PlatformParams, backend: str) -> None:
    plant = Plant(params, backend=backend)  # type: ignore[arg-type]
    f = plant.equilibrium_forces()
    steps = 1000 if backend == "compiled" else 100
    for _ in range(steps):
        plant.step(f, 1e-3)
    drift = plant.pose - params.home_pose
    assert np.abs(drift[:3]).max() < 1e-6 and np.abs(drift[3:]).max() < 1e-6


def test_force_step_moves_the_platform_as_the_jacobian_predicts(params: PlatformParams) -> None:
    plant = Plant(params)
    f0 = plant.equilibrium_forces()
    terms = plant.terms()
    for leg in range(6):
        plant.set_state(params.home_pose)
        df = np.zeros(6)
        df[leg] = 200.0
        for _ in range(20):
            plant.step(f0 + df, 1e-3)
        dl = plant.leg_lengths - terms.lengths
        jac = terms.jacobian
        predicted = jac @ np.linalg.solve(terms.mass, jac.T @ df)  # l_ddot = J M^-1 J^T df
        cos = dl @ predicted / np.linalg.norm(dl) / np.linalg.norm(predicted)
        assert cos > 0.9999
        assert dl[leg] > 0  # pushing a leg extends it
        assert np.linalg.norm(dl) == pytest.approx(
            0.5 * 0.02**2 * np.linalg.norm(predicted), rel=1e-2
        )


def _moving_state() -> tuple[np.ndarray, np.ndarray]:
    return np.array([0.05, 0.02, 2.6, 0.02, -0.01, 0.03]), np.array(
        [0.1, -0.05, 0.2, 0.05, 0.02, -0.03]
    )


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_kinetic_energy_conserved_without_gravity_or_force(
    params: PlatformParams, backend: str
) -> None:
    from dataclasses import replace

    plant = Plant(replace(params, gravity_m_s2=np.zeros(3)), substeps=2, backend=backend)  # type: ignore[arg-type]
    plant.set_state(*_moving_state())
    t0 = plant.energy()[0]
    for _ in range(3000 if backend == "compiled" else 600):
        plant.step(np.zeros(6), 1e-3)
    assert plant.energy()[0] == pytest.approx(t0, rel=1e-9)
    assert np.abs(plant.pose - _moving_state()[0]).max() > 0.02  # it really moved


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_total_energy_conserved_with_gravity_and_no_actuation(
    params: PlatformParams, backend: str
) -> None:
    plant = Plant(params, substeps=2, backend=backend)  # type: ignore[arg-type]
    plant.set_state(*_moving_state())
    e0 = sum(plant.energy())
    for _ in range(300):  # free fall for 0.3 s stays inside the stroke
        plant.step(np.zeros(6), 1e-3)
    ke, pe = plant.energy()
    assert ke + pe == pytest.approx(e0, rel=1e-10)
    assert ke > 1000.0  # energy really moved between the two forms


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_energy_change_equals_work_of_the_leg_forces(params: PlatformParams, backend: str) -> None:
    plant = Plant(params, substeps=2, backend=backend)  # type: ignore[arg-type]
    plant.set_state(*_moving_state())
    f_eq = plant.equilibrium_forces()
    e0 = sum(plant.energy())
    work = 0.0
    for k in range(2000 if backend == "compiled" else 400):
        f = f_eq + 800.0 * np.sin(2 * np.pi * 1.3 * k * 1e-3 + np.arange(6))
        l0 = plant.leg_lengths
        plant.step(f, 1e-3)
        work += float(f @ (plant.leg_lengths - l0))  # forces held: exact work per step
    de = sum(plant.energy()) - e0
    assert abs(work) > 100.0
    assert de == pytest.approx(work, rel=1e-8, abs=1e-6)


def test_compiled_kernel_equals_numpy_reference(params: PlatformParams) -> None:
    a = Plant(params, backend="compiled")
    b = Plant(params, backend="numpy")
    for p in (a, b):
        p.set_state(*_moving_state())
    for k in range(100):
        f = np.full(6, 4000.0) + 500 * np.sin(0.05 * k + np.arange(6))
        a.step(f, 1e-3)
        b.step(f, 1e-3)
    assert np.allclose(a.pose, b.pose, rtol=0, atol=1e-12)
    assert np.allclose(a.twist, b.twist, rtol=0, atol=1e-11)


def test_inverse_dynamics_inverts_forward_dynamics(dyn: Dynamics) -> None:
    rng = np.random.default_rng(9)
    pose, nu = _moving_state()
    f = 4000 + rng.normal(0, 300, 6)
    acc = dyn.acceleration(pose, nu, f)
    assert np.allclose(dyn.inverse_dynamics(pose, nu, acc), f, rtol=1e-10)


def test_platform_symmetry_gives_equal_forces(params: PlatformParams) -> None:
    """The home pose has three-fold symmetry: legs must share gravity equally; a pose rotated
    by 120 degrees about Z needs the same forces, permuted by two legs."""
    plant = Plant(params)
    f_home = plant.equilibrium_forces()
    assert np.ptp(f_home) < 1e-6
    pose = np.array([0.1, 0.05, 2.7, 0.03, -0.02, 0.01])
    plant.set_state(pose)
    f_a = plant.equilibrium_forces()
    c, s = np.cos(2 * np.pi / 3), np.sin(2 * np.pi / 3)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rotated = np.r_[rz @ pose[:3], 0, 0, 0]
    # the rotated configuration: p' = Rz p, R' = Rz R Rz^T (top points map t_i -> t_{i+2});
    # recover the fixed-axis angles of R'
    r = rz @ rotation(pose[3:]) @ rz.T
    beta = -np.arcsin(r[2, 0])
    alpha = np.arctan2(r[2, 1], r[2, 2])
    gamma = np.arctan2(r[1, 0], r[0, 0])
    rotated[3:] = [alpha, beta, gamma]
    plant.set_state(rotated)
    f_b = plant.equilibrium_forces()
    assert np.allclose(np.roll(f_a, 2), f_b, rtol=1e-9)
