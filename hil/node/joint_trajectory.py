"""Desired leg lengths from a workspace trajectory: :class:`JointTrajectory` (``q^d`` is the
leg *length* in m, from ``Kinematics.leg_rates``), the stroke check, and :class:`JointTable`, a
joint trajectory precomputed at the control period (tests, short experiments; a run evaluates
its trajectory in blocks, :class:`hil.node.joint_window.JointWindow`). The workspace side is
:mod:`hil.node.trajectory`."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from hil.controllers.base import Desired
from hil.node.trajectory import (
    FloatArray,
    Sample,
    TrajectoryError,
    WorkspaceTrajectory,
    _finite,
    _frozen,
)
from hil.platform.kinematics import Kinematics


class JointTrajectory:
    """Desired leg lengths q^d (m) and their derivatives from a workspace trajectory."""

    def __init__(self, workspace: WorkspaceTrajectory, kinematics: Kinematics) -> None:
        self._workspace = workspace
        self._kinematics = kinematics

    @property
    def workspace(self) -> WorkspaceTrajectory:
        return self._workspace

    @property
    def kinematics(self) -> Kinematics:
        return self._kinematics

    def sample(self, t_s: float) -> Sample:
        """``(q^d, q_dot^d, q_ddot^d)`` (6,) each, by ``Kinematics.leg_rates`` (about 0.1 ms)."""
        pose, rate, accel = self._workspace.sample(t_s)
        q, q_dot, q_ddot = self._kinematics.leg_rates(pose, rate, accel)
        return q.copy(), q_dot.copy(), q_ddot.copy()

    def evaluate(self, times_s: ArrayLike) -> Sample:
        """``(q^d, q_dot^d, q_ddot^d)`` at each time, ``(N, 6)`` each; row k is
        ``sample(times_s[k])`` bit for bit (``Kinematics.leg_rates_many``), about 2 us a row."""
        pose, rate, accel = self._workspace.sample_many(times_s)
        return self._kinematics.leg_rates_many(pose, rate, accel)

    def step_count(self, period_s: float, end_s: float) -> int:
        """Steps ``start_s + k period_s`` for ``k = 0 .. round(...)`` up to ``end_s``."""
        period = _finite("period_s", period_s)
        if period <= 0:
            raise TrajectoryError(f"period_s: value {period_s!r} must be > 0")
        start = self._workspace.start_s
        end = _finite("end_s", end_s)
        if end < start:
            raise TrajectoryError(f"end_s: value {end_s!r} is before the start {start!r} s")
        return math.floor((end - start) / period + 1e-9) + 1

    def tabulate(
        self,
        period_s: float,
        end_s: float,
        *,
        stroke_m: tuple[float, float] | None = None,
    ) -> JointTable:
        """Precompute samples at ``start_s + k period_s`` for ``k = 0 .. round(...)``, to ``end_s``.

        With ``stroke_m = (min, max)`` a desired length outside the stroke is refused, naming
        the leg, the time, the length and the limit.
        """
        period = _finite("period_s", period_s)
        start = self._workspace.start_s
        n = self.step_count(period_s, end_s)
        times: FloatArray = start + period * np.arange(n, dtype=float)
        q, q_dot, q_ddot = self.evaluate(times)
        if stroke_m is not None:
            check_stroke(q, times, stroke_m)
        return JointTable(start, period, q, q_dot, q_ddot)


def check_stroke(q_m: FloatArray, times_s: FloatArray, stroke_m: tuple[float, float]) -> None:
    """Refuse desired lengths ``q_m`` (rows at ``times_s``) outside the stroke ``(min, max)``,
    naming the leg, the time, the length and the limit."""
    lo, hi = stroke_m
    for bound, bad in ((lo, q_m < lo), (hi, q_m > hi)):
        if bad.any():
            k, leg = (int(x) for x in np.argwhere(bad)[0])
            raise TrajectoryError(
                f"desired length of leg {leg + 1} at t = {times_s[k]:.6g} s is "
                f"{q_m[k, leg]:.6f} m, outside the stroke limit {bound} m"
            )


class JointTable:
    """Joint trajectory precomputed at the control period: row k is time ``start + k period``.

    Arrays are read-only. :meth:`desired` gives row k as one :class:`Desired` per leg, built once
    at construction so that a control cycle only indexes a tuple.
    """

    def __init__(
        self,
        start_s: float,
        period_s: float,
        q_m: FloatArray,
        q_dot_m_s: FloatArray,
        q_ddot_m_s2: FloatArray,
    ) -> None:
        self.start_s = float(start_s)
        self.period_s = float(period_s)
        self.q_m = _frozen(q_m)
        self.q_dot_m_s = _frozen(q_dot_m_s)
        self.q_ddot_m_s2 = _frozen(q_ddot_m_s2)
        self.times_s = _frozen(self.start_s + self.period_s * np.arange(len(self.q_m)))
        self._desired = tuple(
            tuple(Desired(*leg) for leg in zip(qk, qdk, qddk, strict=True))
            for qk, qdk, qddk in zip(
                self.q_m.tolist(), self.q_dot_m_s.tolist(), self.q_ddot_m_s2.tolist(), strict=True
            )
        )

    def __len__(self) -> int:
        return len(self._desired)

    def index(self, t_s: float) -> int:
        """Row nearest to ``t_s`` (refused outside the table)."""
        k = round((t_s - self.start_s) / self.period_s) if math.isfinite(t_s) else -1
        if not 0 <= k < len(self._desired):
            raise TrajectoryError(
                f"time t_s = {t_s!r} s outside the table {self.start_s!r} .. "
                f"{float(self.times_s[-1])!r} s"
            )
        return k

    def at(self, k: int) -> Sample:
        """Row k: ``(q^d, q_dot^d, q_ddot^d)`` as read-only (6,) views."""
        return self.q_m[k], self.q_dot_m_s[k], self.q_ddot_m_s2[k]

    def sample(self, t_s: float) -> Sample:
        """The row nearest to ``t_s``."""
        return self.at(self.index(t_s))

    def desired(self, k: int) -> tuple[Desired, ...]:
        """Row k as one :class:`Desired` per leg."""
        return self._desired[k]
