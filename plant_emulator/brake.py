"""Holding brakes and the stopping ramp: leg forces that impose a leg velocity.

Each leg is, per integration substep, in one of three modes (:class:`LegMode`):

* ``FREE`` -- the drive's force acts (operation enabled, brake released);
* ``BRAKED`` -- the holding brake clamps the leg (every CiA 402 state except operation
  enabled, and the first ``drive.brake_release_s`` of it). The brake produces whatever force
  keeps the leg's velocity at ~0, with a Baumgarte correction towards the length at which it
  engaged; beyond ``drive.brake_hold_n`` it slips: its force stays at the cap, the leg moves,
  and the brake re-grips at the length it slipped to;
* ``RAMP`` -- quick stop / fault reaction: the drive itself brings its leg velocity to 0 at
  ``drive.quick_stop_decel_m_s2`` (the target velocity moves towards 0 by at most
  ``decel * h`` per substep), with a force up to ``drive.force_limit_n``; once
  ``|leg velocity| < RAMP_DONE_M_S`` the brake engages (the leg becomes ``BRAKED``).

The constrained legs' forces come from the dynamics ``M nu_dot + h = J^T f`` with the free legs'
forces known. Leg accelerations are ``l_ddot = J nu_dot + c`` (``c``: the velocity-product term
of the leg rates); requiring the constrained legs B to reach their target velocity at the end
of the substep, ``l_dot_B + h l_ddot_B = v_target``, gives

    (J_B M^-1 J_B^T) lambda_B = (v_target - l_dot_B) / h - c_B - J_B M^-1 (J^T f_0 - h)

with ``f_0`` the forces without the constraint (the drive force of a braked leg, 0 for a
ramping one) and ``lambda`` the brake's (or the ramp's) share. Each ``|lambda_i|`` is capped;
a leg at its cap is fixed there and the others are solved again (active set), so several
slipping brakes couple correctly. The forces are then held over the substep (RK4 in the plant).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.platform.dynamics import Dynamics
from hil.platform.errors import StateError
from hil.platform.kinematics import rotation
from plant_emulator import kernel

FloatArray = NDArray[np.float64]

BAUMGARTE = 0.2
"""Fraction of a braked leg's position error (to its lock length) removed per substep."""
RAMP_DONE_M_S = 1e-3
"""A ramping leg slower than this is stopped: its brake engages."""
_PROBE_N = 1000.0
"""Force step used to read the columns of ``M^-1 J^T`` off the compiled acceleration
(``nu_dot`` is affine in ``f``, so the step size only affects rounding)."""


class LegMode(enum.Enum):
    FREE = "free"
    BRAKED = "braked"
    RAMP = "ramp"


def leg_dynamics(
    dynamics: Dynamics, pose: FloatArray, twist: FloatArray, base_forces_n: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Readable reference: ``(J M^-1 J^T, l_ddot at base_forces_n, l, l_dot)``.

    ``l_ddot = J nu_dot + c`` with ``c_i = n_i.(w x (w x r_i)) + |s_dot_perp,i|^2 / l_i``.
    """
    terms = dynamics.terms(pose, twist)
    jac = terms.jacobian
    sol = np.linalg.solve(terms.mass, np.column_stack([jac.T, terms.bias]))
    minv_jt, minv_h = sol[:, :6], sol[:, 6]
    r = dynamics.top @ rotation(pose[3:]).T
    w = twist[3:]
    w_r = np.cross(w, r)
    n = jac[:, :3]
    perp = twist[:3] + w_r - terms.rates[:, None] * n
    c = (np.cross(w, w_r) * n).sum(axis=1) + (perp * perp).sum(axis=1) / terms.lengths
    leg_acc = jac @ (minv_jt @ base_forces_n - minv_h) + c
    return jac @ minv_jt, leg_acc, terms.lengths, terms.rates


def _jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    if kernel.HAVE_NUMBA:
        from numba import njit

        return njit(cache=True, fastmath=False, nogil=True)(fn)  # type: ignore[no-any-return]
    return fn


@_jit
def _leg_dynamics_kernel(  # pragma: no cover - compiled
    pose: np.ndarray,
    twist: np.ndarray,
    f0: np.ndarray,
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
    a_out: np.ndarray,
    acc_out: np.ndarray,
    len_out: np.ndarray,
    rate_out: np.ndarray,
) -> None:
    """The same as :func:`leg_dynamics`, from the compiled forward dynamics."""
    nu0 = np.empty(6)
    kernel.acceleration(pose, twist, f0, base, top, g, m_p, ib, m_l, m_u, d_l, d_u, c0, nu0)
    minv_jt = np.empty((6, 6))
    f = f0.copy()
    tmp = np.empty(6)
    for j in range(6):
        f[j] = f0[j] + _PROBE_N
        kernel.acceleration(pose, twist, f, base, top, g, m_p, ib, m_l, m_u, d_l, d_u, c0, tmp)
        f[j] = f0[j]
        for i in range(6):
            minv_jt[i, j] = (tmp[i] - nu0[i]) / _PROBE_N
    ca, sa = math.cos(pose[3]), math.sin(pose[3])
    cb, sb = math.cos(pose[4]), math.sin(pose[4])
    cg, sg = math.cos(pose[5]), math.sin(pose[5])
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
    wx, wy, wz = twist[3], twist[4], twist[5]
    jac = np.empty((6, 6))
    for leg in range(6):
        tx, ty, tz = top[leg, 0], top[leg, 1], top[leg, 2]
        rx = rot[0, 0] * tx + rot[0, 1] * ty + rot[0, 2] * tz
        ry = rot[1, 0] * tx + rot[1, 1] * ty + rot[1, 2] * tz
        rz = rot[2, 0] * tx + rot[2, 1] * ty + rot[2, 2] * tz
        sx = pose[0] + rx - base[leg, 0]
        sy = pose[1] + ry - base[leg, 1]
        sz = pose[2] + rz - base[leg, 2]
        length = math.sqrt(sx * sx + sy * sy + sz * sz)
        nx, ny, nz = sx / length, sy / length, sz / length
        wrx = wy * rz - wz * ry
        wry = wz * rx - wx * rz
        wrz = wx * ry - wy * rx
        sdx, sdy, sdz = twist[0] + wrx, twist[1] + wry, twist[2] + wrz
        ld = nx * sdx + ny * sdy + nz * sdz
        px, py, pz = sdx - ld * nx, sdy - ld * ny, sdz - ld * nz
        cx = wy * wrz - wz * wry
        cy = wz * wrx - wx * wrz
        cz = wx * wry - wy * wrx
        jac[leg, 0], jac[leg, 1], jac[leg, 2] = nx, ny, nz
        jac[leg, 3] = ry * nz - rz * ny
        jac[leg, 4] = rz * nx - rx * nz
        jac[leg, 5] = rx * ny - ry * nx
        len_out[leg] = length
        rate_out[leg] = ld
        acc = nx * cx + ny * cy + nz * cz + (px * px + py * py + pz * pz) / length
        for k in range(6):
            acc += jac[leg, k] * nu0[k]
        acc_out[leg] = acc
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += jac[i, k] * minv_jt[k, j]
            a_out[i, j] = s


def leg_dynamics_compiled(
    dynamics: Dynamics, pose: FloatArray, twist: FloatArray, base_forces_n: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`leg_dynamics` from the compiled kernel (what the emulator uses)."""
    d = dynamics
    a = np.empty((6, 6))
    acc = np.empty(6)
    lengths = np.empty(6)
    rates = np.empty(6)
    _leg_dynamics_kernel(
        pose, twist, np.asarray(base_forces_n, dtype=float), d.base, d.top, d.g, d.m_p,
        d.inertia_body, d.m_l, d.m_u, d.d_l, d.d_u, d.c0, a, acc, lengths, rates,
    )  # fmt: skip
    return a, acc, lengths, rates


def constraint_forces(
    a_full: FloatArray,
    leg_acc_0: FloatArray,
    rates_m_s: FloatArray,
    legs: NDArray[np.intp],
    target_rates_m_s: FloatArray,
    caps_n: FloatArray,
    h_s: float,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``lambda`` of the constrained ``legs`` and which of them are at their cap.

    ``a_full = J M^-1 J^T`` and ``leg_acc_0`` (leg accelerations without the constraint) come
    from :func:`leg_dynamics`; ``target_rates_m_s`` and ``caps_n`` are indexed like ``legs``.
    """
    a_bb = a_full[np.ix_(legs, legs)]
    rhs = (target_rates_m_s - rates_m_s[legs]) / h_s - leg_acc_0[legs]
    lam: FloatArray = np.asarray(np.linalg.solve(a_bb, rhs), dtype=np.float64)
    if not (np.abs(lam) > caps_n).any():  # the usual case: no brake slips
        return lam, np.zeros(len(legs), dtype=bool)
    return _capped_solve(a_bb, rhs, caps_n)


def _capped_solve(
    a_bb: FloatArray, rhs: FloatArray, caps_n: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Active set: fix the legs beyond their cap there, solve the others, until none is."""
    count = len(rhs)
    lam = np.zeros(count)
    capped = np.zeros(count, dtype=bool)
    for _ in range(count):
        free = ~capped
        r = rhs[free] - a_bb[np.ix_(free, capped)] @ lam[capped]
        lam[free] = np.linalg.solve(a_bb[np.ix_(free, free)], r)
        over = free & (np.abs(lam) > caps_n)
        if not over.any():
            break
        lam[over] = np.sign(lam[over]) * caps_n[over]
        capped |= over
        if capped.all():
            break
    return lam, capped


_FREE, _BRAKED, _RAMP = 0, 1, 2
_MODES = (LegMode.FREE, LegMode.BRAKED, LegMode.RAMP)


@_jit
def _constraint_setup(  # pragma: no cover - compiled
    mode: np.ndarray,
    drive_n: np.ndarray,
    pose: np.ndarray,
    twist: np.ndarray,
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
    lock_length: np.ndarray,
    ramp_rate: np.ndarray,
    decel_step: float,
    h_s: float,
    hold_n: float,
    limit_n: float,
    forces_out: np.ndarray,
    a_full: np.ndarray,
    leg_acc: np.ndarray,
    lengths: np.ndarray,
    rates: np.ndarray,
    legs: np.ndarray,
    a_bb: np.ndarray,
    rhs: np.ndarray,
    caps: np.ndarray,
) -> int:
    """Everything of :meth:`LegConstraints.forces` before the solve, as its numpy form
    computes it: completes stopped ramps (``mode``, ``lock_length`` in place), moves the
    ramps' target rates on, and writes the constrained legs' system ``a_bb lambda = rhs``
    and caps; returns how many legs are constrained (the first rows of the outputs)."""
    n = mode.shape[0]
    for i in range(n):  # a ramping drive's own force replaces its command
        forces_out[i] = 0.0 if mode[i] == _RAMP else drive_n[i]
    _leg_dynamics_kernel(
        pose, twist, forces_out, base, top, g, m_p, ib, m_l, m_u, d_l, d_u, c0,
        a_full, leg_acc, lengths, rates,
    )  # fmt: skip
    count = 0
    for i in range(n):
        if mode[i] == _RAMP and abs(rates[i]) < RAMP_DONE_M_S:
            mode[i] = _BRAKED  # stopped: the brake engages where the leg is
            lock_length[i] = lengths[i]
        if mode[i] == _RAMP:  # np.sign(v) * np.maximum(|v| - decel h, 0), NaN kept
            v = ramp_rate[i]
            slower = abs(v) - decel_step
            if not (slower >= 0.0 or slower != slower):
                slower = 0.0
            sign = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else (0.0 if v == 0.0 else v))
            ramp_rate[i] = sign * slower
        if mode[i] != _FREE:
            legs[count] = i
            count += 1
    for k in range(count):
        i = legs[k]
        if mode[i] == _BRAKED:
            target = -BAUMGARTE * (lengths[i] - lock_length[i]) / h_s
            caps[k] = hold_n
        else:
            target = ramp_rate[i]
            caps[k] = limit_n
        rhs[k] = (target - rates[i]) / h_s - leg_acc[i]
        for m in range(count):
            a_bb[k, m] = a_full[i, legs[m]]
    return count


@_jit
def _within_caps(lam: np.ndarray, caps: np.ndarray, count: int) -> bool:  # pragma: no cover
    # an explicit loop, not all(<generator>): numba compiles loops, not generator arguments
    for k in range(count):  # noqa: SIM110
        if abs(lam[k]) > caps[k]:
            return False
    return True


@_jit
def _apply_constraint(  # pragma: no cover - compiled
    lam: np.ndarray,
    capped: np.ndarray,
    count: int,
    legs: np.ndarray,
    mode: np.ndarray,
    constraint_n: np.ndarray,
    slipping: np.ndarray,
    forces: np.ndarray,
) -> None:
    """``lambda`` onto the constrained legs' forces; a braked leg at its cap slips."""
    for i in range(mode.shape[0]):
        constraint_n[i] = 0.0
        slipping[i] = False
    for k in range(count):
        i = legs[k]
        constraint_n[i] = lam[k]
        slipping[i] = capped[k] and mode[i] == _BRAKED
        forces[i] += lam[k]


class LegConstraints:
    """Per-leg brake / ramp state and the forces it imposes (see the module docstring)."""

    def __init__(
        self,
        *,
        brake_hold_n: float,
        force_limit_n: float,
        quick_stop_decel_m_s2: float,
        leg_count: int = 6,
    ) -> None:
        self.brake_hold_n = brake_hold_n
        self.force_limit_n = force_limit_n
        self.decel_m_s2 = quick_stop_decel_m_s2
        self._mode = np.zeros(leg_count, dtype=np.int8)
        self.lock_length_m = np.zeros(leg_count)
        self.ramp_rate_m_s = np.zeros(leg_count)  # the ramp's target leg velocity
        self.constraint_n = np.zeros(leg_count)  # lambda of the last substep (0 if free)
        self.slipping = np.zeros(leg_count, dtype=bool)
        self.active = False  # any leg not FREE: the period needs substeps and the solver
        # work arrays of forces(): one set per object, reused every substep
        n = leg_count
        self._forces = np.zeros(n)
        self._a_full = np.zeros((n, n))
        self._leg_acc = np.zeros(n)
        self._lengths = np.zeros(n)
        self._rates = np.zeros(n)
        self._legs = np.zeros(n, dtype=np.intp)
        self._a_bb = np.zeros((n, n))
        self._rhs = np.zeros(n)
        self._caps = np.zeros(n)
        self._no_cap = np.zeros(n, dtype=bool)

    def _update(self) -> None:
        self.active = bool(self._mode.any())

    def mode(self, leg_index: int) -> LegMode:
        return _MODES[int(self._mode[leg_index])]

    def modes(self) -> tuple[LegMode, ...]:
        return tuple(_MODES[int(m)] for m in self._mode)

    def braked(self) -> tuple[bool, ...]:
        return tuple(bool(m == _BRAKED) for m in self._mode)

    def engage(self, leg_index: int, length_m: float) -> None:
        """Engage the brake of one leg at ``length_m`` (no-op if it is already braked)."""
        if self._mode[leg_index] != _BRAKED:
            self._mode[leg_index] = _BRAKED
            self.lock_length_m[leg_index] = length_m
            self._update()

    def release(self, leg_index: int) -> None:
        self._mode[leg_index] = _FREE
        self.constraint_n[leg_index] = 0.0
        self.slipping[leg_index] = False
        self._update()

    def start_ramp(self, leg_index: int, rate_m_s: float) -> None:
        """Start decelerating one free leg from its current rate (no-op unless it is free)."""
        if self._mode[leg_index] == _FREE:
            self._mode[leg_index] = _RAMP
            self.ramp_rate_m_s[leg_index] = rate_m_s
            self._update()

    def forces(
        self,
        dynamics: Dynamics,
        pose: FloatArray,
        twist: FloatArray,
        drive_n: FloatArray,
        h_s: float,
    ) -> FloatArray:
        """Leg forces for the next substep of ``h_s``: ``drive_n`` for the free legs, the
        solver's for the others. Completes ramps (a stopped leg's brake engages).

        Returns an array owned by this object, overwritten by the next call. The compiled
        setup and apply steps compute what the numpy form (:func:`leg_dynamics`,
        :func:`constraint_forces`) does, in the same floating-point operations; the solve
        itself stays :func:`numpy.linalg.solve` (LAPACK), as there."""
        d = dynamics
        count = _constraint_setup(
            self._mode, drive_n, pose, twist, d.base, d.top, d.g, d.m_p, d.inertia_body,
            d.m_l, d.m_u, d.d_l, d.d_u, d.c0, self.lock_length_m, self.ramp_rate_m_s,
            self.decel_m_s2 * h_s, h_s, self.brake_hold_n, self.force_limit_n,
            self._forces, self._a_full, self._leg_acc, self._lengths, self._rates,
            self._legs, self._a_bb, self._rhs, self._caps,
        )  # fmt: skip
        a_bb = self._a_bb[:count, :count]
        rhs = self._rhs[:count]
        caps = self._caps[:count]
        try:
            lam = np.linalg.solve(a_bb, rhs)
            capped = self._no_cap
            if not _within_caps(lam, caps, count):  # a brake slips: the active-set solve
                lam, capped = _capped_solve(a_bb, rhs, caps)
        except np.linalg.LinAlgError as exc:  # a diverged state, not a user-facing traceback
            raise StateError(
                f"brakes: the constraint system of {count} held leg(s) is singular at pose "
                f"{np.round(pose, 6).tolist()}: the plant's state diverged (control period "
                "or plant substep too long for this platform?)"
            ) from exc
        _apply_constraint(
            lam, capped, count, self._legs, self._mode, self.constraint_n, self.slipping,
            self._forces,
        )  # fmt: skip
        return self._forces

    def after_step(self, lengths_m: Callable[[], FloatArray]) -> None:
        """A slipping brake re-grips where the leg slipped to (``lengths_m``: the legs'
        lengths now, called only if a brake slipped)."""
        if self.slipping.any():
            now = lengths_m()
            self.lock_length_m[self.slipping] = now[self.slipping]
