"""The model-free cross-coupled law of ref. [23], eqs. (16)-(17) of the paper (Remark 5).

    tau_i = K^M c^-1 (u_dot - c_dot q_dot) + K^C c^-1 u + sign(c^-1 r) K^N
            + K_r c^-1 r + c^T K_eps (eps_i - eps_{i-1})                           (16)
    K^N   = D^M |c^-1 (u_dot - c_dot q_dot)| + D^C |c^-1 u|                        (17)

with fixed gains required to satisfy

    (1) lambda_min(K_r) >= lambda_max(M_i(q) d(c_i^-1)/dt c_i)
    (2) D^M >= |K^M - M_i(q)|,   D^C >= |K^C - C_i(q, q_dot)|.

This is the paper's (18)-(19) with the gravity compensator (K^G, D^G) removed and the
adaptation (22) switched off (Remark 10), so :class:`CccUnit` is a :class:`FafsUnit` with those
settings; the errors (5), (9)-(13) and every open choice (coupling, sign(), discretization) are
fafs's (:mod:`hil.controllers.fafs`). **There is no gravity term**, as the paper stresses
(Remark 5: "does not consider gravity effect"): with fixed gains the weight of the platform
(about 3250 .. 4080 N per leg) is carried by ``K_r r``, so the legs sag by about
``G_i / (K_r Lambda)`` (8 mm with the defaults); the run reports it as it is.

The gains, from the platform (:func:`condition_bounds`, README "Controller comparison"). The
paper's decentralized model (4) has a scalar ``M_i``, ``C_i`` per leg; the true joint-space
model is coupled (``M_q = J^-T M J^-1``, off-diagonal row sums up to 1.6 x the diagonal on this
platform), so we take ``M_i`` = the diagonal entry ``(M_q)_ii`` and ``C_i`` = the diagonal of a
Coriolis matrix with ``M_q_dot - 2 C_q`` skew (Property 4), which forces ``C_ii = M_q_ii_dot / 2``
whatever the factorization. Along the paper's trajectory (eqs. 30-34, 50 ms corner blends):

- ``M_i`` in 649.9 .. 811.9 kg -> ``K^M = 731`` kg (mid-range), ``D^M = 100`` kg >= 81.0;
- ``C_i`` in -17.0 .. 45.1 N s/m -> ``K^C = 14`` N s/m, ``D^C = 40`` N s/m >= 31.1;
- (1): with ``coupling="unity"`` (default) ``c`` is constant, ``d(c^-1)/dt = 0`` and the bound
  is 0; with ``coupling="normalized"`` (``c = q0/q^d``) it is ``max M_i |q_dot^d| / q^d`` = 76.0
  N s/m. ``K_r = 5e4`` N s/m (Table 1's K_r_hat(0): the proposed law's starting gain) meets both.
- ``K_eps = 5e4`` N/m, ``mu = Lambda = 10`` 1/s: Table 1.

The off-diagonal coupling is outside what (1)-(2) cover (the paper's model omits it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hil.controllers.base import ControllerConfigError, LegUnit, build_config, choice, gain
from hil.controllers.fafs import FafsConfig, FafsUnit

if TYPE_CHECKING:
    from hil.node.trajectory import WorkspaceTrajectory
    from hil.platform.params import PlatformParams

NAME = "ccc"
BOUNDS_STEP_S = 0.01
"""Sampling of the trajectory for :func:`condition_bounds`."""


@dataclasses.dataclass(frozen=True)
class CccConfig:
    """Fixed gains of (16)-(17); defaults meet (1)-(2) on the paper's platform (module doc)."""

    mu: float = gain(10.0, maximum=1e4)  # 1/s, (10), (12)
    Lambda: float = gain(10.0, maximum=1e4)  # 1/s, (12), (13)
    K_M: float = gain(731.0, maximum=1e6)  # kg
    K_C: float = gain(14.0, maximum=1e8)  # N s/m
    D_M: float = gain(100.0, maximum=1e6)  # kg
    D_C: float = gain(40.0, maximum=1e8)  # N s/m
    K_r: float = gain(5.0e4, maximum=1e9)  # N s/m
    K_eps: float = gain(5.0e4, maximum=1e9)  # N/m
    coupling: str = choice("unity", "normalized")
    q0_m: float | None = gain(None, maximum=100.0)
    sign_mode: str = choice("sign", "sat")
    boundary_layer_m_s: float = gain(0.005, maximum=10.0, minimum=1e-9)

    def as_fafs(self) -> FafsConfig:
        """The same law as :class:`FafsConfig`: no gravity terms, no adaptation (Remark 10)."""
        return FafsConfig(
            mu=self.mu,
            Lambda=self.Lambda,
            K_M=self.K_M,
            K_C=self.K_C,
            K_G=0.0,
            d_M=0.0,
            d_C=0.0,
            d_G=0.0,
            D_M_0=self.D_M,
            D_C_0=self.D_C,
            D_G_0=0.0,
            k_r=0.0,
            K_r_0=self.K_r,
            K_eps=self.K_eps,
            coupling=self.coupling,
            q0_m=self.q0_m,
            sign_mode=self.sign_mode,
            boundary_layer_m_s=self.boundary_layer_m_s,
        )


def parse_config(config: Mapping[str, object]) -> CccConfig:
    cfg = build_config(CccConfig, NAME, config)
    if cfg.coupling == "normalized" and cfg.q0_m is None:
        raise ControllerConfigError(
            f"{NAME} config 'q0_m': value None; required (> 0) when coupling = 'normalized'"
        )
    return cfg


class CccUnit(FafsUnit):
    """One leg of (16)-(17): a fafs unit with K^G = D^G = 0 and fixed gains."""

    __slots__ = ()
    controller_name = NAME

    def adaptive_gains(self) -> dict[str, float]:
        """None: the gains of (16)-(17) are fixed (:meth:`state` has no estimate either)."""
        return {}

    def _state(self) -> dict[str, float]:
        state = super()._state()
        for key in ("K_r_hat", "D_M_hat", "D_C_hat", "D_G_hat"):  # fixed here: not estimates
            state.pop(key)
        state["K_N"] = state.pop("K_N_hat")  # (17)
        return state


def make_units(config: Mapping[str, object], leg_count: int, period_s: float) -> list[LegUnit]:
    """Registry factory: ``leg_count`` independent :class:`CccUnit` s."""
    fafs = parse_config(config).as_fafs()
    return [CccUnit(fafs, i, leg_count, period_s) for i in range(leg_count)]


# --- the bounds of conditions (1)-(2) ---------------------------------------------------------
@dataclass(frozen=True)
class ConditionBounds:
    """What conditions (1)-(2) need on a platform along a trajectory (min/max over legs, t)."""

    m_min_kg: float  # min of M_i = (J^-T M J^-1)_ii
    m_max_kg: float
    c_min_n_s_m: float  # min of C_i = d/dt (M_i) / 2
    c_max_n_s_m: float
    k_r_unity_n_s_m: float  # bound of (1) with constant c (0)
    k_r_normalized_n_s_m: float  # bound of (1) with c = q0 / q^d: max M_i |q_dot^d| / q^d
    off_diagonal_ratio: float  # max over legs, t of sum_j!=i |M_q_ij| / M_q_ii

    def satisfied_by(self, cfg: CccConfig) -> dict[str, bool]:
        """Each of conditions (1)-(2) for ``cfg`` (at its coupling)."""
        k_r_bound = (
            self.k_r_normalized_n_s_m if cfg.coupling == "normalized" else self.k_r_unity_n_s_m
        )
        return {
            "(1) K_r": cfg.K_r >= k_r_bound,
            "(2) D_M": max(abs(cfg.K_M - self.m_min_kg), abs(cfg.K_M - self.m_max_kg)) <= cfg.D_M,
            "(2) D_C": max(abs(cfg.K_C - self.c_min_n_s_m), abs(cfg.K_C - self.c_max_n_s_m))
            <= cfg.D_C,
        }


def condition_bounds(
    params: PlatformParams | None = None,
    trajectory: WorkspaceTrajectory | None = None,
    step_s: float = BOUNDS_STEP_S,
) -> ConditionBounds:
    """Bounds of (1)-(2) from the emulator's true model along ``trajectory`` (default: the
    paper's, 50 ms blends). ``C_i = dM_i/dt / 2`` by a central difference of ``M_i`` along the
    desired pose rate (exact local derivative, no time sampling)."""
    from hil.node.trajectory import paper_trajectory
    from hil.platform.dynamics import Dynamics
    from hil.platform.kinematics import Kinematics
    from hil.platform.params import load_params

    p = params if params is not None else load_params()
    path = trajectory if trajectory is not None else paper_trajectory(blend_s=0.05)
    dyn = Dynamics(p)
    kin = Kinematics(p.base_joints_m, p.top_joints_m)

    def joint_inertia(pose: np.ndarray) -> np.ndarray:
        t = dyn.terms(pose, np.zeros(6))
        j_inv = np.linalg.inv(t.jacobian)
        return j_inv.T @ t.mass @ j_inv  # M_q = J^-T M J^-1

    h = 1e-6  # s, along the pose rate
    m_ii, c_ii, k1, off = [], [], [], []
    for t_s in np.arange(path.start_s, path.end_s + 1.0 + 1e-9, step_s):
        pose, rate, accel = path.sample(float(t_s))
        m_q = joint_inertia(pose)
        diag = np.diag(m_q)
        m_ii.append(diag)
        off.append((np.abs(m_q).sum(axis=1) - diag) / diag)
        d_diag = np.diag(joint_inertia(pose + h * rate)) - np.diag(joint_inertia(pose - h * rate))
        c_ii.append(0.5 * d_diag / (2 * h))
        q, q_dot, _ = kin.leg_rates(pose, rate, accel)
        k1.append(diag * np.abs(q_dot) / q)  # M_i |d(c^-1)/dt| c with c = q0 / q^d
    m, c = np.array(m_ii), np.array(c_ii)
    return ConditionBounds(
        float(m.min()),
        float(m.max()),
        float(c.min()),
        float(c.max()),
        0.0,
        float(np.max(k1)),
        float(np.max(off)),
    )
