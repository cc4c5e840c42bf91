"""Fully adaptive feedforward-feedback synchronized control (Zhao, Li, Gao), one unit per leg.

The law, eqs. (5)-(13) and (18)-(22), for leg i with neighbours i-1 and i+1 (cyclic):

- (5)  ``dq_i = q_i^d - q_i``
- (9)  ``eps_i = c_i dq_i - c_{i+1} dq_{i+1}``, ``eps_{i-1} = c_{i-1} dq_{i-1} - c_i dq_i``
- (10) ``e_i = c_i dq_i + mu * integral(eps_i - eps_{i-1})``
- (11) ``e_dot_i = c_dot_i dq_i + c_i dq_dot_i + mu (eps_i - eps_{i-1})``
- (12) ``u_i = c_i q_dot_i^d + c_dot_i dq_i + mu (eps_i - eps_{i-1}) + Lambda e_i``
- (13) ``r_i = u_i - c_i q_dot_i`` (``= e_dot_i + Lambda e_i``)
- ``u_dot_i = c_dot q_dot^d + c q_ddot^d + c_ddot dq + c_dot dq_dot
  + mu (eps_dot_i - eps_dot_{i-1}) + Lambda e_dot_i``, computed analytically (not differenced),
  with ``dq_dot = q_dot^d - q_dot`` from the measured velocity and ``eps_dot`` from the
  neighbours' exchanged ``d/dt(c dq)``
- (18) ``tau_i = K^M c^-1 (u_dot - c_dot q_dot) + K^C c^-1 u + K^G + sign(c^-1 r) K^N_hat
  + K_r_hat c^-1 r + c K_eps (eps_i - eps_{i-1})``
- (19) ``K^N_hat = D^M_hat |c^-1 (u_dot - c_dot q_dot)| + D^C_hat |c^-1 u| + D^G_hat``
- (22) ``K_r_hat' = k_r |c^-1 r|^2``, ``D^M_hat' = d^M |c^-1 r| |c^-1 (u_dot - c_dot q_dot)|``,
  ``D^C_hat' = d^C |c^-1 r| |c^-1 u|``, ``D^G_hat' = d^G |c^-1 r|``

Sign convention (checked in the tests): ``tau`` acts along the leg, positive extends it; the
plant is ``M q_ddot + C q_dot + G = tau`` with ``dq = q^d - q``. A leg behind its desired
trajectory has ``dq > 0``, ``e > 0``, ``r > 0``, and every feedback term of (18) then adds
extension force; ``eps_i - eps_{i-1} = 2 c_i dq_i - c_{i-1} dq_{i-1} - c_{i+1} dq_{i+1}`` is
positive when leg i lags more than its neighbours, so the K_eps term pushes it too.

Choices the paper leaves open (each selectable in :class:`FafsConfig`):

- Discretization: all quantities at the control instant ``t_k``; the integral of (10) and the
  adaptive laws (22) by explicit (forward) Euler with the fixed period ``dt``, applied *after*
  ``tau_k`` is computed (so ``tau_k`` uses the integral and estimates of ``t_k``).
- Coupling coefficient ``c_i(t)`` (``coupling``):
  ``"unity"`` (default): ``c_i = 1``, ``c_dot = c_ddot = 0``; the synchronization function (7)
  ``c_i q_i^d = c_j q_j^d`` then holds only where the desired leg lengths happen to be equal.
  ``"normalized"``: ``c_i(t) = q0 / q_i^d(t)`` with the constant ``q0_m`` (e.g. the mean home
  leg length, :func:`q0_from_params`), so (7) holds exactly, ``c_i q_i^d = q0`` for all i, t;
  ``c_dot = -c q_dot^d / q^d`` and ``c_ddot = c (2 (q_dot^d)^2 / q^d - q_ddot^d) / q^d``.
  With c dimensionless, ``c dq`` and ``eps`` are in m and ``c^-1 r`` in m/s either way.
- ``sign()`` of (18) (``sign_mode``): ``"sign"`` (default, exact; ``sign(0) = 0``) or ``"sat"``,
  a boundary layer ``clamp(c^-1 r / boundary_layer_m_s, -1, 1)`` (a deviation from the paper,
  against chattering). The adaptive laws (22) are unchanged by the boundary layer.
- Initial state: integral 0, estimates at Table 1's initial values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING

from hil.controllers.base import (
    ControllerConfigError,
    Exchange,
    LegUnit,
    build_config,
    choice,
    gain,
)

if TYPE_CHECKING:
    from hil.platform.params import PlatformParams

NAME = "fafs"


@dataclasses.dataclass(frozen=True)
class FafsConfig:
    """Gains of the law; defaults are the paper's Table 1. Every gain must be > 0.

    Units as (18), (19), (22) imply with c dimensionless (the paper gives none): mu, Lambda
    1/s; K_M, D_M kg; K_C, D_C, K_r N s/m; K_G, D_G N; K_eps N/m; adaptation rates
    k_r, d_C N s^2/m^3; d_M kg s^2/m^2; d_G N/m.
    """

    mu: float = gain(10.0, maximum=1e4)  # coupling parameter of (10), (12)
    Lambda: float = gain(10.0, maximum=1e4)  # feedback gain of (12), (13)
    K_M: float = gain(1.0, maximum=1e6)  # feedforward gain of (18)
    K_C: float = gain(1.0, maximum=1e8)
    K_G: float = gain(300.0, maximum=1e7)  # gravity compensator of (18), N
    # Adaptation rates of (22), named as the paper's d^M, d^C, d^G (hence the noqa).
    d_M: float = gain(1.0, maximum=1e9)  # noqa: N815
    d_C: float = gain(1.0, maximum=1e9)  # noqa: N815
    d_G: float = gain(1.0, maximum=1e9)  # noqa: N815
    D_M_0: float = gain(0.8, maximum=1e6)  # initial estimates D^M_hat(0), D^C_hat(0), D^G_hat(0)
    D_C_0: float = gain(0.8, maximum=1e8)
    D_G_0: float = gain(200.0, maximum=1e7)
    k_r: float = gain(200000.0, maximum=1e12)  # adaptation rate of K_r_hat (22)
    K_r_0: float = gain(50000.0, maximum=1e9)  # K_r_hat(0)
    K_eps: float = gain(50000.0, maximum=1e9)  # synchronization feedback gain of (18), N/m
    coupling: str = choice("unity", "normalized")
    # constant of the normalized coupling c_i = q0 / q_i^d, m
    q0_m: float | None = gain(None, maximum=100.0)
    sign_mode: str = choice("sign", "sat")
    # Width of "sat" in c^-1 r (m/s). Default 0.005: a K^N of ~200 N spread over it is a local
    # gain of ~4e4 N s/m, the order of K_r(0), so the layer roughly doubles the feedback near 0.
    boundary_layer_m_s: float = gain(0.005, maximum=10.0, minimum=1e-9)


def parse_config(config: Mapping[str, object]) -> FafsConfig:
    """Validate a mapping into :class:`FafsConfig` (unknown key / non-positive gain refused)."""
    cfg = build_config(FafsConfig, NAME, config)
    if cfg.coupling == "normalized" and cfg.q0_m is None:
        raise ControllerConfigError(
            f"{NAME} config 'q0_m': value None; required (> 0) when coupling = 'normalized'"
        )
    return cfg


def q0_from_params(params: PlatformParams) -> float:
    """Mean home leg length (m) of a platform: a natural ``q0_m`` for ``coupling="normalized"``."""
    from hil.platform.kinematics import Kinematics

    kin = Kinematics(params.base_joints_m, params.top_joints_m)
    return float(kin.inverse(params.home_pose).mean())


class FafsUnit(LegUnit):
    """One leg's fully adaptive synchronized controller (eqs. (5)-(13), (18)-(22))."""

    __slots__ = (
        "_D_C",
        "_D_G",
        "_D_M",
        "_K_N",
        "_K_r",
        "_c",
        "_c_ddot",
        "_c_dot",
        "_c_dq",
        "_c_dq_dot",
        "_cfg",
        "_dq",
        "_dq_dot",
        "_e",
        "_e_dot",
        "_eps",
        "_eps_prev",
        "_integral",
        "_normalized",
        "_q_dot",
        "_qd_ddot",
        "_qd_dot",
        "_r",
        "_sat",
        "_tau",
        "_u",
        "_u_dot",
    )

    controller_name = NAME

    def __init__(self, config: FafsConfig, leg_index: int, leg_count: int, period_s: float) -> None:
        super().__init__(leg_index, leg_count, period_s)
        self._cfg = dataclasses.replace(config)  # own copy: nothing shared between units
        self._normalized = config.coupling == "normalized"
        self._sat = config.sign_mode == "sat"
        # Initial state: integral of (10) zero, estimates at their Table 1 initial values.
        self._integral = 0.0
        self._K_r = config.K_r_0
        self._D_M = config.D_M_0
        self._D_C = config.D_C_0
        self._D_G = config.D_G_0
        # This cycle's values (logged by state()).
        self._c = 1.0
        self._c_dot = self._c_ddot = 0.0
        self._dq = self._dq_dot = self._c_dq = self._c_dq_dot = 0.0
        self._q_dot = self._qd_dot = self._qd_ddot = 0.0
        self._eps = self._eps_prev = self._e = self._e_dot = 0.0
        self._u = self._u_dot = self._r = self._K_N = self._tau = 0.0

    def _prepare(
        self,
        q_m: float,
        q_dot_m_s: float,
        qd_m: float,
        qd_dot_m_s: float,
        qd_ddot_m_s2: float,
    ) -> Exchange:
        dq = qd_m - q_m  # (5)
        dq_dot = qd_dot_m_s - q_dot_m_s
        if self._normalized:
            # c = q0 / q^d, so c q^d = q0 for every leg: (7) holds exactly.
            inv_qd = 1.0 / qd_m
            c = self._cfg.q0_m * inv_qd  # type: ignore[operator]
            c_dot = -c * qd_dot_m_s * inv_qd
            c_ddot = c * inv_qd * (2.0 * qd_dot_m_s * qd_dot_m_s * inv_qd - qd_ddot_m_s2)
        else:
            c, c_dot, c_ddot = 1.0, 0.0, 0.0
        c_dq = c * dq
        c_dq_dot = c_dot * dq + c * dq_dot
        self._c = c
        self._c_dot = c_dot
        self._c_ddot = c_ddot
        self._dq = dq
        self._dq_dot = dq_dot
        self._c_dq = c_dq
        self._c_dq_dot = c_dq_dot
        self._q_dot = q_dot_m_s
        self._qd_dot = qd_dot_m_s
        self._qd_ddot = qd_ddot_m_s2
        return Exchange(c_dq, c_dq_dot)

    def _update(
        self, prev_c_dq: float, prev_c_dq_dot: float, next_c_dq: float, next_c_dq_dot: float
    ) -> float:
        cfg = self._cfg
        mu = cfg.mu
        lam = cfg.Lambda
        c, c_dot, c_ddot = self._c, self._c_dot, self._c_ddot
        dq, dq_dot = self._dq, self._dq_dot
        c_dq, c_dq_dot = self._c_dq, self._c_dq_dot
        q_dot, qd_dot = self._q_dot, self._qd_dot

        eps = c_dq - next_c_dq  # (9) eps_i
        eps_prev = prev_c_dq - c_dq  # (9) eps_{i-1}
        d_eps = eps - eps_prev
        d_eps_dot = (c_dq_dot - next_c_dq_dot) - (prev_c_dq_dot - c_dq_dot)
        e = c_dq + mu * self._integral  # (10)
        e_dot = c_dq_dot + mu * d_eps  # (11): c_dot dq + c dq_dot + mu (eps_i - eps_{i-1})
        u = c * qd_dot + c_dot * dq + mu * d_eps + lam * e  # (12)
        r = u - c * q_dot  # (13)
        u_dot = (  # d/dt of (12)
            c_dot * qd_dot
            + c * self._qd_ddot
            + c_ddot * dq
            + c_dot * dq_dot
            + mu * d_eps_dot
            + lam * e_dot
        )
        inv_c = 1.0 / c
        a = inv_c * (u_dot - c_dot * q_dot)  # c^-1 (u_dot - c_dot q_dot)
        b = inv_c * u  # c^-1 u
        s = inv_c * r  # c^-1 r (m/s)
        abs_a, abs_b, abs_s = abs(a), abs(b), abs(s)
        K_N = self._D_M * abs_a + self._D_C * abs_b + self._D_G  # (19)
        if self._sat:
            sgn = s / cfg.boundary_layer_m_s  # boundary layer (deviation, see module doc)
            sgn = 1.0 if sgn > 1.0 else -1.0 if sgn < -1.0 else sgn
        else:
            sgn = 1.0 if s > 0.0 else -1.0 if s < 0.0 else 0.0
        tau = (  # (18)
            cfg.K_M * a + cfg.K_C * b + cfg.K_G + sgn * K_N + self._K_r * s + c * cfg.K_eps * d_eps
        )
        # Forward Euler at dt, after the force: integral of (10) and adaptive laws (22).
        dt = self._period_s
        self._integral += dt * d_eps
        self._K_r += dt * cfg.k_r * abs_s * abs_s
        self._D_M += dt * cfg.d_M * abs_s * abs_a
        self._D_C += dt * cfg.d_C * abs_s * abs_b
        self._D_G += dt * cfg.d_G * abs_s

        self._eps = eps  # (one store each: no tuple packed and unpacked per cycle)
        self._eps_prev = eps_prev
        self._e = e
        self._e_dot = e_dot
        self._u = u
        self._u_dot = u_dot
        self._r = r
        self._K_N = K_N
        self._tau = tau
        return tau

    def adaptive_gains(self) -> dict[str, float]:
        """The estimates of (22), as :meth:`state` gives them (for the monitor's bounds)."""
        return {
            "K_r_hat": self._K_r,
            "D_M_hat": self._D_M,
            "D_C_hat": self._D_C,
            "D_G_hat": self._D_G,
        }

    def _state(self) -> dict[str, float]:
        """This cycle's signals; the estimates and integral already advanced for the next one."""
        return {
            "c": self._c,
            "c_dot": self._c_dot,
            "c_ddot": self._c_ddot,
            "dq": self._dq,
            "dq_dot": self._dq_dot,
            "eps": self._eps,
            "eps_prev": self._eps_prev,
            "e": self._e,
            "e_dot": self._e_dot,
            "u": self._u,
            "u_dot": self._u_dot,
            "r": self._r,
            "K_N_hat": self._K_N,
            "tau_n": self._tau,
            "integral": self._integral,
            "K_r_hat": self._K_r,
            "D_M_hat": self._D_M,
            "D_C_hat": self._D_C,
            "D_G_hat": self._D_G,
        }


def make_units(config: Mapping[str, object], leg_count: int, period_s: float) -> list[LegUnit]:
    """Registry factory: ``leg_count`` independent :class:`FafsUnit` s."""
    cfg = parse_config(config)
    return [FafsUnit(cfg, i, leg_count, period_s) for i in range(leg_count)]
