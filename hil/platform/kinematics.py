"""Stewart platform kinematics (geometry only: shared by the emulator and the trajectory).

Conventions (as the paper): pose ``P = [X, Y, Z, alpha, beta, gamma]``, the translation of the
platform's centre of mass in the world frame and rotations about the *fixed* X, Y, Z axes,
``R = Rz(gamma) @ Ry(beta) @ Rx(alpha)``. The platform's velocity state is the twist
``nu = [v, omega]``: centre-of-mass velocity and angular velocity, both in the world frame.
Leg i joins base joint ``b_i`` (world) to top joint ``t_i`` (platform frame); its vector is
``s_i = p + R t_i - b_i`` and its length ``l_i = |s_i|``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.platform.errors import KinematicsError

FloatArray = NDArray[np.float64]

FK_TOLERANCE_M = 1e-10
"""Forward kinematics stops when every leg length matches to this (metres)."""
FK_MAX_ITERATIONS = 50
"""Forward kinematics gives up after this many Newton iterations."""
FK_MAX_CONDITION = 1e8
"""A Jacobian with a larger condition number is treated as singular."""


def rotation(angles: ArrayLike) -> FloatArray:
    """``R = Rz(gamma) Ry(beta) Rx(alpha)`` (rotations about the fixed axes)."""
    a, b, g = (float(x) for x in np.asarray(angles, dtype=float).reshape(3))
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    return np.array(
        [
            [cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa],
            [sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa],
            [-sb, cb * sa, cb * ca],
        ]
    )


def euler_rate_matrix(angles: ArrayLike) -> FloatArray:
    """``E`` with ``omega = E @ [alpha_dot, beta_dot, gamma_dot]`` (world-frame omega).

    ``omega = gamma_dot e_z + beta_dot Rz e_y + alpha_dot Rz Ry e_x``.
    """
    _, b, g = (float(x) for x in np.asarray(angles, dtype=float).reshape(3))
    cb, sb, cg, sg = np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    return np.array([[cg * cb, -sg, 0.0], [sg * cb, cg, 0.0], [-sb, 0.0, 1.0]])


def euler_rate_matrix_dot(angles: ArrayLike, angle_rates: ArrayLike) -> FloatArray:
    """Time derivative of :func:`euler_rate_matrix` along ``angle_rates``."""
    _, b, g = (float(x) for x in np.asarray(angles, dtype=float).reshape(3))
    _, bd, gd = (float(x) for x in np.asarray(angle_rates, dtype=float).reshape(3))
    cb, sb, cg, sg = np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    return np.array(
        [
            [-sg * gd * cb - cg * sb * bd, -cg * gd, 0.0],
            [cg * gd * cb - sg * sb * bd, -sg * gd, 0.0],
            [-cb * bd, 0.0, 0.0],
        ]
    )


def twist_from_pose_rate(pose: ArrayLike, pose_rate: ArrayLike) -> FloatArray:
    """Twist ``[v, omega]`` from the pose's time derivative ``[X', Y', Z', alpha', ...]``."""
    p = np.asarray(pose, dtype=float)
    pd = np.asarray(pose_rate, dtype=float)
    return np.concatenate([pd[:3], euler_rate_matrix(p[3:]) @ pd[3:]])


def pose_rate_from_twist(pose: ArrayLike, twist: ArrayLike) -> FloatArray:
    """Inverse of :func:`twist_from_pose_rate`."""
    p = np.asarray(pose, dtype=float)
    nu = np.asarray(twist, dtype=float)
    return np.concatenate([nu[:3], np.linalg.solve(euler_rate_matrix(p[3:]), nu[3:])])


def leg_lengths(base: FloatArray, top: FloatArray, pose: ArrayLike) -> FloatArray:
    """Leg lengths for a pose (inverse kinematics), given base and top joints."""
    p = np.asarray(pose, dtype=float)
    s = p[:3] + top @ rotation(p[3:]).T - base
    return np.sqrt(np.einsum("ij,ij->i", s, s))


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.cross`` over the last axis (3), broadcast: the same products and differences as
    numpy's (``a1 b2 - a2 b1``, ...; so the same bits) without its per-call set-up (17 us
    instead of 28 on the (128, 6, 3) arrays of a block)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


class Kinematics:
    """Inverse and forward kinematics and the Jacobian of one platform geometry."""

    def __init__(self, base_joints_m: ArrayLike, top_joints_m: ArrayLike) -> None:
        self.base = np.array(base_joints_m, dtype=float).reshape(6, 3)
        self.top = np.array(top_joints_m, dtype=float).reshape(6, 3)

    def legs(self, pose: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(s, r, l)``: leg vectors (6, 3), lever arms ``r_i = R t_i`` (6, 3), lengths (6,)."""
        p = np.asarray(pose, dtype=float)
        r = self.top @ rotation(p[3:]).T
        s = p[:3] + r - self.base
        return s, r, np.sqrt(np.einsum("ij,ij->i", s, s))

    def inverse(self, pose: ArrayLike) -> FloatArray:
        """Leg lengths (m) for a pose."""
        return self.legs(pose)[2]

    def jacobian(self, pose: ArrayLike) -> FloatArray:
        """``J`` with ``l_dot = J @ nu``: row i is ``[n_i, r_i x n_i]``, n_i the leg axis."""
        s, r, length = self.legs(pose)
        n = s / length[:, None]
        return np.hstack([n, np.cross(r, n)])

    def leg_rates(
        self, pose: ArrayLike, pose_rate: ArrayLike, pose_accel: ArrayLike | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Leg lengths, velocities and accelerations from the pose and its derivatives.

        ``pose_rate`` and ``pose_accel`` are time derivatives of ``[X, Y, Z, alpha, beta, gamma]``
        (Euler-angle rates, not the twist). With ``s_dot = v + omega x r`` and
        ``s_ddot = a + omega_dot x r + omega x (omega x r)``:
        ``l_dot = n . s_dot`` and ``l_ddot = n . s_ddot + (|s_dot|^2 - l_dot^2) / l``.
        """
        p = np.asarray(pose, dtype=float)
        pd = np.asarray(pose_rate, dtype=float)
        pdd = np.zeros(6) if pose_accel is None else np.asarray(pose_accel, dtype=float)
        s, r, length = self.legs(p)
        n = s / length[:, None]
        e = euler_rate_matrix(p[3:])
        omega = e @ pd[3:]
        omega_dot = e @ pdd[3:] + euler_rate_matrix_dot(p[3:], pd[3:]) @ pd[3:]
        w_r = np.cross(omega, r)
        s_dot = pd[:3] + w_r
        s_ddot = pdd[:3] + np.cross(omega_dot, r) + np.cross(omega, w_r)
        l_dot = np.einsum("ij,ij->i", n, s_dot)
        l_ddot = (
            np.einsum("ij,ij->i", n, s_ddot)
            + (np.einsum("ij,ij->i", s_dot, s_dot) - l_dot**2) / length
        )
        return length, l_dot, l_ddot

    def leg_rates_many(
        self, poses: ArrayLike, pose_rates: ArrayLike, pose_accels: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """:meth:`leg_rates` of N samples at once: ``(N, 6)`` in, three ``(N, 6)`` out.

        Row k equals ``leg_rates(poses[k], pose_rates[k], pose_accels[k])`` bit for bit (the
        same operations in the same order: each sample's ``R t_i`` and ``E @ rates`` are the
        same BLAS calls, stacked; ``tests/test_trajectory.py`` checks it), for about 1-2 us per
        sample instead of about 90 us: what lets a joint trajectory be evaluated in blocks
        during the run (:mod:`hil.node.joint_window`) instead of tabled for the whole run.
        """
        p = np.asarray(poses, dtype=float).reshape(-1, 6)
        pd = np.asarray(pose_rates, dtype=float).reshape(-1, 6)
        pdd = np.asarray(pose_accels, dtype=float).reshape(-1, 6)
        n = len(p)
        a, b, g = p[:, 3], p[:, 4], p[:, 5]
        ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
        rot = np.empty((n, 3, 3))  # rotation(), per sample
        rot[:, 0, 0] = cg * cb
        rot[:, 0, 1] = cg * sb * sa - sg * ca
        rot[:, 0, 2] = cg * sb * ca + sg * sa
        rot[:, 1, 0] = sg * cb
        rot[:, 1, 1] = sg * sb * sa + cg * ca
        rot[:, 1, 2] = sg * sb * ca - cg * sa
        rot[:, 2, 0] = -sb
        rot[:, 2, 1] = cb * sa
        rot[:, 2, 2] = cb * ca
        r = np.matmul(self.top[None], rot.transpose(0, 2, 1))  # legs(): top @ R.T
        s = p[:, None, :3] + r - self.base
        length = np.sqrt(np.einsum("nij,nij->ni", s, s))
        unit = s / length[:, :, None]
        e = np.zeros((n, 3, 3))  # euler_rate_matrix()
        e[:, 0, 0] = cg * cb
        e[:, 0, 1] = -sg
        e[:, 1, 0] = sg * cb
        e[:, 1, 1] = cg
        e[:, 2, 0] = -sb
        e[:, 2, 2] = 1.0
        bd, gd = pd[:, 4], pd[:, 5]
        e_dot = np.zeros((n, 3, 3))  # euler_rate_matrix_dot()
        e_dot[:, 0, 0] = -sg * gd * cb - cg * sb * bd
        e_dot[:, 0, 1] = -cg * gd
        e_dot[:, 1, 0] = cg * gd * cb - sg * sb * bd
        e_dot[:, 1, 1] = -sg * gd
        e_dot[:, 2, 0] = -cb * bd
        rates = pd[:, 3:, None]
        omega = np.matmul(e, rates)[..., 0]
        omega_dot = np.matmul(e, pdd[:, 3:, None])[..., 0] + np.matmul(e_dot, rates)[..., 0]
        w_r = _cross(omega[:, None, :], r)
        s_dot = pd[:, None, :3] + w_r
        s_ddot = (
            pdd[:, None, :3] + _cross(omega_dot[:, None, :], r) + _cross(omega[:, None, :], w_r)
        )
        l_dot = np.einsum("nij,nij->ni", unit, s_dot)
        l_ddot = (
            np.einsum("nij,nij->ni", unit, s_ddot)
            + (np.einsum("nij,nij->ni", s_dot, s_dot) - l_dot**2) / length
        )
        return length, l_dot, l_ddot

    def forward(
        self,
        lengths: ArrayLike,
        guess: ArrayLike,
        *,
        tol_m: float = FK_TOLERANCE_M,
        max_iterations: int = FK_MAX_ITERATIONS,
    ) -> FloatArray:
        """Pose whose leg lengths are ``lengths``, by Newton iteration from ``guess``.

        Stops when every leg matches within ``tol_m``; raises :class:`KinematicsError` after
        ``max_iterations``, on a non-finite iterate, or when the Jacobian's condition number
        exceeds ``FK_MAX_CONDITION`` (near a singularity).
        """
        target = np.asarray(lengths, dtype=float).reshape(6)
        x = np.array(guess, dtype=float).reshape(6)
        residual = np.inf
        for _ in range(max_iterations + 1):
            residual_vec = self.inverse(x) - target
            residual = float(np.max(np.abs(residual_vec)))
            if residual <= tol_m:
                return x
            jx = self.jacobian(x).copy()
            jx[:, 3:] = jx[:, 3:] @ euler_rate_matrix(x[3:])
            cond = np.linalg.cond(jx)
            if not np.isfinite(cond) or cond > FK_MAX_CONDITION:
                raise KinematicsError(
                    f"forward kinematics: Jacobian condition number {cond:.3g} exceeds "
                    f"{FK_MAX_CONDITION:.0e} at pose {np.round(x, 6).tolist()} (near a singularity)"
                )
            x = x - np.linalg.solve(jx, residual_vec)
            if not np.all(np.isfinite(x)):
                break
        raise KinematicsError(
            f"forward kinematics did not converge for leg lengths {np.round(target, 6).tolist()}: "
            f"residual {residual:.3g} m after {max_iterations} iterations (tolerance {tol_m:g} m); "
            "outside the workspace or near a singularity"
        )
