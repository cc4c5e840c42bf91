"""A-S control: the adaptive synchronized control (ref. [24]) the paper compares against.

Section 4 of the paper states it as

    tau_a = Y(q, q_dot, q_ddot) theta_hat - K_r r - K_e e*
    theta_hat_dot = -P Y^T [r + Y theta_tilde]
    d(P^-1)/dt = -lambda P^-1 + Y^T Y,    lambda = lambda_0 (1 - ||P|| / k_0)

with ``theta = [m_p, m_u, m_l]`` (platform, upper and lower leg part masses),
``theta_hat(0) = [1000, 40, 80]`` and Table 1's ``K_r = 2e5``, ``K_e = 5e4``. This module is that
law made implementable; every choice below is ours where the paper is silent or garbled.

**Not decentralized.** The regressor needs the whole platform's state (its pose from all six
leg lengths, its twist from all six leg velocities), and the adaptation law sums over all legs.
A-S units therefore have ``needs_all_feedback = True``: the controller node hands each one every
leg's FEEDBACK frame of the cycle (they are on the bus anyway), every leg's desired values, and
every leg's command of the previous cycle (the UNIT/COMMAND frames, also on the bus).
Each of the six units runs the *whole* centralized law, a replica with its own estimate, ``P``,
integrals and history (no shared state), and sends its own leg's component. On a lossless bus
the six replicas see identical inputs and stay identical; when a frame is lost the replicas
that missed it differ slightly (``stale_legs`` in :meth:`AsUnit.state`). The neighbours'
exchange frames are not used (the errors of every leg are formed from the feedback directly, so
A-S has no one-period delay on the neighbour terms in the FD schedule, unlike fafs).

Per cycle (legs j = 1..6, cyclic; ``c_j = 1``, so ``eps``, ``e``, ``u``, ``r`` are those of the
paper's (9)-(13) with unity coupling, and the exchange published is ``(dq_i, dq_dot_i)``):

- (5), (9)-(13): ``dq_j``, ``eps_j``, ``e_j = dq_j + mu int(eps_j - eps_{j-1})``,
  ``u_j = q_dot_j^d + mu (eps_j - eps_{j-1}) + Lambda e_j`` (the reference velocity),
  ``r_j = u_j - q_dot_j``, ``u_dot_j`` analytically (the reference acceleration).
- pose ``x`` by forward kinematics of the six measured lengths (warm started), twist
  ``nu = J^-1 q_dot``, reference twist rate ``nu_r_dot = J^-1 (u_dot - J_dot nu)``.
- ``Y_c = Y(x, nu, nu_r_dot)`` (:mod:`hil.controllers.regressor`; exact for the emulator's
  model: ``Y theta_true`` is its inverse dynamics, gravity included).
- force: ``tau = Y_c theta_hat + K_r r + K_e (eps_j - eps_{j-1})``.

Sign conventions. The paper's A-S form ``- K_r r - K_e e*`` is written for errors taken as
measured minus reference (ref. [24]); in this codebase ``r`` is the paper's (13), reference
minus measured, so ``r_AS = -r`` and ``e*_j = -(eps_j - eps_{j-1})`` (the same synchronization
term that (18) carries as ``c^T K_eps (eps_i - eps_{i-1})``). A positive force extends a leg.

The adaptation law. ``Y theta_tilde`` cannot be computed (``theta`` is unknown); what the
printed law is, is Slotine and Li's composite adaptation with bounded-gain forgetting: a
tracking term and a *prediction error* ``Y_p theta_hat - tau_applied``, which equals
``Y_p theta_tilde`` because the plant's force is ``Y_p theta``. Ours:

- prediction error: a command sent in cycle m acts from SYNC m+1 to SYNC m+2, so over
  ``[t_{k-1}, t_k]`` the drives applied ``F_{k-1}``, the commands of cycle k-2 *as the bus
  carried them*: the node hands every leg's UNIT/COMMAND frame to the unit
  (``observe_command``), clipped at the drive limit as sent, and a drive whose command frame was
  lost held its previous one (zero before the first command). Using the bus's forces, not the
  replica's own computation of them, matters: a replica whose state has drifted from the
  others (a lost frame) would otherwise "explain" its own error away. The mean acceleration is
  ``a = (nu_k - nu_{k-1}) / dt`` from the measured twists, and
  ``Y_p = (Y(x_{k-1}, nu_{k-1}, a) + Y(x_k, nu_k, a)) / 2`` (trapezoid), so
  ``e_p = Y_p theta_hat - F_{k-1}`` (6 legs). Without a node (a unit driven by hand) the
  replica's own forces, clipped at the drive limit of its parameter file, stand in. No filter:
  the velocity resolution (10 um/s) gives an acceleration noise of ~1e-2 m/s^2 against
  gravity's 9.81 m/s^2. After a cycle with a leg's feedback missing (or one this unit
  skipped), the term waits three cycles: the differenced twist and the forces over the next
  intervals are not known until then.
- ``theta_hat_dot = P (k_track Y_c^T r - Y_p^T e_p)``: with ``r_AS = -r`` this is the printed
  ``-P Y^T [r_AS + Y theta_tilde]``; ``k_track`` (N s/m) weights the tracking error so that
  both terms are forces (the printed sum of m/s and N is not dimensionally consistent).
- ``d(P^-1)/dt = -lambda P^-1 + Y_p^T Y_p``, ``lambda = lambda_0 max(0, 1 - ||P|| / k_0)``,
  ``||P||`` the spectral norm: forgetting keeps adapting, and stops while ``||P||`` nears
  ``k_0`` (the gain bound; ``P(0) = p_0 I`` with ``p_0 < k_0``).
- ``P`` is a full 3 x 3 matrix: the paper calls it a "6 x 6 diagonal" matrix, which fits
  neither ``theta`` (3 parameters) nor the ``Y^T Y`` term of its own P^-1 law.
- The estimator runs on ``phi = theta / theta_hat(0)`` (each parameter relative to its initial
  value) so that ``P``, ``p_0`` and ``k_0`` have one unit (1 / (N^2 s)) and ``||P||`` means the
  same in every direction; ``theta_hat = theta_hat(0) * phi``.
- Discretization, after the force is computed: integrals by forward Euler;
  ``P^-1 <- (1 - lambda dt) P^-1 + dt Y_p^T Y_p`` first, then ``theta_hat`` with the new ``P``
  (the information form: ``dt P Y_p^T Y_p <= I``, so the step is stable for any ``p_0``).

Identifiability. With ``d_u = d_l`` (as on this platform) the static leg forces depend on
``theta`` only through ``m_p + 6 m_u`` and ``m_l - m_u``: the gravity columns of ``Y`` are rank 2
(the potential energy is ``-g . [(m_p + 6 m_u) p + d (m_l - m_u) sum n_i]``). The third
direction, ``(-6, 1, 1)``, is seen only through accelerations (inertia); the run's start (the
platform at rest while the trajectory moves at 0.5 m/s) and the trajectory's corners excite it.
README "Controller comparison" reports what that gives.

Defaults, and why:

- ``K_r = 2e5`` N s/m, ``K_e = 5e4`` N/m: Table 1. ``mu = Lambda = 10``: Table 1 gives them for
  the proposed controller only; A-S (ref. [24]) uses the same cross-coupling error, so the same.
- ``p_0 = 1e-4``, ``k_0 = 1e-3`` 1 / (N^2 s), ``lambda_0 = 0.5`` 1/s: with ``p_0 = 1e-4`` the
  gravity directions converge within tens of ms (their information grows by ~3e7 N^2 per s)
  while the weakly excited inertia direction keeps a gain of up to ``k_0``; ``lambda_0 = 0.5``
  1/s is a memory of about 2 s, two corners of the trajectory.
- ``k_track = 100`` N s/m: at the start ``r`` is about 0.5 m/s (the platform at rest, the
  trajectory moving) and ``k_track = 1e3`` throws the platform estimate to twice its true value
  within 2 ms before the prediction term pulls it back; 100 keeps the transient within
  1000 .. 1266 kg and ends at the same values (the prediction term dominates). The tracking
  term also integrates any steady ``r`` along the weakly excited direction, so it is kept small.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from hil.controllers.base import (
    NONNEGATIVE,
    ControllerStateError,
    Desired,
    Exchange,
    LegUnit,
    Measurement,
    build_config,
    choice,
    gain,
    text,
)
from hil.controllers.regressor import (
    ESTIMATE_KEYS,
    PARAMETER_LABELS,
    PlatformModel,
    RegressorTerms,
)
from hil.platform.errors import PlantError
from hil.platform.params import load_params

FloatArray = NDArray[np.float64]

NAME = "as"
ESTIMATE_LABELS = PARAMETER_LABELS
PREDICTION_HOLDOFF_CYCLES = 3
"""After a missing measurement the prediction term waits this many cycles (see ``_update``)."""
_NEXT = np.array([1, 2, 3, 4, 5, 0])  # leg j+1 (cyclic, as (9) wraps n -> 1)
_PREV = np.array([5, 0, 1, 2, 3, 4])  # leg j-1


@dataclasses.dataclass(frozen=True)
class AsConfig:
    """Gains of A-S control; defaults Table 1 where it has them (see the module docstring)."""

    K_r: float = gain(2.0e5, maximum=1e9)  # N s/m, feedback on r (Table 1)
    K_e: float = gain(5.0e4, maximum=1e9)  # N/m, synchronization feedback (Table 1)
    mu: float = gain(10.0, maximum=1e4)  # 1/s, coupling parameter of (10), (12)
    Lambda: float = gain(10.0, maximum=1e4)  # 1/s, of (12), (13)
    theta_p_0: float = gain(1000.0, maximum=1e6, minimum=1e-3)  # kg, theta_hat(0) (Section 4)
    theta_u_0: float = gain(40.0, maximum=1e5, minimum=1e-3)  # kg
    theta_l_0: float = gain(80.0, maximum=1e5, minimum=1e-3)  # kg
    # 1/(N^2 s): P(0) = p_0 I (on theta / theta_hat(0))
    p_0: float = gain(1.0e-4, maximum=1.0, minimum=1e-12)
    # 1/(N^2 s): bound of ||P|| in lambda = lambda_0 (1 - ||P||/k_0)
    k_0: float = gain(1.0e-3, maximum=1.0, minimum=1e-12)
    lambda_0: float = gain(0.5, maximum=1e3)  # 1/s, forgetting rate
    k_track: float = gain(100.0, NONNEGATIVE, maximum=1e6)  # N s/m, weight of r in the adaptation
    params_path: str = text("")  # the model's parameter file ("": the shipped platform)
    # "exact": Y with all three bodies; "platform_only": a model mismatch, Y without the leg
    # bodies (their columns zero: the legs' inertia and weight are left to K_r r and to m_p)
    model: str = choice("exact", "platform_only")

    @property
    def theta_0(self) -> FloatArray:
        return np.array([self.theta_p_0, self.theta_u_0, self.theta_l_0])

    @property
    def columns(self) -> FloatArray:
        """Weight of each column of ``Y`` in the law: 1 for the bodies the model has, 0 for
        those it leaves out (``model = "platform_only"``: the upper and lower leg parts)."""
        return np.array([1.0, 0.0, 0.0]) if self.model == "platform_only" else np.ones(3)


def parse_config(config: Mapping[str, object]) -> AsConfig:
    cfg = build_config(AsConfig, NAME, config)
    if cfg.p_0 >= cfg.k_0:
        from hil.controllers.base import ControllerConfigError

        raise ControllerConfigError(
            f"{NAME} config 'p_0': value {cfg.p_0!r} must be below k_0 = {cfg.k_0!r} "
            "(||P(0)|| < k_0 keeps the forgetting factor lambda >= 0)"
        )
    return cfg


class AsUnit(LegUnit):
    """One leg's replica of the centralized A-S law (see the module docstring)."""

    __slots__ = (
        "_cfg",
        "_cmd",
        "_cmd_given",
        "_d_eps",
        "_dq",
        "_e_pred",
        "_eps",
        "_force_limit_n",
        "_force_now",
        "_fresh",
        "_integral",
        "_lambda",
        "_model",
        "_nu",
        "_nu_prev",
        "_observed",
        "_p",
        "_p_inv",
        "_p_norm",
        "_phi",
        "_pose",
        "_q",
        "_q_dot",
        "_qd",
        "_qd_ddot",
        "_qd_dot",
        "_quiet",
        "_r",
        "_scale",
        "_seen",
        "_stale_legs",
        "_tau",
        "_tau_sent",
        "_terms",
        "_terms_prev",
        "_theta0",
        "_y_c",
    )

    controller_name = NAME
    needs_all_feedback = True

    def __init__(
        self,
        config: AsConfig,
        model: PlatformModel,
        leg_index: int,
        leg_count: int,
        period_s: float,
        force_limit_n: float = math.inf,
    ) -> None:
        if leg_count != 6:
            raise ControllerStateError(f"{NAME}: leg_count {leg_count} must be 6 (a hexapod)")
        super().__init__(leg_index, leg_count, period_s)
        self._cfg = dataclasses.replace(config)
        self._model = model  # this unit's own instance (make_units builds one per unit)
        self._force_limit_n = float(force_limit_n)  # the drives saturate the command there
        self._theta0 = config.theta_0
        # per unit of phi, the columns the model has (model mismatch: the leg bodies' are 0)
        self._scale = config.theta_0 * config.columns
        self._phi = np.ones(3)  # theta_hat / theta_hat(0)
        self._p = config.p_0 * np.eye(3)
        self._p_inv = np.eye(3) / config.p_0
        self._p_norm = config.p_0
        self._lambda = config.lambda_0
        self._integral = np.zeros(6)  # int (eps_j - eps_{j-1}) of (10), every leg
        self._pose = model.home_pose.copy()  # warm start of forward kinematics
        self._q = np.zeros(6)
        self._q_dot = np.zeros(6)
        self._qd = np.zeros(6)
        self._qd_dot = np.zeros(6)
        self._qd_ddot = np.zeros(6)
        self._seen = np.zeros(6, dtype=bool)  # a measurement of leg j ever received
        self._observed = np.zeros(6, dtype=bool)  # leg j's desired given this cycle
        self._fresh = np.zeros(6, dtype=bool)  # leg j's measurement of this cycle received
        self._quiet = 0  # cycles left without the prediction term
        self._stale_legs = 0
        # F_k, the force the drives apply over [t_k, t_k+1]: the command of cycle k-1 as the bus
        # carried it (observe_command), held where not seen; zero before the first command
        self._force_now = np.zeros(6)
        self._cmd = np.full(6, np.nan)  # commands of the previous cycle (NaN: not seen)
        self._cmd_given = False  # observe_command called this cycle (False: standalone use)
        self._tau_sent = np.zeros(6)  # this unit's own computed forces, clipped (standalone)
        self._terms_prev: RegressorTerms | None = None
        self._nu_prev = np.zeros(6)
        self._clear_cycle_values()

    def _clear_cycle_values(self) -> None:
        """This cycle's values, before the first cycle."""
        self._terms: RegressorTerms | None = None
        self._nu = np.zeros(6)
        self._y_c = np.zeros((6, 3))
        self._tau = np.zeros(6)
        self._r = np.zeros(6)
        self._dq = np.zeros(6)
        self._eps = np.zeros(6)
        self._d_eps = np.zeros(6)
        self._e_pred = 0.0

    # --- inputs ------------------------------------------------------------------------------
    def _observe_command(self, leg: int, force_n: float | None) -> None:
        self._cmd[leg - 1] = np.nan if force_n is None else force_n
        self._cmd_given = True

    def _observe(self, leg: int, measurement: Measurement | None, desired: Desired) -> None:
        j = leg - 1
        self._qd[j], self._qd_dot[j], self._qd_ddot[j] = desired
        self._observed[j] = True
        if measurement is not None:
            self._q[j], self._q_dot[j] = measurement
            self._fresh[j] = True
            self._seen[j] = True

    def _prepare(
        self,
        q_m: float,
        q_dot_m_s: float,
        qd_m: float,
        qd_dot_m_s: float,
        qd_ddot_m_s2: float,
    ) -> Exchange:
        i = self._leg_index
        self._observe_own(q_m, q_dot_m_s, qd_m, qd_dot_m_s, qd_ddot_m_s2)
        if not self._observed.all():
            missing = [j + 1 for j in range(6) if not self._observed[j]]
            raise ControllerStateError(
                f"leg {i + 1}: {NAME} needs every leg's values each cycle; observe() was not "
                f"called for legs {missing} before prepare()"
            )
        if not self._seen.all():
            missing = [j + 1 for j in range(6) if not self._seen[j]]
            raise ControllerStateError(
                f"leg {i + 1}: {NAME} has never received the feedback of legs {missing}"
            )
        dt = self._period_s
        stale = ~self._fresh
        if stale.any():  # hold the last measurement, extrapolated by its velocity
            self._q[stale] += self._q_dot[stale] * dt
            self._stale_legs += int(stale.sum())
        cfg = self._cfg
        mu, lam = cfg.mu, cfg.Lambda
        q, q_dot = self._q, self._q_dot
        dq = self._qd - q  # (5)
        dq_dot = self._qd_dot - q_dot
        eps = dq - dq[_NEXT]  # (9): eps_j = dq_j - dq_{j+1}
        d_eps = eps - eps[_PREV]  # eps_j - eps_{j-1}
        eps_dot = dq_dot - dq_dot[_NEXT]
        d_eps_dot = eps_dot - eps_dot[_PREV]
        e = dq + mu * self._integral  # (10)
        e_dot = dq_dot + mu * d_eps  # (11)
        u = self._qd_dot + mu * d_eps + lam * e  # (12): the reference velocity
        r = u - q_dot  # (13)
        u_dot = self._qd_ddot + mu * d_eps_dot + lam * e_dot  # the reference acceleration
        try:
            pose = self._model.forward_kinematics(
                q, self._pose, None if self._terms_prev is None else self._terms_prev.jacobian_inv
            )
            terms, nu = self._model.terms_from_leg_rates(pose, q_dot)
            nu_r_dot = terms.jacobian_inv @ (u_dot - terms.jdot_nu)
        except (PlantError, np.linalg.LinAlgError) as exc:
            raise ControllerStateError(
                f"leg {i + 1}: {NAME} cannot form the platform state from the leg lengths "
                f"{np.round(q, 6).tolist()} m: {exc}"
            ) from exc
        y_c = terms.regressor(nu_r_dot) * self._scale  # columns per unit of phi
        tau = y_c @ self._phi + cfg.K_r * r + cfg.K_e * d_eps
        self._pose = pose
        self._terms, self._nu, self._y_c = terms, nu, y_c
        self._tau, self._r, self._dq, self._eps, self._d_eps = tau, r, dq, eps, d_eps
        return Exchange(float(dq[i]), float(dq_dot[i]))

    def _observe_own(
        self, q_m: float, q_dot_m_s: float, qd_m: float, qd_dot_m_s: float, qd_ddot_m_s2: float
    ) -> None:
        i = self._leg_index
        self._q[i], self._q_dot[i] = q_m, q_dot_m_s
        self._qd[i], self._qd_dot[i], self._qd_ddot[i] = qd_m, qd_dot_m_s, qd_ddot_m_s2
        self._observed[i] = self._fresh[i] = self._seen[i] = True

    def _update(
        self, prev_c_dq: float, prev_c_dq_dot: float, next_c_dq: float, next_c_dq_dot: float
    ) -> float:
        # The neighbours' exchanges are not needed: every leg's errors come from the feedback.
        cfg = self._cfg
        dt = self._period_s
        terms = self._terms
        if terms is None:  # pragma: no cover - prepare() always sets it
            raise ControllerStateError(f"leg {self._leg_index + 1}: no pending cycle")
        # A leg missing this cycle, or a cycle this unit skipped (its own feedback lost): the
        # differenced twist or the applied forces of the next two intervals are not known.
        first = self._t_last_s == -math.inf
        periods = 1 if first else max(1, round((self._t_pending_s - self._t_last_s) / dt))
        consecutive = periods == 1
        if first or not (self._fresh.all() and consecutive):
            # first cycle: the intervals before it had the enable handshake's force 0 with the
            # holding brakes engaged (released one or two periods after enable, see
            # plant_emulator.drive_state): forces and motion there do not follow the model
            self._quiet = PREDICTION_HOLDOFF_CYCLES
        # the forces over [t_{k-1}, t_k] (F_{k-1}) and over [t_k, t_k+1] (F_k)
        force_prev = self._force_now
        if self._cmd_given:  # what the bus carried: held by a drive whose command was lost
            force_now = np.where(np.isnan(self._cmd), force_prev, self._cmd)
        else:  # standalone (no node): this replica's own forces of the previous cycle
            force_now = self._tau_sent
        # prediction error over [t_{k-1}, t_k]
        e_pred = np.zeros(6)
        y_p = np.zeros((6, 3))
        if self._terms_prev is not None and self._quiet == 0:
            a = (self._nu - self._nu_prev) / dt
            y_p = 0.5 * (self._terms_prev.regressor(a) + terms.regressor(a)) * self._scale
            e_pred = y_p @ self._phi - force_prev
        lam = cfg.lambda_0 * max(0.0, 1.0 - self._p_norm / cfg.k_0)
        p_inv = (1.0 - lam * dt) * self._p_inv + dt * (y_p.T @ y_p)
        p_inv = 0.5 * (p_inv + p_inv.T)
        p = np.linalg.inv(p_inv)
        self._phi = self._phi + dt * (p @ (cfg.k_track * (self._y_c.T @ self._r) - y_p.T @ e_pred))
        self._p_inv, self._p, self._lambda = p_inv, 0.5 * (p + p.T), lam
        self._p_norm = float(np.linalg.eigvalsh(self._p)[-1])  # spectral norm (P is SPD)
        self._e_pred = float(math.sqrt(float(e_pred @ e_pred) / 6.0))
        # (10), forward Euler after the force; over every period since the last cycle this
        # unit ran (one, unless its own feedback was lost), so that the six replicas' integrals
        # stay together (the other replicas ran the skipped cycle)
        self._integral += periods * dt * self._d_eps
        self._force_now = force_now
        self._tau_sent = np.clip(self._tau, -self._force_limit_n, self._force_limit_n)
        self._cmd[:] = np.nan
        self._cmd_given = False
        self._terms_prev, self._nu_prev = terms, self._nu
        self._quiet = max(0, self._quiet - 1)
        self._fresh[:] = False
        self._observed[:] = False
        return float(self._tau[self._leg_index])

    # --- logging -----------------------------------------------------------------------------
    @property
    def theta_hat(self) -> FloatArray:
        """The current estimate ``[m_p, m_u, m_l]`` (kg), a copy."""
        return self._theta0 * self._phi

    def _state(self) -> dict[str, float]:
        i = self._leg_index
        theta = self.theta_hat
        return {
            "c": 1.0,
            "dq": float(self._dq[i]),
            "eps": float(self._eps[i]),
            "r": float(self._r[i]),
            "tau_n": float(self._tau[i]),
            **{key: float(v) for key, v in zip(ESTIMATE_KEYS, theta, strict=True)},
            "P_norm": self._p_norm,
            "lambda": self._lambda,
            "prediction_error_rms_n": self._e_pred,
            "stale_legs": float(self._stale_legs),
        }


def make_units(config: Mapping[str, object], leg_count: int, period_s: float) -> list[LegUnit]:
    """Registry factory: six replicas, each with its own model instance and estimator."""
    cfg = parse_config(config)
    params = load_params(cfg.params_path or None)
    limit = params.drive.force_limit_n
    return [
        AsUnit(cfg, PlatformModel(params), i, leg_count, period_s, limit) for i in range(leg_count)
    ]
