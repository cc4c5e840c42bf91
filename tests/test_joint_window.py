"""The run's joint trajectory in blocks: the same values as a whole-run table, bounded memory,
the slack prefetch, the start-up stroke check."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hil.controllers.base import Desired
from hil.node.joint_trajectory import JointTrajectory
from hil.node.joint_window import KEEP_BLOCKS, JointWindow, TabledRows
from hil.node.trajectory import HoldTrajectory, TrajectoryError, paper_trajectory
from hil.platform.kinematics import Kinematics
from hil.platform.params import PlatformParams


@pytest.fixture()
def joint(params: PlatformParams) -> JointTrajectory:
    kin = Kinematics(params.base_joints_m, params.top_joints_m)
    return JointTrajectory(paper_trajectory(blend_s=0.05), kin)


def _as_desired(table_row: tuple[np.ndarray, ...]) -> tuple[Desired, ...]:
    q, q_dot, q_ddot = (a.tolist() for a in table_row)
    return tuple(Desired(*leg) for leg in zip(q, q_dot, q_ddot, strict=True))


@pytest.mark.parametrize("block_steps", [7, 128])
def test_window_rows_equal_the_whole_run_table(joint: JointTrajectory, block_steps: int) -> None:
    """Every step, read the way the node reads it (one column per leg, block by block), is
    the table's row in every bit (the frames depend on these floats)."""
    period, end = 0.001, 5.2
    table = joint.tabulate(period, end)
    steps = joint.step_count(period, end)
    window = JointWindow(joint, period, steps, block_steps=block_steps)
    assert len(window) == len(table) == steps
    columns = [window.column(leg) for leg in range(1, 7)]
    for k in range(steps):
        want = _as_desired(table.at(k))
        got = tuple(col.at(k) for col in columns)
        assert got == want, k
        assert all(type(d) is Desired for d in got)
        assert window.blocks_kept <= KEEP_BLOCKS
    assert [c.at(steps) for c in columns] == [None] * 6  # past the trajectory
    assert window.row(steps - 1) == _as_desired(table.at(steps - 1))
    assert window.row(3) == _as_desired(table.at(3))  # an old block again: recomputed
    assert window.computed == math.ceil(steps / block_steps) + 1


def test_prefetch_builds_the_next_block_in_pieces_that_fit(joint: JointTrajectory) -> None:
    """Slack work runs a piece only if its kind's last cost fits before ``until``; what is
    left of a block is built when one of its steps is needed (counted)."""
    window = JointWindow(joint, 0.001, 1000, block_steps=100)
    column = window.column(1)
    assert column.at(0) is not None and window.on_demand == 1  # block 0, when needed
    assert set(window.piece_s) == {"samples", "kinematics", "values", "columns"}
    assert not window.prefetch(0, until=time.monotonic() - 1.0)  # no slack left: nothing
    assert window.prefetch(0)  # all the slack needed: block 1 at once
    assert window.blocks_kept == 2 and window.on_demand == 1
    assert column.at(150) == window.row(150)[0] and window.on_demand == 1  # it was ready
    window.piece_s["values"] = 1e9  # as if that piece cost more than any slack
    assert window.prefetch(150, until=time.monotonic() + 10.0)  # samples, kinematics: done
    assert window.blocks_kept == 2  # block 2 not complete: its values did not fit
    assert window.column(2).at(250) == window.row(250)[1]
    assert window.on_demand == 2 and window.blocks_kept == 3  # completed when needed
    assert not window.prefetch(999)  # nothing after the last block
    stats = window.stats()
    assert stats["blocks_computed"] == 3 and stats["blocks_on_demand"] == 2
    assert stats["last_block_us"] > 0 and stats["last_columns_piece_us"] > 0


def test_stroke_check_covers_the_run_up_to_the_hold(
    joint: JointTrajectory, params: PlatformParams
) -> None:
    hour = JointWindow(joint, 0.001, joint.step_count(0.001, 3600.0))
    hour.check_stroke((params.stroke_min_m, params.stroke_max_m))  # the paper's run is fine
    with pytest.raises(TrajectoryError, match=r"leg \d at t = .* outside the stroke limit 4.0 m"):
        hour.check_stroke((2.9, 4.0))
    assert hour.computed == 0  # nothing kept
    kin = Kinematics(params.base_joints_m, params.top_joints_m)
    low = JointTrajectory(HoldTrajectory([0.1, 0.1, 1.0, 0.0, 0.0, 0.0]), kin)
    with pytest.raises(TrajectoryError, match=r"outside the stroke limit"):
        JointWindow(low, 0.001, 10**7).check_stroke((params.stroke_min_m, params.stroke_max_m))


def test_leg_column_reads_like_a_sequence(joint: JointTrajectory) -> None:
    window = JointWindow(joint, 0.01, 50, block_steps=16)
    column = window.column(4)
    assert len(column) == 50
    assert column[-1] == column[49] == window.row(49)[3]
    assert column[10:13] == [window.row(k)[3] for k in (10, 11, 12)]
    assert len(list(column)) == 50
    with pytest.raises(IndexError, match=r"outside 0 \.\. 49"):
        column[50]


def test_tabled_rows_give_the_same_interface() -> None:
    rows = [tuple(Desired(3.5 + k, 0.1 * leg, 0.0) for leg in range(6)) for k in range(5)]
    tabled = TabledRows(rows)
    assert len(tabled) == 5 and tabled.row(2) == rows[2]
    assert tabled.column(3).at(4) == rows[4][2] and tabled.column(3).at(5) is None
    assert not tabled.prefetch(0)
    assert len(TabledRows([])) == 0 and TabledRows([]).column(1).at(0) is None
