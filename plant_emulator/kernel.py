"""Compiled integration kernel: the same equations as :mod:`hil.platform.dynamics`.

:class:`hil.platform.dynamics.Dynamics` is the readable numpy statement of the model and the
reference the tests validate by invariants; this module is the same model written as scalar
loops so that numba can compile it (about 200x faster than the numpy version, which is what
lets the emulator run well above real time at 1 kHz). Tests check both agree to rounding.
If numba is not importable the functions still run, as plain (slow) Python.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

try:  # numba is the JIT compiler for exactly this kind of scalar numeric loop
    from numba import njit as _njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    HAVE_NUMBA = False


def _jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    if HAVE_NUMBA:
        return _njit(cache=True, fastmath=False, nogil=True)(fn)  # type: ignore[no-any-return]
    return fn


@_jit
def pose_rate(pose: np.ndarray, twist: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """``[v, E(angles)^-1 omega]`` for R = Rz(gamma) Ry(beta) Rx(alpha)."""
    sb = math.sin(pose[4])
    cb = math.cos(pose[4])
    sg = math.sin(pose[5])
    cg = math.cos(pose[5])
    wx, wy, wz = twist[3], twist[4], twist[5]
    ad = (cg * wx + sg * wy) / cb
    out[0] = twist[0]
    out[1] = twist[1]
    out[2] = twist[2]
    out[3] = ad
    out[4] = -sg * wx + cg * wy
    out[5] = wz + sb * ad


@_jit
def acceleration(  # pragma: no cover - compiled
    pose: np.ndarray,
    twist: np.ndarray,
    f: np.ndarray,
    base: np.ndarray,
    top: np.ndarray,
    g: np.ndarray,
    m_p: float,
    ib: np.ndarray,
    m_l: float,
    m_u: float,
    d_l: float,
    d_u: float,
    c0: float,
    out: np.ndarray,
) -> None:
    """``nu_dot`` from ``M nu_dot = J^T f - h`` (see dynamics.py for the derivation)."""
    ca = math.cos(pose[3])
    sa = math.sin(pose[3])
    cb = math.cos(pose[4])
    sb = math.sin(pose[4])
    cg = math.cos(pose[5])
    sg = math.sin(pose[5])
    rot = np.empty((3, 3))
    rot[0, 0] = cg * cb
    rot[0, 1] = cg * sb * sa - sg * ca
    rot[0, 2] = cg * sb * ca + sg * sa
    rot[1, 0] = sg * cb
    rot[1, 1] = sg * sb * sa + cg * ca
    rot[1, 2] = sg * sb * ca - cg * sa
    rot[2, 0] = -sb
    rot[2, 1] = cb * sa
    rot[2, 2] = cb * ca
    mass = np.zeros((6, 6))
    rhs = np.zeros(6)
    # platform: R I R^T, gyroscopic term, weight
    tmp = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += rot[i, k] * ib[k, j]
            tmp[i, j] = acc
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += tmp[i, k] * rot[j, k]
            mass[3 + i, 3 + j] = acc
        mass[i, i] = m_p
    wx, wy, wz = twist[3], twist[4], twist[5]
    iwx = mass[3, 3] * wx + mass[3, 4] * wy + mass[3, 5] * wz
    iwy = mass[4, 3] * wx + mass[4, 4] * wy + mass[4, 5] * wz
    iwz = mass[5, 3] * wx + mass[5, 4] * wy + mass[5, 5] * wz
    rhs[0] = m_p * g[0]
    rhs[1] = m_p * g[1]
    rhs[2] = m_p * g[2]
    rhs[3] = -(wy * iwz - wz * iwy)
    rhs[4] = -(wz * iwx - wx * iwz)
    rhs[5] = -(wx * iwy - wy * iwx)
    jrow = np.empty(6)
    for leg in range(6):
        tx, ty, tz = top[leg, 0], top[leg, 1], top[leg, 2]
        rx = rot[0, 0] * tx + rot[0, 1] * ty + rot[0, 2] * tz
        ry = rot[1, 0] * tx + rot[1, 1] * ty + rot[1, 2] * tz
        rz = rot[2, 0] * tx + rot[2, 1] * ty + rot[2, 2] * tz
        sx = pose[0] + rx - base[leg, 0]
        sy = pose[1] + ry - base[leg, 1]
        sz = pose[2] + rz - base[leg, 2]
        length = math.sqrt(sx * sx + sy * sy + sz * sz)
        inv_l = 1.0 / length
        nx, ny, nz = sx * inv_l, sy * inv_l, sz * inv_l
        # omega x r, s_dot, l_dot, perpendicular part
        wrx = wy * rz - wz * ry
        wry = wz * rx - wx * rz
        wrz = wx * ry - wy * rx
        sdx = twist[0] + wrx
        sdy = twist[1] + wry
        sdz = twist[2] + wrz
        ld = nx * sdx + ny * sdy + nz * sdz
        px, py, pz = sdx - ld * nx, sdy - ld * ny, sdz - ld * nz
        perp2 = px * px + py * py + pz * pz
        one_m = 1.0 - d_u * inv_l
        kl = c0 * inv_l * inv_l + m_u * one_m * one_m
        kp = -2.0 * c0 * inv_l * inv_l * inv_l + 2.0 * m_u * one_m * d_u * inv_l * inv_l
        muk = m_u - kl
        jrow[0], jrow[1], jrow[2] = nx, ny, nz
        jrow[3] = ry * nz - rz * ny
        jrow[4] = rz * nx - rx * nz
        jrow[5] = rx * ny - ry * nx
        # mass: kl A^T A + (m_u - kl) J_i^T J_i
        r2 = rx * rx + ry * ry + rz * rz
        mass[0, 0] += kl
        mass[1, 1] += kl
        mass[2, 2] += kl
        # -kl [r]x in the upper-right block, +kl [r]x in the lower-left
        mass[0, 4] += -kl * (-rz)
        mass[0, 5] += -kl * ry
        mass[1, 3] += -kl * rz
        mass[1, 5] += -kl * (-rx)
        mass[2, 3] += -kl * (-ry)
        mass[2, 4] += -kl * rx
        mass[4, 0] += kl * rz
        mass[5, 0] += kl * (-ry)
        mass[3, 1] += kl * (-rz)
        mass[5, 1] += kl * rx
        mass[3, 2] += kl * ry
        mass[4, 2] += kl * (-rx)
        rv = (rx, ry, rz)
        for i in range(3):
            for j in range(3):
                mass[3 + i, 3 + j] += kl * ((r2 if i == j else 0.0) - rv[i] * rv[j])
        for i in range(6):
            for j in range(6):
                mass[i, j] += muk * jrow[i] * jrow[j]
        # bias force of the leg in s coordinates (velocity products and gravity)
        cx = wy * wrz - wz * wry
        cy = wz * wrx - wx * wrz
        cz = wx * wry - wy * wrx
        cn = cx * nx + cy * ny + cz * nz
        gn = g[0] * nx + g[1] * ny + g[2] * nz
        gpx, gpy, gpz = g[0] - gn * nx, g[1] - gn * ny, g[2] - gn * nz
        a1 = muk * cn + (muk * inv_l - 0.5 * kp) * perp2 - m_u * gn
        a2 = kp * ld
        a3 = m_l * d_l * inv_l + m_u * one_m
        fx = kl * cx + a1 * nx + a2 * px - a3 * gpx
        fy = kl * cy + a1 * ny + a2 * py - a3 * gpy
        fz = kl * cz + a1 * nz + a2 * pz - a3 * gpz
        rhs[0] -= fx
        rhs[1] -= fy
        rhs[2] -= fz
        rhs[3] -= ry * fz - rz * fy
        rhs[4] -= rz * fx - rx * fz
        rhs[5] -= rx * fy - ry * fx
        fl = f[leg]
        for i in range(6):
            rhs[i] += jrow[i] * fl
    # Cholesky solve (M is symmetric positive definite)
    low = np.zeros((6, 6))
    for i in range(6):
        for j in range(i + 1):
            acc = mass[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            if i == j:
                low[i, i] = math.sqrt(acc)
            else:
                low[i, j] = acc / low[j, j]
    y = np.empty(6)
    for i in range(6):
        acc = rhs[i]
        for k in range(i):
            acc -= low[i, k] * y[k]
        y[i] = acc / low[i, i]
    for i in range(5, -1, -1):
        acc = y[i]
        for k in range(i + 1, 6):
            acc -= low[k, i] * out[k]
        out[i] = acc / low[i, i]


@_jit
def integrate(  # pragma: no cover - compiled
    pose: np.ndarray,
    twist: np.ndarray,
    f: np.ndarray,
    h: float,
    substeps: int,
    method: int,
    base: np.ndarray,
    top: np.ndarray,
    g: np.ndarray,
    m_p: float,
    ib: np.ndarray,
    m_l: float,
    m_u: float,
    d_l: float,
    d_u: float,
    c0: float,
) -> None:
    """Advance ``pose``/``twist`` in place: ``substeps`` steps of ``h``; method 0 RK4, 1 SIE."""
    kp = np.empty((4, 6))
    kv = np.empty((4, 6))
    p = np.empty(6)
    v = np.empty(6)
    for _ in range(substeps):
        if method == 1:  # semi-implicit Euler
            acceleration(pose, twist, f, base, top, g, m_p, ib, m_l, m_u, d_l, d_u, c0, kv[0])
            for i in range(6):
                twist[i] += h * kv[0, i]
            pose_rate(pose, twist, kp[0])
            for i in range(6):
                pose[i] += h * kp[0, i]
            continue
        for stage in range(4):
            if stage == 0:
                for i in range(6):
                    p[i] = pose[i]
                    v[i] = twist[i]
            else:
                c = h if stage == 3 else 0.5 * h
                for i in range(6):
                    p[i] = pose[i] + c * kp[stage - 1, i]
                    v[i] = twist[i] + c * kv[stage - 1, i]
            pose_rate(p, v, kp[stage])
            acceleration(p, v, f, base, top, g, m_p, ib, m_l, m_u, d_l, d_u, c0, kv[stage])
        for i in range(6):
            pose[i] += (h / 6.0) * (kp[0, i] + 2.0 * kp[1, i] + 2.0 * kp[2, i] + kp[3, i])
            twist[i] += (h / 6.0) * (kv[0, i] + 2.0 * kv[1, i] + 2.0 * kv[2, i] + kv[3, i])


# --- per-period helpers of the emulator (no numpy call overhead, no allocation) -------------
# These reproduce numpy expressions of the readable code bit for bit: each is the same IEEE
# operations in the same order (numba compiles without fast-math, so no reassociation and no
# fused multiply-add). The BLAS products (``top @ R.T``, ``J @ twist``) stay in numpy: OpenBLAS
# uses FMA kernels whose rounding a scalar loop would not reproduce.


@_jit
def rotation_from_trig(
    cos3: np.ndarray, sin3: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover
    """``R = Rz(gamma) Ry(beta) Rx(alpha)`` from numpy's cos/sin of the angles, written as
    :func:`hil.platform.kinematics.rotation` writes it."""
    ca, cb, cg = cos3[0], cos3[1], cos3[2]
    sa, sb, sg = sin3[0], sin3[1], sin3[2]
    out[0, 0] = cg * cb
    out[0, 1] = cg * sb * sa - sg * ca
    out[0, 2] = cg * sb * ca + sg * sa
    out[1, 0] = sg * cb
    out[1, 1] = sg * sb * sa + cg * ca
    out[1, 2] = sg * sb * ca - cg * sa
    out[2, 0] = -sb
    out[2, 1] = cb * sa
    out[2, 2] = cb * ca


@_jit
def leg_geometry(  # pragma: no cover - compiled
    pose: np.ndarray, lever: np.ndarray, base: np.ndarray, lengths: np.ndarray, jac: np.ndarray
) -> None:
    """Leg lengths and the Jacobian from the lever arms ``r_i = R t_i`` (rows of ``lever``):
    :meth:`hil.platform.kinematics.Kinematics.legs` and ``jacobian`` in scalar form.

    ``s = p + r - b``; the squared length sums in einsum's order on this data,
    ``(s_x^2 + s_z^2) + s_y^2``; ``n = s / l``; ``r x n`` as :func:`numpy.cross` computes it.
    """
    for i in range(6):
        sx = pose[0] + lever[i, 0] - base[i, 0]
        sy = pose[1] + lever[i, 1] - base[i, 1]
        sz = pose[2] + lever[i, 2] - base[i, 2]
        length = math.sqrt((sx * sx + sz * sz) + sy * sy)
        lengths[i] = length
        nx, ny, nz = sx / length, sy / length, sz / length
        rx, ry, rz = lever[i, 0], lever[i, 1], lever[i, 2]
        jac[i, 0] = nx
        jac[i, 1] = ny
        jac[i, 2] = nz
        jac[i, 3] = ry * nz - rz * ny
        jac[i, 4] = rz * nx - rx * nz
        jac[i, 5] = rx * ny - ry * nx


STEP_OK, STEP_BAD_FORCE, STEP_DIVERGED = 0, 1, 2


@_jit
def step_state(  # pragma: no cover - compiled
    pose: np.ndarray,
    twist: np.ndarray,
    new_pose: np.ndarray,
    new_twist: np.ndarray,
    f: np.ndarray,
    h: float,
    substeps: int,
    method: int,
    base: np.ndarray,
    top: np.ndarray,
    g: np.ndarray,
    m_p: float,
    ib: np.ndarray,
    m_l: float,
    m_u: float,
    d_l: float,
    d_u: float,
    c0: float,
) -> int:
    """:func:`integrate` from ``pose``/``twist`` into ``new_pose``/``new_twist`` (the old state
    stays intact); ``STEP_BAD_FORCE`` for a non-finite force (nothing integrated),
    ``STEP_DIVERGED`` for a non-finite result."""
    for i in range(6):
        if not math.isfinite(f[i]):
            return STEP_BAD_FORCE
        new_pose[i] = pose[i]
        new_twist[i] = twist[i]
    integrate(
        new_pose, new_twist, f, h, substeps, method, base, top, g, m_p, ib, m_l, m_u, d_l, d_u, c0
    )
    for i in range(6):
        if not (math.isfinite(new_pose[i]) and math.isfinite(new_twist[i])):
            return STEP_DIVERGED
    return STEP_OK
