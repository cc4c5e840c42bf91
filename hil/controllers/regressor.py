"""Joint-space regressor of the platform: leg forces ``f = Y(x, nu, nu_dot) theta``.

``theta = [m_p, m_u, m_l]``: the masses of the platform, of the upper (piston) and of the lower
(cylinder) part of a leg, the parameters A-S control estimates (Section 4 of the paper).

The model is the same coupled multibody system as the emulator's (README "Dynamics"), written
here from the geometry and the **per-unit-mass inertia structure** only: every inertia scales
with its body's mass (platform ``I_p = m_p Ibar_p``, leg parts ``I_perp = m Ibar``, the ratios and
the centres of mass taken from the parameter file), so the task-space equations

    M(x) nu_dot + h(x, nu) = J(x)^T f

are linear in ``theta``: ``M = sum_j theta_j M_j``, ``h = sum_j theta_j h_j`` (gravity
included: weight scales with mass too), and

    Y = J^-T [M_1 nu_dot + h_1, M_2 nu_dot + h_2, M_3 nu_dot + h_3]      (6 x 3)

Per parameter, for leg i (``s_i = p + R t_i - b_i``, ``n_i`` its axis, ``l_i`` its length):

- platform (``m_p``): ``M_1 = diag(I_3, R Ibar_p R^T)``,
  ``h_1 = [-g, omega x (R Ibar_p R^T omega)]``;
- a leg part adds ``A_i^T (k I + (mu_u - k) n n^T) A_i`` to ``M`` (``A_i = [I, -[r_i]x]``) and
  ``A_i^T f_i`` to ``h`` with
  ``f_i = k c + (mu_u - k)(c.n) n + k' l_dot P s_dot + ((mu_u - k)/l - k'/2) |P s_dot|^2 n
  - a g_perp - b (g.n) n`` (``c = omega x (omega x r)``, ``P = I - n n^T``), where per unit mass
  - lower part (``m_l``): ``k = (d_l^2 + Ibar_l) / l^2``, ``mu_u = 0``, ``a = d_l / l``, ``b = 0``;
  - upper part (``m_u``): ``k = Ibar_u / l^2 + (1 - d_u / l)^2``, ``mu_u = 1``,
    ``a = 1 - d_u / l``, ``b = 1``;
  and ``k'`` is ``dk/dl``.

``tests/test_regressor.py`` checks ``Y theta_true`` against the emulator's
``Dynamics.inverse_dynamics`` over random states (relative 1e-9).

At run time a controller knows only the six measured leg lengths and velocities (what the
FEEDBACK frames carry): :meth:`PlatformModel.forward_kinematics` gives the pose (Newton, warm
started from the previous cycle's pose), :meth:`PlatformModel.twist` the twist ``J^-1 q_dot``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.platform.errors import KinematicsError
from hil.platform.kinematics import euler_rate_matrix
from hil.platform.params import PlatformParams

FloatArray = NDArray[np.float64]

PARAMETER_LABELS = (
    "platform mass m_p (kg)",
    "upper leg part mass m_u (kg)",
    "lower leg part mass m_l (kg)",
)
"""Names of the three columns of Y, in the order of ``theta``."""
ESTIMATE_KEYS = ("theta_hat_0", "theta_hat_1", "theta_hat_2")
"""``LegUnit.state()`` keys under which a model-based unit reports its estimate of ``theta``."""

FK_TOLERANCE_M = 1e-10
FK_MAX_ITERATIONS = 30
FK_CHORD_ITERATIONS = 6
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise ``a x b`` of two (6, 3) arrays (np.cross costs ~10x more on arrays this small)."""
    out = np.empty(a.shape)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def rotation(angles: FloatArray) -> FloatArray:
    """``R = Rz(gamma) Ry(beta) Rx(alpha)`` as :func:`hil.platform.kinematics.rotation`
    (scalar math: a third of its cost, which matters at six replicas per cycle)."""
    ca, sa = math.cos(angles[0]), math.sin(angles[0])
    cb, sb = math.cos(angles[1]), math.sin(angles[1])
    cg, sg = math.cos(angles[2]), math.sin(angles[2])
    return np.array(
        [
            [cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa],
            [sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa],
            [-sb, cb * sa, cb * ca],
        ]
    )


def _skew(w: FloatArray) -> FloatArray:
    """``[w]x``, so that ``w x r = [w]x r`` (rows: ``r @ [w]x.T``)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def true_parameters(params: PlatformParams) -> FloatArray:
    """``theta = [m_p, m_u, m_l]`` of a parameter file (the emulator's truth)."""
    return np.array([params.platform_mass_kg, params.upper.mass_kg, params.lower.mass_kg])


@dataclass(frozen=True)
class RegressorTerms:
    """Per-parameter task-space terms at one state (for the regressor and its tests)."""

    mass: FloatArray  # (3, 6, 6): M_j
    bias: FloatArray  # (3, 6): h_j (velocity products and gravity)
    jacobian: FloatArray  # (6, 6): J, l_dot = J nu
    jacobian_inv: FloatArray  # (6, 6): J^-1
    jdot_nu: FloatArray  # (6,): J_dot nu, so q_ddot = J nu_dot + J_dot nu

    def regressor(self, twist_dot: FloatArray) -> FloatArray:
        """``Y`` (6 x 3) for the task-space acceleration ``twist_dot``."""
        w = self.mass @ twist_dot + self.bias  # (3, 6): column j of the task-space regressor
        return self.jacobian_inv.T @ w.T


class PlatformModel:
    """Geometry and per-unit-mass inertia structure of one platform (no masses)."""

    def __init__(self, params: PlatformParams) -> None:
        self.base = np.array(params.base_joints_m, dtype=float)
        self.top = np.array(params.top_joints_m, dtype=float)
        self.g = np.array(params.gravity_m_s2, dtype=float)
        self.home_pose = np.array(params.home_pose, dtype=float)
        # inertia per unit mass (m^2): the structure A-S assumes known
        self.platform_inertia_per_kg = (
            np.array(params.platform_inertia_kg_m2, dtype=float) / params.platform_mass_kg
        )
        self.d_l = params.lower.com_from_joint_m
        self.d_u = params.upper.com_from_joint_m
        self.ibar_l = params.lower.inertia_transverse_kg_m2 / params.lower.mass_kg
        self.ibar_u = params.upper.inertia_transverse_kg_m2 / params.upper.mass_kg

    # --- kinematics from what the bus carries ------------------------------------------------
    def leg_lengths(self, pose: FloatArray) -> FloatArray:
        s = pose[:3] + self.top @ rotation(pose[3:]).T - self.base
        return np.sqrt((s * s).sum(axis=1))

    def jacobian(self, pose: FloatArray) -> FloatArray:
        r = self.top @ rotation(pose[3:]).T
        s = pose[:3] + r - self.base
        n = s / np.sqrt((s * s).sum(axis=1))[:, None]
        return np.hstack([n, _cross(r, n)])

    def forward_kinematics(
        self,
        lengths_m: ArrayLike,
        guess: ArrayLike,
        jacobian_inv: FloatArray | None = None,
    ) -> FloatArray:
        """Pose with leg lengths ``lengths_m``, by Newton iteration from ``guess``.

        With ``jacobian_inv`` (``J^-1`` at a nearby pose, e.g. the previous cycle's) it first
        tries the chord method with that fixed matrix: from the previous cycle's pose it
        converges to 1e-10 m in 2-3 steps at a fraction of a Newton step's cost.
        """
        target = np.asarray(lengths_m, dtype=float)
        x = np.array(guess, dtype=float)
        if jacobian_inv is not None:
            e_inv = np.linalg.inv(euler_rate_matrix(x[3:]))
            chord = jacobian_inv.copy()
            chord[3:] = e_inv @ chord[3:]  # (J with omega -> angle rates)^-1
            for _ in range(FK_CHORD_ITERATIONS):
                residual = self.leg_lengths(x) - target
                if float(np.abs(residual).max()) <= FK_TOLERANCE_M:
                    return x
                x = x - chord @ residual
        for _ in range(FK_MAX_ITERATIONS):
            residual = self.leg_lengths(x) - target
            if float(np.abs(residual).max()) <= FK_TOLERANCE_M:
                return x
            jx = self.jacobian(x)
            jx[:, 3:] = jx[:, 3:] @ euler_rate_matrix(x[3:])
            try:
                x = x - np.linalg.solve(jx, residual)
            except np.linalg.LinAlgError as exc:
                raise KinematicsError(
                    f"forward kinematics: singular Jacobian at pose {np.round(x, 6).tolist()}"
                ) from exc
            if not np.all(np.isfinite(x)):
                break
        raise KinematicsError(
            f"forward kinematics did not converge for leg lengths {np.round(target, 6).tolist()} "
            f"within {FK_MAX_ITERATIONS} iterations (tolerance {FK_TOLERANCE_M:g} m)"
        )

    def twist(self, pose: FloatArray, leg_velocities_m_s: ArrayLike) -> FloatArray:
        """``nu = J^-1 q_dot``."""
        return np.linalg.solve(self.jacobian(pose), np.asarray(leg_velocities_m_s, dtype=float))

    # --- the per-parameter terms -------------------------------------------------------------
    def terms(self, pose: ArrayLike, twist: ArrayLike) -> RegressorTerms:
        """``M_j``, ``h_j`` (j = platform, upper, lower), ``J`` and ``J_dot nu`` at one state."""
        x = np.asarray(pose, dtype=float)
        return self._terms(self._geometry(x), np.asarray(twist, dtype=float))

    def terms_from_leg_rates(
        self, pose: ArrayLike, leg_velocities_m_s: ArrayLike
    ) -> tuple[RegressorTerms, FloatArray]:
        """:meth:`terms` with the twist ``nu = J^-1 q_dot`` from measured leg velocities;
        returns ``(terms, nu)``."""
        geo = self._geometry(np.asarray(pose, dtype=float))
        nu = geo[6] @ np.asarray(leg_velocities_m_s, dtype=float)
        return self._terms(geo, nu), nu

    def _geometry(self, x: FloatArray) -> tuple[FloatArray, ...]:
        """``(R, r, l, 1/l, n, J, J^-1)`` at pose ``x``."""
        rot = rotation(x[3:])
        r = self.top @ rot.T  # lever arms R t_i (6, 3)
        s = x[:3] + r - self.base
        length = np.sqrt((s * s).sum(axis=1))
        inv_l = 1.0 / length
        n = s * inv_l[:, None]
        jac = np.hstack([n, _cross(r, n)])
        try:
            jac_inv = np.linalg.inv(jac)
        except np.linalg.LinAlgError as exc:
            raise KinematicsError(
                f"singular Jacobian at pose {np.round(x, 6).tolist()} (a singular configuration)"
            ) from exc
        return rot, r, length, inv_l, n, jac, jac_inv

    def _terms(self, geo: tuple[FloatArray, ...], nu: FloatArray) -> RegressorTerms:
        rot, r, _, inv_l, n, jac, jac_inv = geo
        v, w = nu[:3], nu[3:]
        skew_w = _skew(w)
        w_r = r @ skew_w.T  # omega x r_i
        s_dot = v + w_r
        l_dot = (n * s_dot).sum(axis=1)
        perp = s_dot - l_dot[:, None] * n
        perp2 = (perp * perp).sum(axis=1)
        centripetal = w_r @ skew_w.T  # omega x (omega x r_i)
        c_n = (centripetal * n).sum(axis=1)
        g_n = n @ self.g
        g_perp = self.g - g_n[:, None] * n
        jdot_nu = c_n + perp2 * inv_l  # l_ddot - J nu_dot = n.(w x (w x r)) + |P s_dot|^2 / l

        mass = np.zeros((3, 6, 6))
        bias = np.zeros((3, 6))
        # platform, per kg
        ibar_world = rot @ self.platform_inertia_per_kg @ rot.T
        mass[0, :3, :3] = _EYE3
        mass[0, 3:, 3:] = ibar_world
        bias[0, :3] = -self.g
        bias[0, 3:] = skew_w @ (ibar_world @ w)
        # leg parts, per kg: (k, k', mu_u, a, b) of the module docstring
        one_m = 1.0 - self.d_u * inv_l
        c_l = self.d_l**2 + self.ibar_l
        legs = (
            (  # upper part
                self.ibar_u * inv_l**2 + one_m**2,
                -2.0 * self.ibar_u * inv_l**3 + 2.0 * one_m * self.d_u * inv_l**2,
                1.0,
                one_m,
                1.0,
            ),
            (c_l * inv_l**2, -2.0 * c_l * inv_l**3, 0.0, self.d_l * inv_l, 0.0),  # lower part
        )
        for j, (k, k_prime, mu_u, a, b) in enumerate(legs, start=1):
            mu_k = mu_u - k
            kr = k @ r
            skew_kr = np.array([[0.0, -kr[2], kr[1]], [kr[2], 0.0, -kr[0]], [-kr[1], kr[0], 0.0]])
            m = mass[j]
            m[:3, :3] = k.sum() * _EYE3
            m[:3, 3:] = -skew_kr
            m[3:, :3] = skew_kr
            m[3:, 3:] = (k * (r * r).sum(axis=1)).sum() * _EYE3 - (r * k[:, None]).T @ r
            m += (jac * mu_k[:, None]).T @ jac
            f_leg = k[:, None] * centripetal + (mu_k * c_n)[:, None] * n
            f_leg += (k_prime * l_dot)[:, None] * perp
            f_leg += ((mu_k * inv_l - 0.5 * k_prime) * perp2)[:, None] * n
            f_leg -= a[:, None] * g_perp
            f_leg -= (b * g_n)[:, None] * n
            bias[j, :3] = f_leg.sum(axis=0)
            bias[j, 3:] = _cross(r, f_leg).sum(axis=0)
        return RegressorTerms(mass, bias, jac, jac_inv, jdot_nu)

    def regressor(self, pose: ArrayLike, twist: ArrayLike, twist_dot: ArrayLike) -> FloatArray:
        """``Y(x, nu, nu_dot)`` (6 x 3): joint forces per kg of each parameter."""
        return self.terms(pose, twist).regressor(np.asarray(twist_dot, dtype=float))
