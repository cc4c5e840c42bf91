"""Trajectories: the paper's eqs. (30)-(34) by hand, derivatives by finite differences, IK."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.node.joint_trajectory import JointTrajectory
from hil.node.trajectory import (
    HoldTrajectory,
    PiecewiseLinearTrajectory,
    SampledTrajectory,
    TrajectoryError,
    WorkspaceTrajectory,
    load_csv_trajectory,
    paper_trajectory,
)
from hil.platform.kinematics import Kinematics
from hil.platform.params import PlatformParams

CORNERS_S = (1.0, 2.0, 3.0, 4.0, 5.0)


@pytest.fixture()
def kin(params: PlatformParams) -> Kinematics:
    return Kinematics(params.base_joints_m, params.top_joints_m)


# (30)-(34) evaluated by hand: t -> [X, Y, Z, alpha, beta, gamma]
HAND: dict[float, list[float]] = {
    0.0: [0.1, 0.1, 0.5 * 0.0 + 2.5, 0.0, 0, 0],
    0.5: [0.1, 0.1, 0.5 * 0.5 + 2.5, 0.0, 0, 0],  # Z = 2.75
    1.0: [0.1, 0.1, 3.0, 0.0, 0, 0],
    1.5: [0.2 * 1.5 - 0.1, 0.1, 3.0, 0.025 * 1.5 - 0.025, 0, 0],  # X = 0.2, alpha = 0.0125
    2.5: [0.3, 0.2 * 2.5 - 0.3, 3.0, 0.025 * 2.5 - 0.025, 0, 0],  # Y = 0.2, alpha = 0.0375
    3.5: [-0.2 * 3.5 + 0.9, 0.3, 3.0, 0.025 * 3.5 - 0.025, 0, 0],  # X = 0.2, alpha = 0.0625
    4.5: [0.1, -0.2 * 4.5 + 1.1, 3.0, 0.025 * 4.5 - 0.025, 0, 0],  # Y = 0.2, alpha = 0.0875
    5.5: [0.1, 0.1, 3.0, 0.1, 0, 0],
}
# Slopes of (30)-(34), right-hand value at a corner: t -> [X', Y', Z', alpha', 0, 0]
HAND_RATE: dict[float, list[float]] = {
    0.0: [0, 0, 0.5, 0, 0, 0],
    0.5: [0, 0, 0.5, 0, 0, 0],
    1.0: [0.2, 0, 0, 0.025, 0, 0],
    1.5: [0.2, 0, 0, 0.025, 0, 0],
    2.5: [0, 0.2, 0, 0.025, 0, 0],
    3.5: [-0.2, 0, 0, 0.025, 0, 0],
    4.5: [0, -0.2, 0, 0.025, 0, 0],
    5.0: [0, 0, 0, 0, 0, 0],
    5.5: [0, 0, 0, 0, 0, 0],
}


def test_paper_trajectory_values_by_hand() -> None:
    traj = paper_trajectory()
    for t, pose in HAND.items():
        p, _, p_ddot = traj.sample(t)
        np.testing.assert_allclose(p, pose, rtol=0, atol=1e-15, err_msg=f"t = {t}")
        np.testing.assert_array_equal(p_ddot, 0.0)  # impulses at the corners dropped
    for t, rate in HAND_RATE.items():
        np.testing.assert_allclose(traj.sample(t)[1], rate, rtol=0, atol=1e-15, err_msg=f"t = {t}")


def test_corner_uses_right_hand_value_despite_rounding() -> None:
    traj = paper_trajectory()
    t = 1000 * 0.001 - 1e-13  # a control instant that rounds just below the corner
    np.testing.assert_allclose(traj.sample(t)[1], HAND_RATE[1.0], atol=1e-15)


def _away_from_corners(h: float) -> np.ndarray:
    ts = np.linspace(0.05, 6.0, 120)
    return np.array([t for t in ts if min(abs(t - c) for c in CORNERS_S) > 3 * h])


def test_rates_against_finite_differences() -> None:
    traj = paper_trajectory()
    h = 1e-4
    for t in _away_from_corners(h):
        fd = (traj.sample(t + h)[0] - traj.sample(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(traj.sample(t)[1], fd, rtol=0, atol=1e-10)


def test_joint_trajectory_is_inverse_kinematics(kin: Kinematics) -> None:
    joint = JointTrajectory(paper_trajectory(), kin)
    h = 1e-4
    for t in _away_from_corners(h):
        q, q_dot, q_ddot = joint.sample(t)
        np.testing.assert_allclose(q, kin.inverse(paper_trajectory().sample(t)[0]), rtol=1e-15)
        qp, qm = (
            kin.inverse(joint.workspace.sample(t + h)[0]),
            kin.inverse(joint.workspace.sample(t - h)[0]),
        )
        np.testing.assert_allclose(q_dot, (qp - qm) / (2 * h), rtol=0, atol=1e-9)
        np.testing.assert_allclose(q_ddot, (qp - 2 * q + qm) / h**2, rtol=0, atol=2e-5)
    # The paper's legs stay within about 3.409 .. 4.114 m (shared reference, derived).
    table = joint.tabulate(0.01, 6.0)
    assert 3.40 < table.q_m.min() < 3.41 and 4.11 < table.q_m.max() < 4.12
    assert np.all(table.q_m > 0)  # Assumption 2: q^d never zero


def test_joint_table_rows_equal_live_samples(kin: Kinematics) -> None:
    joint = JointTrajectory(paper_trajectory(), kin)
    table = joint.tabulate(0.001, 2.0)
    assert len(table) == 2001
    for k in (0, 1, 500, 999, 1000, 1001, 2000):
        live = joint.sample(k * 0.001)
        for got, want in zip(table.at(k), live, strict=True):
            np.testing.assert_array_equal(got, want)
        desired = table.desired(k)
        assert [d.q_m for d in desired] == live[0].tolist()
        assert [d.q_dot_m_s for d in desired] == live[1].tolist()
        assert [d.q_ddot_m_s2 for d in desired] == live[2].tolist()
    assert table.index(1.0004) == 1000
    with pytest.raises(TrajectoryError, match="outside the table"):
        table.sample(2.1)
    with pytest.raises(ValueError, match="read-only"):
        table.q_m[0, 0] = 1.0


def test_stroke_check(kin: Kinematics) -> None:
    joint = JointTrajectory(paper_trajectory(), kin)
    with pytest.raises(TrajectoryError, match=r"leg \d at t = .* outside the stroke limit 4.0 m"):
        joint.tabulate(0.01, 6.0, stroke_m=(2.9, 4.0))


# --- blends ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", ["parabolic", "smoothstep"])
def test_blend_is_continuous_bounded_and_consistent(shape: str) -> None:
    b = 0.2
    exact = paper_trajectory()
    blended = paper_trajectory(blend_s=b, blend_shape=shape)  # type: ignore[arg-type]
    # Outside the windows: the exact path.
    for t in (0.0, 0.5, 1.5, 2.5, 3.5, 4.5, 5.5):
        for got, want in zip(blended.sample(t), exact.sample(t), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    h = 1e-5
    peak = 1.0 if shape == "parabolic" else 1.5
    for c in CORNERS_S:
        dv = exact.sample(c)[1] - exact.sample(c - 0.5)[1]
        # P and P_dot continuous at both window edges.
        for edge in (c - b / 2, c + b / 2):
            lo, hi = blended.sample(edge - h), blended.sample(edge + h)
            jump_bound = 2 * h * peak * np.abs(dv).max() / b + 1e-12
            np.testing.assert_allclose(hi[0] - lo[0], 2 * h * lo[1], rtol=0, atol=h * jump_bound)
            np.testing.assert_allclose(lo[1], hi[1], rtol=0, atol=jump_bound)
        # Inside: derivatives match finite differences; acceleration bounded by peak |dv| / b.
        for t in np.linspace(c - 0.45 * b, c + 0.45 * b, 7):
            _, p_dot, p_ddot = blended.sample(t)
            fd1 = (blended.sample(t + h)[0] - blended.sample(t - h)[0]) / (2 * h)
            fd2 = (blended.sample(t + h)[1] - blended.sample(t - h)[1]) / (2 * h)
            np.testing.assert_allclose(p_dot, fd1, atol=1e-8)
            np.testing.assert_allclose(p_ddot, fd2, atol=1e-6)
            assert np.all(np.abs(p_ddot) <= peak * np.abs(dv) / b + 1e-12)
        # The blend cuts the corner by |dv| b / 8.
        np.testing.assert_allclose(
            np.abs(blended.sample(c)[0] - exact.sample(c)[0]),
            np.abs(dv) * b / 8 if shape == "parabolic" else np.abs(dv) * b * 3 / 32,
            atol=1e-12,
        )


def test_smoothstep_acceleration_is_continuous() -> None:
    traj = paper_trajectory(blend_s=0.2, blend_shape="smoothstep")
    for edge in (0.9, 1.1, 4.9, 5.1):
        np.testing.assert_allclose(
            traj.sample(edge - 1e-7)[2], traj.sample(edge + 1e-7)[2], atol=1e-5
        )


def test_blend_limits() -> None:
    with pytest.raises(TrajectoryError, match=r"exceeds the shortest segment 1\.0 s"):
        paper_trajectory(blend_s=1.5)
    with pytest.raises(TrajectoryError, match="below the limit 0"):
        paper_trajectory(blend_s=-0.1)


# --- CSV, hold, sampled ---------------------------------------------------------------------------
def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "traj.csv"
    path.write_text(text, encoding="utf-8")
    return path


PAPER_CSV = """# the paper's knots, eqs. (30)-(34)
t,X,Y,Z,alpha,beta,gamma
0,0.1,0.1,2.5,0,0,0
1,0.1,0.1,3.0,0,0,0
2,0.3,0.1,3.0,0.025,0,0
3,0.3,0.3,3.0,0.05,0,0
4,0.1,0.3,3.0,0.075,0,0
5,0.1,0.1,3.0,0.1,0,0
"""


def test_csv_piecewise_equals_paper(tmp_path: Path) -> None:
    traj = load_csv_trajectory(_write(tmp_path, PAPER_CSV))
    for t in np.linspace(0, 6, 61):
        for got, want in zip(traj.sample(t), paper_trajectory().sample(t), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_csv_finite_differences_on_a_smooth_path(tmp_path: Path) -> None:
    ts = np.linspace(0.0, 3.0, 301)
    rows = "\n".join(f"{t:.17g},{0.1 * np.sin(t):.17g},0,3.0,{0.05 * t * t:.17g},0,0" for t in ts)
    traj = load_csv_trajectory(
        _write(tmp_path, "t,X,Y,Z,alpha,beta,gamma\n" + rows), derivatives="finite_difference"
    )
    assert isinstance(traj, SampledTrajectory)
    for t in (0.0, 0.555, 1.5, 2.999):
        p, p_dot, p_ddot = traj.sample(t)
        assert p[0] == pytest.approx(0.1 * np.sin(t), abs=2e-6)
        assert p_dot[0] == pytest.approx(0.1 * np.cos(t), abs=1e-4)
        assert p_dot[3] == pytest.approx(0.1 * t, abs=1e-4)
        assert p_ddot[3] == pytest.approx(0.1, abs=1e-6)
    np.testing.assert_array_equal(traj.sample(10.0)[1], 0.0)  # held after the last row


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("t,X,Y,Z,a,beta,gamma\n0,0,0,3,0,0,0\n", "header"),
        ("t,X,Y,Z,alpha,beta,gamma\n0,0,0,3,0,0\n", "line 2: 6 columns"),
        ("t,X,Y,Z,alpha,beta,gamma\n0,0,x,3,0,0,0\n", "line 2: column Y = 'x'"),
        ("t,X,Y,Z,alpha,beta,gamma\n0,0,0,3,0,0,0\n0,0,0,3,0,0,0\n", "increase strictly"),
        ("t,X,Y,Z,alpha,beta,gamma\n", "no data rows"),
    ],
)
def test_csv_refused(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(TrajectoryError, match=match):
        load_csv_trajectory(_write(tmp_path, text))


def test_hold_and_time_checks() -> None:
    pose = [0.0, 0.0, 2.0, 0.0, 0.0, 0.0]
    hold = HoldTrajectory(pose)
    p, p_dot, p_ddot = hold.sample(3.0)
    np.testing.assert_array_equal(p, pose)
    np.testing.assert_array_equal(p_dot, 0.0)
    np.testing.assert_array_equal(p_ddot, 0.0)
    p[2] = 99.0  # a returned array is a copy
    assert hold.sample(3.0)[0][2] == 2.0
    with pytest.raises(TrajectoryError, match="before the trajectory's start"):
        paper_trajectory().sample(-0.1)
    with pytest.raises(TrajectoryError, match="finite"):
        paper_trajectory().sample(float("nan"))
    with pytest.raises(TrajectoryError, match="6 finite numbers"):
        HoldTrajectory([0.0, 0.0, 2.0])
    single = PiecewiseLinearTrajectory([0.0], [pose])
    np.testing.assert_array_equal(single.sample(1.0)[0], pose)


# --- many times at once: bit for bit what one sample per time gives -------------------------------
def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float).view(np.uint64)


def _assert_same_bits(got: np.ndarray, want: np.ndarray, what: str) -> None:
    assert got.shape == want.shape, what
    differ = np.argwhere(_bits(got) != _bits(want))
    assert differ.size == 0, f"{what}: first differing element {differ[0].tolist()}"


class _Wavy(PiecewiseLinearTrajectory):
    """A subclass with its own _sample: sample_many falls back to one sample per time."""

    def _sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p, v, a = super()._sample(t_s)
        return p + 0.01 * np.sin(7.0 * t_s), v + 0.07 * np.cos(7.0 * t_s), a

    _sample_many = WorkspaceTrajectory._sample_many  # the default: a loop over _sample


def _six_dof_knots() -> tuple[list[float], list[list[float]]]:
    times = [0.0, 0.3, 0.7, 1.2, 1.5]
    poses = [
        [0.1, 0.1, 2.9, 0.0, 0.0, 0.0],
        [0.15, 0.08, 3.0, 0.03, -0.02, 0.01],
        [0.05, 0.14, 2.95, -0.02, 0.03, -0.04],
        [0.12, 0.1, 3.05, 0.01, 0.0, 0.05],
        [0.1, 0.1, 2.9, 0.0, 0.0, 0.0],
    ]
    return times, poses


def _trajectories(tmp_path: Path) -> dict[str, object]:
    times, poses = _six_dof_knots()
    rng = np.random.default_rng(5)
    t_rows = np.linspace(0.0, 1.4, 29)
    rows = np.column_stack(
        [0.1 + 0.03 * np.sin(3 * t_rows), 0.1 + 0.02 * t_rows, 2.9 + 0.1 * np.cos(2 * t_rows)]
        + [0.02 * np.sin((k + 1) * t_rows) for k in range(3)]
    )
    csv = tmp_path / "smooth.csv"
    csv.write_text(
        "t,X,Y,Z,alpha,beta,gamma\n"
        + "".join(
            ",".join(repr(float(x)) for x in (t, *r)) + "\n"
            for t, r in zip(t_rows, rows, strict=True)
        )
    )
    return {
        "paper": paper_trajectory(),
        "paper parabolic blend": paper_trajectory(blend_s=0.05),
        "six-dof smoothstep": PiecewiseLinearTrajectory(
            times, poses, blend_s=0.2, blend_shape="smoothstep"
        ),
        "six-dof parabolic": PiecewiseLinearTrajectory(times, poses, blend_s=0.3),
        "sampled rows": SampledTrajectory(
            t_rows, rows, rng.normal(0, 0.1, rows.shape), rng.normal(0, 1.0, rows.shape)
        ),
        "csv finite differences": load_csv_trajectory(csv, derivatives="finite_difference"),
        "one row": SampledTrajectory([0.2], [rows[0]], [rows[0] * 0], [rows[0] * 0]),
        "hold": HoldTrajectory(rows[3]),
        "single knot": PiecewiseLinearTrajectory([0.0], [poses[1]]),
        "subclass (loop)": _Wavy(times, poses, blend_s=0.1),
    }


def _grid(traj: object) -> np.ndarray:
    """Every 1 kHz and 250 Hz step past the hold, the knots, times a hair either side."""
    start = traj.start_s  # type: ignore[attr-defined]
    end = traj.settled_s  # type: ignore[attr-defined]
    steps = start + 0.001 * np.arange(round((end - start) / 0.001) + 300)
    coarse = start + 0.004 * np.arange(round((end - start) / 0.004) + 10)
    knots = np.array([start, end, *(getattr(traj, "_t", []))])
    near = np.concatenate([knots + d for d in (-2e-9, -1e-9, -5e-10, 0.0, 5e-10, 1e-9, 2e-9)])
    return np.concatenate([steps, coarse, near[near >= start - 1e-9]])


def test_sample_many_is_sample_bit_for_bit(tmp_path: Path, kin: Kinematics) -> None:
    """Row k of sample_many / evaluate equals sample(t_k) in every bit, for every kind of
    trajectory, at corners, in blend windows, at the hold: what keeps the lock-step frames
    identical now that a run evaluates its trajectory in blocks."""
    for name, traj in _trajectories(tmp_path).items():
        times = _grid(traj)
        many = traj.sample_many(times)  # type: ignore[attr-defined]
        one = [traj.sample(float(t)) for t in times]  # type: ignore[attr-defined]
        for i, what in enumerate(("P", "P_dot", "P_ddot")):
            _assert_same_bits(many[i], np.array([s[i] for s in one]), f"{name}: {what}")
        joint = JointTrajectory(traj, kin)  # type: ignore[arg-type]
        q_many = joint.evaluate(times[::7])
        q_one = [joint.sample(float(t)) for t in times[::7]]
        for i, what in enumerate(("q", "q_dot", "q_ddot")):
            _assert_same_bits(q_many[i], np.array([s[i] for s in q_one]), f"{name}: {what}")


def test_leg_rates_many_is_leg_rates_bit_for_bit(kin: Kinematics) -> None:
    rng = np.random.default_rng(11)
    n = 3000
    poses = np.column_stack(
        [rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(2.6, 3.2, n), rng.uniform(-0.4, 0.4, (n, 3))]
    )
    rates, accels = rng.normal(0, 0.4, (n, 6)), rng.normal(0, 3.0, (n, 6))
    for size in (1, 2, 5, 128, n):  # the stacked BLAS calls do not depend on the batch size
        many = kin.leg_rates_many(poses[:size], rates[:size], accels[:size])
        one = [kin.leg_rates(poses[k], rates[k], accels[k]) for k in range(size)]
        for i, what in enumerate(("length", "rate", "acceleration")):
            _assert_same_bits(many[i], np.array([s[i] for s in one]), f"{size}: {what}")


def test_sample_many_refuses_what_sample_refuses() -> None:
    traj = paper_trajectory()
    with pytest.raises(TrajectoryError, match="before the trajectory's start"):
        traj.sample_many([0.0, 0.5, -0.1])
    with pytest.raises(TrajectoryError, match="finite"):
        traj.sample_many([0.0, float("nan")])
    empty = traj.sample_many([])
    assert [a.shape for a in empty] == [(0, 6)] * 3
    # within TIME_EPS_S before the start counts as the start, as sample() has it
    _assert_same_bits(traj.sample_many([-5e-10])[0], traj.sample(-5e-10)[0][None], "clamped")


def test_settled_is_where_the_hold_begins() -> None:
    assert paper_trajectory().settled_s == 5.0
    assert paper_trajectory(blend_s=0.05).settled_s == pytest.approx(5.025)
    traj = paper_trajectory(blend_s=0.05)
    after = traj.sample_many(traj.settled_s + np.array([0.0, 0.1, 100.0, 3600.0]))
    for rows in after:  # one sample from then on
        assert np.all(rows == rows[0])
    before = traj.sample(traj.settled_s - 0.002)
    assert not np.array_equal(before[1], after[1][0])  # still moving just before
