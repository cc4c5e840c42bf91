"""Coupled rigid-body dynamics of the platform and its twelve leg bodies, in task space.

    M(x) nu_dot + h(x, nu) = J(x)^T f

``x`` is the pose, ``nu = [v, omega]`` the platform twist (world frame), ``f`` the six actuator
forces along the legs (positive extends a leg), ``J`` the kinematic Jacobian (``l_dot = J nu``).

Model (derivation in README "Dynamics"):

* Platform: a rigid body, mass ``m_p``, inertia ``I_p`` about its centre of mass.
* Leg i: lower body on a universal joint at base point ``b_i``, its centre of mass at ``d_l``
  along the leg axis ``n_i``; upper body sliding along the same axis, centre of mass at
  ``l_i - d_u`` from the base; spherical contact at the top joint. Both bodies share the axis'
  angular velocity ``omega_i = n_i x s_dot_i / l_i``. Spin about the leg's own axis is neglected
  (axial inertia 0.179 kg m^2 against 67.19 kg m^2 transverse; README quantifies it).

With ``s_i = p + R t_i - b_i`` the top joint seen from the base, the leg's kinetic energy is
``T_i = 1/2 s_dot^T (k I + (m_u - k) n n^T) s_dot`` with
``k(l) = (m_l d_l^2 + I_perp + m_u (l - d_u)^2) / l^2``; its Euler-Lagrange terms in ``s`` are
mapped to the platform twist by ``s_dot_i = A_i nu``, ``A_i = [I, -[r_i]x]`` (Kane's method).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hil.platform.kinematics import rotation
from hil.platform.params import PlatformParams

FloatArray = NDArray[np.float64]

_EYE3 = np.eye(3)


@dataclass(frozen=True)
class DynamicsTerms:
    """Everything one evaluation produces (for tests and the inverse dynamics)."""

    mass: FloatArray  # M(x), (6, 6)
    bias: FloatArray  # h(x, nu), (6,)
    jacobian: FloatArray  # J(x), (6, 6)
    lengths: FloatArray  # l, (6,)
    rates: FloatArray  # l_dot, (6,)


class Dynamics:
    """Task-space dynamics of one platform; all constants precomputed from the parameters."""

    def __init__(self, params: PlatformParams) -> None:
        self.params = params
        self.base = np.array(params.base_joints_m, dtype=float)
        self.top = np.array(params.top_joints_m, dtype=float)
        self.g = np.array(params.gravity_m_s2, dtype=float)
        self.m_p = params.platform_mass_kg
        self.inertia_body = np.array(params.platform_inertia_kg_m2, dtype=float)
        self.m_l = params.lower.mass_kg
        self.m_u = params.upper.mass_kg
        self.d_l = params.lower.com_from_joint_m
        self.d_u = params.upper.com_from_joint_m
        i_perp = params.lower.inertia_transverse_kg_m2 + params.upper.inertia_transverse_kg_m2
        self.c0 = self.m_l * self.d_l**2 + i_perp

    # --- the equations -------------------------------------------------------------------
    def terms(self, pose: FloatArray, twist: FloatArray) -> DynamicsTerms:
        """``M(x)``, ``h(x, nu)``, ``J(x)``, leg lengths and rates at one state."""
        rot = rotation(pose[3:])
        r = self.top @ rot.T  # lever arms R t_i, (6, 3)
        s = pose[:3] + r - self.base
        length = np.sqrt((s * s).sum(axis=1))
        inv_l = 1.0 / length
        n = s * inv_l[:, None]
        v = twist[:3]
        w = twist[3:]
        w_r = np.cross(w, r)
        s_dot = v + w_r
        r_x_n = np.cross(r, n)
        jac = np.hstack([n, r_x_n])
        l_dot = (n * s_dot).sum(axis=1)
        perp = s_dot - l_dot[:, None] * n  # P_perp s_dot
        perp2 = (perp * perp).sum(axis=1)

        m_u, d_u, c0 = self.m_u, self.d_u, self.c0
        one_m = 1.0 - d_u * inv_l
        k = c0 * inv_l**2 + m_u * one_m**2
        k_prime = -2.0 * c0 * inv_l**3 + 2.0 * m_u * one_m * d_u * inv_l**2
        mu_k = m_u - k

        # Mass matrix: platform + sum_i A_i^T (k I + (m_u - k) n n^T) A_i, where
        # A_i^T A_i = [[I, -[r]x], [[r]x, |r|^2 I - r r^T]] and n^T A_i = J_i.
        mass = np.zeros((6, 6))
        i_world = rot @ self.inertia_body @ rot.T
        ks = k.sum()
        kr = k @ r  # sum k_i r_i
        skew_kr = np.array([[0.0, -kr[2], kr[1]], [kr[2], 0.0, -kr[0]], [-kr[1], kr[0], 0.0]])
        kr2 = (k * (r * r).sum(axis=1)).sum()
        krr = (r * k[:, None]).T @ r
        mass[:3, :3] = (self.m_p + ks) * _EYE3
        mass[:3, 3:] = -skew_kr
        mass[3:, :3] = skew_kr
        mass[3:, 3:] = i_world + kr2 * _EYE3 - krr
        mass += (jac * mu_k[:, None]).T @ jac

        # Bias: velocity-product and gravity terms of each leg, in s coordinates, then A_i^T.
        centripetal = np.cross(w, w_r)  # omega x (omega x r): s_ddot = A nu_dot + this
        c_n = (centripetal * n).sum(axis=1)
        f_leg = k[:, None] * centripetal + (mu_k * c_n)[:, None] * n
        f_leg += (k_prime * l_dot)[:, None] * perp
        f_leg += ((mu_k * inv_l - 0.5 * k_prime) * perp2)[:, None] * n
        g_n = n @ self.g
        g_perp = self.g - g_n[:, None] * n
        f_leg -= (self.m_l * self.d_l * inv_l + m_u * one_m)[:, None] * g_perp
        f_leg -= (m_u * g_n)[:, None] * n
        bias = np.empty(6)
        bias[:3] = f_leg.sum(axis=0) - self.m_p * self.g
        bias[3:] = np.cross(r, f_leg).sum(axis=0) + np.cross(w, i_world @ w)
        return DynamicsTerms(mass, bias, jac, length, l_dot)

    def acceleration(self, pose: FloatArray, twist: FloatArray, forces: FloatArray) -> FloatArray:
        """``nu_dot`` solving ``M nu_dot = J^T f - h``."""
        t = self.terms(pose, twist)
        out = np.linalg.solve(t.mass, t.jacobian.T @ forces - t.bias)
        return np.asarray(out, dtype=np.float64)

    def inverse_dynamics(
        self, pose: FloatArray, twist: FloatArray, twist_dot: FloatArray
    ) -> FloatArray:
        """Leg forces ``f = J^-T (M nu_dot + h)`` that produce ``twist_dot``."""
        t = self.terms(pose, twist)
        out = np.linalg.solve(t.jacobian.T, t.mass @ twist_dot + t.bias)
        return np.asarray(out, dtype=np.float64)

    # --- energy (for validation and the benchmark) --------------------------------------
    def kinetic_energy(self, pose: FloatArray, twist: FloatArray) -> float:
        t = self.terms(pose, twist)
        return 0.5 * float(twist @ t.mass @ twist)

    def potential_energy(self, pose: FloatArray) -> float:
        """Gravity potential of the platform and the twelve leg bodies (zero at z = 0)."""
        r = self.top @ rotation(pose[3:]).T
        s = pose[:3] + r - self.base
        length = np.sqrt((s * s).sum(axis=1))
        n = s / length[:, None]
        lower = self.base + self.d_l * n
        upper = self.base + (length - self.d_u)[:, None] * n
        return -float(
            self.g @ (self.m_p * pose[:3] + self.m_l * lower.sum(axis=0) + self.m_u * upper.sum(0))
        )
