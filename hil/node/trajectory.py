"""Desired trajectories: workspace pose P(t) and, through inverse kinematics, leg lengths q^d(t).

Workspace trajectories (``sample(t_s) -> (P, P_dot, P_ddot)``, each a new (6,) array, pose
``[X, Y, Z, alpha, beta, gamma]`` in m and rad, derivatives plain time derivatives):

- :func:`paper_trajectory`: the paper's eqs. (30)-(34), piecewise linear with corners at
  t = 1, 2, 3, 4, 5 s, held after 5 s;
- :class:`PiecewiseLinearTrajectory`: any piecewise-linear path through knots (also what a CSV
  file gives by default, :func:`load_csv_trajectory`);
- :class:`SampledTrajectory`: rows of P, P_dot, P_ddot, each linearly interpolated (what a CSV
  file gives with ``derivatives="finite_difference"``);
- :class:`HoldTrajectory`: one pose, at rest.

Open choices (documented where implemented):

- Corners of a piecewise-linear path: exact by default. Between corners ``P_ddot = 0``; *at* a
  corner the right-hand value is used (segment starting there); the Dirac impulses of the
  acceleration at the corners are dropped. So ``q_dot^d`` jumps and ``q_ddot^d`` is the smooth
  part only. Optionally ``blend_s > 0`` replaces each corner ``t_k`` (every knot but the first;
  the last one is the stop into the hold) by a blend over ``[t_k - blend_s/2, t_k + blend_s/2)``:
  ``"parabolic"`` (constant acceleration, ``P_ddot`` bounded by ``|dv| / blend_s`` but stepped)
  or ``"smoothstep"`` (velocity ``v0 + dv (3 s^2 - 2 s^3)``, acceleration continuous, peak
  ``1.5 |dv| / blend_s``). A blended path passes the corner at distance ``|dv| blend_s / 8``
  (parabolic) or ``3 |dv| blend_s / 32`` (smoothstep) and equals the exact path outside the
  blend windows.
- A time within ``TIME_EPS_S`` after/before a knot counts as *at* the knot, so that
  ``k * period_s`` lands on the corner's right-hand side despite rounding.
- After the last knot/row the last pose is held at rest; a time before the first is refused.

Joint space (:mod:`hil.node.joint_trajectory`): ``q^d`` is the leg *length* (m) from
``Kinematics.leg_rates``. ``JointTrajectory.sample`` costs about 0.1 ms (numpy kinematics), too
much for the 1 kHz cycle; :meth:`JointTrajectory.evaluate` computes many times at once
(:meth:`WorkspaceTrajectory.sample_many` and ``Kinematics.leg_rates_many``, bit-identical to
``sample`` row by row, about 2 us per row). A run evaluates its trajectory in blocks of cycles
as it reaches them (:class:`hil.node.joint_window.JointWindow`: memory independent of the run's
length); :meth:`JointTrajectory.tabulate` still precomputes a whole :class:`JointTable` (tests,
short experiments).
"""

from __future__ import annotations

import bisect
import csv
import math
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import HilError

FloatArray = NDArray[np.float64]
Sample = tuple[FloatArray, FloatArray, FloatArray]
BlendShape = Literal["parabolic", "smoothstep"]

TIME_EPS_S = 1e-9
"""Times this close to a knot are treated as at the knot (right-hand value)."""
CSV_COLUMNS = ("t", "X", "Y", "Z", "alpha", "beta", "gamma")
"""Header of a trajectory CSV file: time (s), position (m), fixed-axis angles (rad)."""

# Knots of the paper's eqs. (30)-(34): (t, X, Y, Z, alpha); beta = gamma = 0 (34).
_PAPER_KNOTS = (
    (0.0, 0.1, 0.1, 2.5, 0.0),
    (1.0, 0.1, 0.1, 3.0, 0.0),
    (2.0, 0.3, 0.1, 3.0, 0.025),
    (3.0, 0.3, 0.3, 3.0, 0.05),
    (4.0, 0.1, 0.3, 3.0, 0.075),
    (5.0, 0.1, 0.1, 3.0, 0.1),
)


class TrajectoryError(HilError, ValueError):
    """A trajectory's definition or a requested time is invalid (names value and limit)."""


class WorkspaceTrajectory(ABC):
    """Desired platform pose P(t) with its first two time derivatives."""

    @property
    @abstractmethod
    def start_s(self) -> float:
        """First time the trajectory is defined at."""

    @property
    @abstractmethod
    def end_s(self) -> float:
        """Time after which the pose is held constant."""

    @property
    def settled_s(self) -> float:
        """From this time on every sample is the same (the hold): ``end_s`` unless a blend
        reaches past it."""
        return self.end_s

    def sample(self, t_s: float) -> Sample:
        """``(P, P_dot, P_ddot)`` at ``t_s`` (new arrays; t before ``start_s`` is refused)."""
        self._check_time(t_s)
        return self._sample(max(float(t_s), self.start_s))

    def sample_many(self, times_s: ArrayLike) -> Sample:
        """``(P, P_dot, P_ddot)`` at each of ``times_s``, ``(N, 6)`` each: row k is
        ``sample(times_s[k])`` bit for bit (vectorised where the class can, else one
        :meth:`sample` per time)."""
        t = np.asarray(times_s, dtype=float).reshape(-1)
        if len(t) == 0:
            return np.zeros((0, 6)), np.zeros((0, 6)), np.zeros((0, 6))
        if not np.all(np.isfinite(t)):
            self._check_time(float(t[~np.isfinite(t)][0]))
        self._check_time(float(t.min()))
        return self._sample_many(np.maximum(t, self.start_s))

    def _check_time(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise TrajectoryError(f"time t_s = {t_s!r} must be finite")
        if t_s < self.start_s - TIME_EPS_S:
            raise TrajectoryError(
                f"time t_s = {t_s!r} s is before the trajectory's start {self.start_s!r} s"
            )

    @abstractmethod
    def _sample(self, t_s: float) -> Sample:
        """Compute the sample (``t_s`` already checked)."""

    def _sample_many(self, times_s: FloatArray) -> Sample:
        """Compute the samples (times checked and clamped to ``start_s``); a subclass may
        vectorise it, with the same floating-point operations as :meth:`_sample`."""
        rows = [self._sample(float(t)) for t in times_s]
        return tuple(np.array([r[i] for r in rows]).reshape(-1, 6) for i in range(3))  # type: ignore[return-value]


class HoldTrajectory(WorkspaceTrajectory):
    """One pose, held at rest from ``start_s`` on."""

    def __init__(self, pose: ArrayLike, start_s: float = 0.0) -> None:
        self._pose = _pose_array("pose", pose)
        self._start_s = _finite("start_s", start_s)

    @property
    def start_s(self) -> float:
        return self._start_s

    @property
    def end_s(self) -> float:
        return self._start_s

    def _sample(self, t_s: float) -> Sample:
        return self._pose.copy(), np.zeros(6), np.zeros(6)

    def _sample_many(self, times_s: FloatArray) -> Sample:
        n = len(times_s)
        return np.tile(self._pose, (n, 1)), np.zeros((n, 6)), np.zeros((n, 6))


class PiecewiseLinearTrajectory(WorkspaceTrajectory):
    """Straight segments between knots ``(times_s[k], poses[k])``; held after the last knot.

    Exact corners by default (see the module doc); ``blend_s > 0`` blends every corner
    ``t_1 .. t_{N-1}`` with ``blend_shape``. ``blend_s`` may not exceed the shortest segment
    (two blends would overlap).
    """

    def __init__(
        self,
        times_s: ArrayLike,
        poses: ArrayLike,
        *,
        blend_s: float = 0.0,
        blend_shape: BlendShape = "parabolic",
    ) -> None:
        t, p = _knots(times_s, poses)
        self._t = t
        self._t_list = [float(x) for x in t]
        self._p = p
        v = np.zeros_like(p)  # v[k]: velocity on [t_k, t_{k+1}); v[-1] = 0 (the hold)
        v[:-1] = np.diff(p, axis=0) / np.diff(t)[:, None]
        self._v = v
        self._blend_s = _finite("blend_s", blend_s)
        if self._blend_s < 0:
            raise TrajectoryError(f"blend_s: value {blend_s!r} is below the limit 0 (must be >= 0)")
        if len(t) > 1 and self._blend_s > 0:
            shortest = float(np.min(np.diff(t)))
            if self._blend_s > shortest:
                raise TrajectoryError(
                    f"blend_s: value {blend_s!r} exceeds the shortest segment {shortest!r} s"
                )
        if blend_shape not in ("parabolic", "smoothstep"):
            raise TrajectoryError(
                f"blend_shape: value {blend_shape!r} is not one of ('parabolic', 'smoothstep')"
            )
        self._blend_shape: BlendShape = blend_shape

    @property
    def start_s(self) -> float:
        return self._t_list[0]

    @property
    def end_s(self) -> float:
        return self._t_list[-1]

    @property
    def settled_s(self) -> float:
        return self._t_list[-1] + 0.5 * self._blend_s  # the stop's blend ends there

    @property
    def blend_s(self) -> float:
        return self._blend_s

    def _sample(self, t_s: float) -> Sample:
        t = self._t_list
        b = self._blend_s
        if b > 0.0:
            # Nearest corner k >= 1; inside its window [t_k - b/2, t_k + b/2) the blend applies.
            k = bisect.bisect_left(t, t_s)
            half = 0.5 * b
            for j in (k - 1, k):
                if 1 <= j < len(t) and t[j] - half - TIME_EPS_S <= t_s < t[j] + half - TIME_EPS_S:
                    return self._blend(j, t_s)
        # Segment j with t_j <= t < t_{j+1}; at a corner (within TIME_EPS_S) the right-hand one.
        j = bisect.bisect_right(t, t_s + TIME_EPS_S) - 1
        v = self._v[j]
        return self._p[j] + v * (t_s - t[j]), v.copy(), np.zeros(6)

    def _sample_many(self, times_s: FloatArray) -> Sample:
        """:meth:`_sample` for every time, elementwise in the same order of operations."""
        t, ts = self._t, times_s
        # segment j with t_j <= t < t_{j+1}; at a corner (within TIME_EPS_S) the right-hand one
        j = np.searchsorted(t, ts + TIME_EPS_S, side="right") - 1
        v = self._v[j]
        pose = self._p[j] + v * (ts - t[j])[:, None]
        rate = v.copy()
        accel = np.zeros((len(ts), 6))
        b = self._blend_s
        if b > 0.0 and len(t) > 1:
            half = 0.5 * b
            k = np.searchsorted(t, ts, side="left")
            corner = np.full(len(ts), -1)
            for cand in (k - 1, k):  # the first window that holds t, as _sample() tries them
                c = np.clip(cand, 0, len(t) - 1)
                tc = t[c]
                inside = (
                    (cand >= 1)
                    & (cand < len(t))
                    & (corner < 0)
                    & (tc - half - TIME_EPS_S <= ts)
                    & (ts < tc + half - TIME_EPS_S)
                )
                corner[inside] = c[inside]
            rows = np.flatnonzero(corner >= 0)
            if len(rows):
                pose[rows], rate[rows], accel[rows] = self._blend_many(corner[rows], ts[rows])
        return pose, rate, accel

    def _blend_many(self, k: NDArray[np.intp], ts: FloatArray) -> Sample:
        """:meth:`_blend` for corners ``k`` at times ``ts`` (elementwise, same operations)."""
        b = self._blend_s
        v0, v1 = self._v[k - 1], self._v[k]
        dv = v1 - v0
        tau = np.minimum(np.maximum(ts - (self._t[k] - 0.5 * b), 0.0), b)
        p_start = self._p[k] - v0 * (0.5 * b)
        if self._blend_shape == "parabolic":
            return (
                p_start + v0 * tau[:, None] + dv * (0.5 * tau * tau / b)[:, None],
                v0 + dv * (tau / b)[:, None],
                dv / b,
            )
        s = tau / b
        s2 = s * s
        return (
            p_start + v0 * tau[:, None] + dv * (b * (s2 * s - 0.5 * s2 * s2))[:, None],
            v0 + dv * (3.0 * s2 - 2.0 * s2 * s)[:, None],
            dv * (6.0 * (s - s2) / b)[:, None],
        )

    def _blend(self, k: int, t_s: float) -> Sample:
        b = self._blend_s
        v0, v1 = self._v[k - 1], self._v[k]
        dv = v1 - v0
        tau = min(max(t_s - (self._t_list[k] - 0.5 * b), 0.0), b)
        p_start = self._p[k] - v0 * (0.5 * b)  # where the incoming segment enters the window
        if self._blend_shape == "parabolic":
            # Constant acceleration dv / b over the window.
            return p_start + v0 * tau + dv * (0.5 * tau * tau / b), v0 + dv * (tau / b), dv / b
        s = tau / b  # smoothstep: v = v0 + dv (3 s^2 - 2 s^3)
        s2 = s * s
        return (
            p_start + v0 * tau + dv * (b * (s2 * s - 0.5 * s2 * s2)),
            v0 + dv * (3.0 * s2 - 2.0 * s2 * s),
            dv * (6.0 * (s - s2) / b),
        )


class SampledTrajectory(WorkspaceTrajectory):
    """Rows of pose, rate and acceleration at ``times_s``, each linearly interpolated.

    Between rows ``P_dot`` is then *not* the exact derivative of the interpolated ``P`` (each is
    interpolated on its own); after the last row the last pose is held at rest.
    """

    def __init__(
        self, times_s: ArrayLike, poses: ArrayLike, rates: ArrayLike, accels: ArrayLike
    ) -> None:
        t, p = _knots(times_s, poses)
        self._t = t
        self._t_list = [float(x) for x in t]
        self._p = p
        self._pd = _rows("rates", rates, len(t))
        self._pdd = _rows("accels", accels, len(t))

    @classmethod
    def from_finite_differences(cls, times_s: ArrayLike, poses: ArrayLike) -> SampledTrajectory:
        """Rates and accelerations by second-order finite differences (``numpy.gradient``)."""
        t, p = _knots(times_s, poses)
        if len(t) < 3:
            raise TrajectoryError(
                f"finite differences need at least 3 rows, got {len(t)} (use 'piecewise')"
            )
        pd = np.gradient(p, t, axis=0, edge_order=2)
        pdd = np.gradient(pd, t, axis=0, edge_order=2)
        return cls(t, p, pd, pdd)

    @property
    def start_s(self) -> float:
        return self._t_list[0]

    @property
    def end_s(self) -> float:
        return self._t_list[-1]

    def _sample_many(self, times_s: FloatArray) -> Sample:
        t, ts = self._t, times_s
        n = len(ts)
        pose, rate, accel = np.tile(self._p[-1], (n, 1)), np.zeros((n, 6)), np.zeros((n, 6))
        rows = np.flatnonzero(ts < t[-1] - TIME_EPS_S)  # the others hold the last pose
        if len(rows):
            tr = ts[rows]
            j = np.searchsorted(t, tr + TIME_EPS_S, side="right") - 1
            w = ((tr - t[j]) / (t[j + 1] - t[j]))[:, None]
            for out, a in ((pose, self._p), (rate, self._pd), (accel, self._pdd)):
                out[rows] = a[j] + w * (a[j + 1] - a[j])
        return pose, rate, accel

    def _sample(self, t_s: float) -> Sample:
        t = self._t_list
        if t_s >= t[-1] - TIME_EPS_S:
            return self._p[-1].copy(), np.zeros(6), np.zeros(6)
        j = bisect.bisect_right(t, t_s + TIME_EPS_S) - 1
        w = (t_s - t[j]) / (t[j + 1] - t[j])
        return (
            self._p[j] + w * (self._p[j + 1] - self._p[j]),
            self._pd[j] + w * (self._pd[j + 1] - self._pd[j]),
            self._pdd[j] + w * (self._pdd[j + 1] - self._pdd[j]),
        )


def paper_trajectory(
    *, blend_s: float = 0.0, blend_shape: BlendShape = "parabolic"
) -> PiecewiseLinearTrajectory:
    """The paper's workspace trajectory, eqs. (30)-(34); exact corners unless ``blend_s > 0``."""
    times = [k[0] for k in _PAPER_KNOTS]
    poses = [[x, y, z, a, 0.0, 0.0] for _, x, y, z, a in _PAPER_KNOTS]  # beta = gamma = 0 (34)
    return PiecewiseLinearTrajectory(times, poses, blend_s=blend_s, blend_shape=blend_shape)


MAX_CSV_BYTES = 64 << 20
"""Largest trajectory CSV read (64 MiB: about a million rows)."""


def load_csv_trajectory(
    path: str | Path,
    *,
    derivatives: Literal["piecewise", "finite_difference"] = "piecewise",
    blend_s: float = 0.0,
    blend_shape: BlendShape = "parabolic",
) -> WorkspaceTrajectory:
    """A trajectory from a CSV file with header ``t,X,Y,Z,alpha,beta,gamma`` (s, m, rad).

    Lines starting with ``#`` are comments. ``derivatives="piecewise"`` (default): the rows are
    knots of a piecewise-linear path with its exact derivatives (corner handling and
    ``blend_s`` as :class:`PiecewiseLinearTrajectory`). ``"finite_difference"``: the rows are
    samples of a smooth path; rates and accelerations by second-order finite differences, all
    three linearly interpolated between rows (:class:`SampledTrajectory`; ``blend_s`` must be 0).
    """
    from hil.config_file import read_text

    p = Path(path)
    text = read_text(p, "trajectory file", error=TrajectoryError, max_bytes=MAX_CSV_BYTES)
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    lines = [(n, line) for n, line in lines if not line.lstrip().startswith("#")]
    if not lines:
        raise TrajectoryError(f"trajectory file '{p}': empty (header {','.join(CSV_COLUMNS)})")
    rows = list(csv.reader(line for _, line in lines))
    header = tuple(c.strip() for c in rows[0])
    if header != CSV_COLUMNS:
        raise TrajectoryError(
            f"trajectory file '{p}' line {lines[0][0]}: header {','.join(header)!r} "
            f"must be {','.join(CSV_COLUMNS)!r}"
        )
    data: list[list[float]] = []
    for (line_no, _), row in zip(lines[1:], rows[1:], strict=True):
        if len(row) != len(CSV_COLUMNS):
            raise TrajectoryError(
                f"trajectory file '{p}' line {line_no}: {len(row)} columns, expected "
                f"{len(CSV_COLUMNS)}"
            )
        values = []
        for name, cell in zip(CSV_COLUMNS, row, strict=True):
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise TrajectoryError(
                    f"trajectory file '{p}' line {line_no}: column {name} = {cell.strip()!r} "
                    "is not a finite number"
                )
            values.append(value)
        data.append(values)
    if not data:
        raise TrajectoryError(f"trajectory file '{p}': no data rows after the header")
    arr = np.array(data)
    try:
        if derivatives == "piecewise":
            return PiecewiseLinearTrajectory(
                arr[:, 0], arr[:, 1:], blend_s=blend_s, blend_shape=blend_shape
            )
        if derivatives == "finite_difference":
            if blend_s != 0.0:
                raise TrajectoryError(
                    f"blend_s: value {blend_s!r} must be 0 with finite differences"
                )
            return SampledTrajectory.from_finite_differences(arr[:, 0], arr[:, 1:])
    except TrajectoryError as exc:
        raise TrajectoryError(f"trajectory file '{p}': {exc}") from None
    raise TrajectoryError(
        f"derivatives: value {derivatives!r} is not one of ('piecewise', 'finite_difference')"
    )


# --- helpers --------------------------------------------------------------------------------------
def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TrajectoryError(f"{name}: value {value!r} must be a finite number")
    return float(value)


def _pose_array(name: str, pose: ArrayLike) -> FloatArray:
    arr = np.array(pose, dtype=float)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise TrajectoryError(
            f"{name}: value {np.asarray(pose).tolist()!r} must be 6 finite numbers "
            "[X, Y, Z, alpha, beta, gamma]"
        )
    return arr


def _knots(times_s: ArrayLike, poses: ArrayLike) -> tuple[FloatArray, FloatArray]:
    t = np.array(times_s, dtype=float).reshape(-1)
    p = np.array(poses, dtype=float)
    if len(t) == 0 or p.shape != (len(t), 6):
        raise TrajectoryError(
            f"poses: shape {p.shape} must be ({len(t)}, 6) for {len(t)} times (at least one)"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise TrajectoryError("times_s and poses must be finite")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise TrajectoryError(
            f"times_s must increase strictly: t[{k + 1}] = {t[k + 1]!r} s "
            f"follows t[{k}] = {t[k]!r} s"
        )
    return t, p


def _rows(name: str, values: ArrayLike, n: int) -> FloatArray:
    arr = np.array(values, dtype=float)
    if arr.shape != (n, 6) or not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{name}: shape {arr.shape} must be ({n}, 6), all finite")
    return arr


def _frozen(a: ArrayLike) -> FloatArray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr
