"""The desired joint trajectory of a run, evaluated in blocks of cycles as the run reaches them.

A rig may run a trajectory for hours, so no participant tables it for the whole run: a
:class:`JointWindow` computes ``q^d, q_dot^d, q_ddot^d`` for a block of ``block_steps``
consecutive trajectory steps at once (:meth:`hil.node.joint_trajectory.JointTrajectory.evaluate`:
vectorised, bit-identical to one ``sample`` per step, so the frames on the wire are the same
as with a whole-run table) and keeps only the last ``KEEP_BLOCKS`` blocks. Step k is the time
``start_s + k * period_s``, exactly as
:meth:`hil.node.joint_trajectory.JointTrajectory.tabulate` has it.

A block of 128 steps costs about 0.45 ms in all (measured alone; more where another thread
shares the GIL), which a cycle of a 1 kHz loop cannot absorb on top of its own work. So it is
built in pieces of at most about 0.15 ms (the workspace samples; the leg kinematics 64 steps
at a time; the values as floats; the six legs' :class:`Desired` columns 32 steps at a time),
and the realtime masters call :meth:`ControllerNode.in_slack
<hil.node.controller_node.ControllerNode.in_slack>` once the cycle's commands are out, which runs
the next block's pieces as long as each one's last measured cost fits in the slack left;
there are ``block_steps`` cycles to do it in; the lock-step loops call it between two
cycles, with no limit. What is left of a block when its first step comes is built then (a
follower controller process, a loop without slack), counted in :attr:`JointWindow.on_demand`.

The stroke check of the whole run happens at start (:meth:`JointWindow.check_stroke`) without
keeping anything: every trajectory holds its last pose from ``settled_s`` on, so the check
stops one step past it.

:class:`TabledRows` gives the same interface over rows already in memory (tests, benches).
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from typing import overload

import numpy as np

from hil.controllers.base import Desired
from hil.node.joint_trajectory import JointTrajectory, check_stroke
from hil.node.trajectory import FloatArray, Sample

BLOCK_STEPS = 128
"""Trajectory steps per block (about 0.45 ms in all, in pieces)."""
KEEP_BLOCKS = 3
"""Blocks kept: the current one, the one computed ahead, one behind (a stop reads back)."""
CHECK_STEPS = 4096
"""Steps per chunk of the start-up stroke check (numpy only, nothing kept)."""
BUILD_ROWS = 32
"""Steps of the six legs' :class:`Desired` columns built per piece of slack work."""
KINEMATICS_STEPS = 64
"""Steps of the leg kinematics (``Kinematics.leg_rates_many``) per piece of slack work."""


class Block:
    """Steps ``start .. start + len(self) - 1``: one column of :class:`Desired` per leg."""

    __slots__ = ("columns", "start")

    def __init__(self, start: int, columns: tuple[tuple[Desired, ...], ...]) -> None:
        self.start = start
        self.columns = columns

    def __len__(self) -> int:
        return len(self.columns[0]) if self.columns else 0

    def column(self, leg: int) -> tuple[Desired, ...]:
        """Leg ``leg``'s (1-based) values of the block."""
        return self.columns[leg - 1]

    def row(self, step: int) -> tuple[Desired, ...]:
        """Step ``step``'s value for every leg."""
        i = step - self.start
        return tuple(col[i] for col in self.columns)


class DesiredRows(ABC):
    """Desired rows by trajectory step: ``len()`` steps, each a tuple of one :class:`Desired`
    per leg, handed out in blocks."""

    @abstractmethod
    def __len__(self) -> int:
        """Trajectory steps of the run."""

    @abstractmethod
    def block(self, step: int) -> Block:
        """The block holding ``step`` (0 <= step < len())."""

    _row: tuple[int, tuple[Desired, ...]] = (-1, ())  # the last row asked for

    def row(self, step: int) -> tuple[Desired, ...]:
        """Step ``step``'s row (one :class:`Desired` per leg; the last one is kept, as a
        ``needs_all_feedback`` node asks for it once per unit and cycle)."""
        last = self._row
        if last[0] == step:
            return last[1]
        got = self.block(step).row(step)
        self._row = (step, got)
        return got

    def column(self, leg: int) -> LegColumn:
        """Leg ``leg``'s desired values by step (what a leg unit's port holds)."""
        return LegColumn(self, leg)

    def prefetch(self, step: int, until: float = math.inf) -> bool:
        """Slack work: compute ahead (part of) the block after ``step``'s, as far as
        ``time.monotonic()`` stays before ``until``; True if something was computed."""
        return False

    def stats(self) -> dict[str, float | int]:
        """How the rows were computed (for a run's statistics)."""
        return {"steps": len(self)}


class TabledRows(DesiredRows):
    """Rows already in memory, as one block (tests, benches, short experiments)."""

    def __init__(self, rows: Sequence[Sequence[Desired]]) -> None:
        legs = len(rows[0]) if len(rows) else 0
        self._block = Block(0, tuple(tuple(row[i] for row in rows) for i in range(legs)))
        self._steps = len(rows)

    def __len__(self) -> int:
        return self._steps

    def block(self, step: int) -> Block:
        return self._block


def _new_desired(values: tuple[float, float, float]) -> Desired:
    return tuple.__new__(Desired, values)


class JointWindow(DesiredRows):
    """``steps`` trajectory steps of ``joint`` at ``period_s``, computed ``block_steps`` at a
    time; at most ``KEEP_BLOCKS`` blocks in memory (and one under construction).

    A block is built in pieces (:meth:`_pieces`): the workspace samples of its steps, the leg
    kinematics ``KINEMATICS_STEPS`` steps at a time, the values as floats per leg, the six
    :class:`Desired` columns ``BUILD_ROWS`` steps at a time. :meth:`prefetch` runs a piece
    only if its kind's last measured cost fits before ``until``; :meth:`block` runs what is
    left of a block at once when one of its steps is needed."""

    def __init__(
        self,
        joint: JointTrajectory,
        period_s: float,
        steps: int,
        *,
        block_steps: int = BLOCK_STEPS,
    ) -> None:
        if block_steps < 1:
            raise ValueError(f"joint window: block_steps {block_steps} must be >= 1")
        self.joint = joint
        self.start_s = float(joint.workspace.start_s)
        self.period_s = float(period_s)
        self.steps = int(steps)
        self.block_steps = int(block_steps)
        self._blocks: dict[int, Block] = {}  # block index -> block (insertion order: age)
        self._building: tuple[int, Iterator[str]] | None = None  # index, its pieces
        self._next_piece = ""  # the kind of the building block's next piece
        self.piece_s: dict[str, float] = {}  # the last cost of each kind of piece, s
        self.block_s = 0.0  # the last completed block's pieces in all, s
        self.computed = 0  # blocks completed
        self.on_demand = 0  # of which completed when one of their steps was needed

    def __len__(self) -> int:
        return self.steps

    @property
    def blocks_kept(self) -> int:
        """Complete blocks in memory (at most ``KEEP_BLOCKS``)."""
        return len(self._blocks)

    def times(self, steps: Sequence[int] | np.ndarray) -> FloatArray:
        """The times of trajectory steps (s): ``start_s + period_s * k``."""
        return self.start_s + self.period_s * np.asarray(steps)

    def evaluate(self, steps: Sequence[int] | np.ndarray) -> Sample:
        """``(q^d, q_dot^d, q_ddot^d)`` at the given steps, ``(N, 6)`` each (nothing kept)."""
        return self.joint.evaluate(self.times(steps))

    def check_stroke(self, stroke_m: tuple[float, float]) -> None:
        """Refuse a run whose desired length leaves the stroke at any step (names the leg, the
        time, the length and the limit). Memory: one chunk; time: up to the trajectory's
        hold (``settled_s``), whatever the run's length."""
        settled = self.joint.workspace.settled_s
        last = min(self.steps, math.ceil((settled - self.start_s) / self.period_s) + 2)
        for first in range(0, last, CHECK_STEPS):
            steps = np.arange(first, min(first + CHECK_STEPS, last))
            times = self.times(steps)
            check_stroke(self.joint.evaluate(times)[0], times, stroke_m)

    def block(self, step: int) -> Block:
        index = step // self.block_steps
        blk = self._blocks.get(index)
        if blk is None:
            self._begin(index)
            self._advance(math.inf)
            self.on_demand += 1
            blk = self._blocks[index]
        return blk

    def prefetch(self, step: int, until: float = math.inf) -> bool:
        index = step // self.block_steps + 1
        if index * self.block_steps >= self.steps or index in self._blocks:
            return False
        self._begin(index)
        return self._advance(until)

    def _begin(self, index: int) -> None:
        """Block ``index`` is the one under construction (a half-built other one is dropped)."""
        if self._building is None or self._building[0] != index:
            pieces = self._pieces(index)
            self._building = (index, pieces)
            self._next_piece = next(pieces)
            self.block_s = 0.0

    def _advance(self, until: float) -> bool:
        """Run the building block's pieces while each fits before ``until``."""
        building = self._building
        if building is None:
            return False
        pieces = building[1]
        monotonic, perf = time.monotonic, time.perf_counter
        worked = False
        while monotonic() + self.piece_s.get(self._next_piece, 0.0) < until:
            t = perf()
            kind = self._next_piece
            done = False
            try:
                self._next_piece = next(pieces)
            except StopIteration:
                done = True
            spent = perf() - t
            self.piece_s[kind] = spent
            self.block_s += spent
            worked = True
            if done:
                self._building = None
                break
        return worked

    def _pieces(self, index: int) -> Iterator[str]:
        """Build block ``index``; before each piece, yield its kind."""
        first = index * self.block_steps
        steps = np.arange(first, min(first + self.block_steps, self.steps))
        yield "samples"
        pose, rate, accel = self.joint.workspace.sample_many(self.times(steps))
        parts = []
        for a in range(0, len(steps), KINEMATICS_STEPS):
            yield "kinematics"
            b = a + KINEMATICS_STEPS
            parts.append(self.joint.kinematics.leg_rates_many(pose[a:b], rate[a:b], accel[a:b]))
        yield "values"
        q, q_dot, q_ddot = (np.concatenate([p[i] for p in parts]).T.tolist() for i in range(3))
        columns: list[list[Desired]] = [[] for _ in q]
        for a in range(0, len(steps), BUILD_ROWS):
            yield "columns"
            b = a + BUILD_ROWS
            for col, ql, qdl, qddl in zip(columns, q, q_dot, q_ddot, strict=True):
                col.extend(map(_new_desired, zip(ql[a:b], qdl[a:b], qddl[a:b], strict=True)))
        self._blocks[index] = Block(first, tuple(tuple(col) for col in columns))
        while len(self._blocks) > KEEP_BLOCKS:
            del self._blocks[next(iter(self._blocks))]  # the oldest computed
        self.computed += 1

    def stats(self) -> dict[str, float | int]:
        return {
            "steps": self.steps,
            "block_steps": self.block_steps,
            "blocks_computed": self.computed,
            "blocks_on_demand": self.on_demand,
            "last_block_us": round(self.block_s * 1e6, 1),
            **{f"last_{kind}_piece_us": round(t * 1e6, 1) for kind, t in self.piece_s.items()},
        }


class LegColumn(Sequence[Desired]):
    """One leg's desired values by trajectory step, read through the current block.

    The node's hot path reads ``block[step - start]`` itself and calls :meth:`at` only when
    the step leaves the block (the next block: computed ahead or now)."""

    __slots__ = ("_leg", "_rows", "block", "start")

    def __init__(self, rows: DesiredRows, leg: int) -> None:
        self._rows = rows
        self._leg = leg
        self.start = 0
        self.block: tuple[Desired, ...] = ()

    def __len__(self) -> int:
        return len(self._rows)

    def at(self, step: int) -> Desired | None:
        """Step ``step``'s desired value (None outside the trajectory)."""
        i = step - self.start
        if 0 <= i < len(self.block):
            return self.block[i]
        if not 0 <= step < len(self._rows):
            return None
        blk = self._rows.block(step)
        self.start, self.block = blk.start, blk.column(self._leg)
        return self.block[step - blk.start]

    @overload
    def __getitem__(self, index: int) -> Desired: ...

    @overload
    def __getitem__(self, index: slice) -> Sequence[Desired]: ...

    def __getitem__(self, index: int | slice) -> Desired | Sequence[Desired]:
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        got = self.at(index + len(self) if index < 0 else index)
        if got is None:
            raise IndexError(f"trajectory step {index} outside 0 .. {len(self) - 1}")
        return got

    def __iter__(self) -> Iterator[Desired]:
        for step in range(len(self)):
            yield self[step]
