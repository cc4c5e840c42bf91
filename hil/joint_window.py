"""The desired joint trajectory of a run, evaluated in blocks of cycles as the run reaches them.

A rig may run a trajectory for hours, so no participant tables it for the whole run: a
:class:`JointWindow` computes ``q^d, q_dot^d, q_ddot^d`` for a block of ``block_steps``
consecutive trajectory steps at once (:meth:`hil.trajectory.JointTrajectory.evaluate`:
vectorised, bit-identical to one ``sample`` per step, so the frames on the wire are the same
as with a whole-run table) and keeps only the last ``KEEP_BLOCKS`` blocks. Step k is the time
``start_s + k * period_s``, exactly as :meth:`hil.trajectory.JointTrajectory.tabulate` has it.

A block of 128 steps costs about 0.3 ms of numpy (the values) and 0.15 ms for the six legs'
:class:`Desired` columns, which a cycle of a 1 kHz loop cannot absorb on top of its own work.
So the realtime masters call :meth:`ControllerNode.in_slack
<hil.controller_node.ControllerNode.in_slack>` once the cycle's commands are out, which
builds the next block ahead in pieces that fit the slack left (the values in one piece, then
the columns ``BUILD_ROWS`` steps at a time, each piece only if its last measured cost fits);
there are ``block_steps`` cycles to do it in. A block not complete when its first step comes
is completed then (lock-step, a follower process, a loop without slack), counted in
:attr:`JointWindow.on_demand`.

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
from hil.trajectory import FloatArray, JointTrajectory, Sample, check_stroke

BLOCK_STEPS = 128
"""Trajectory steps computed at once (about 0.45 ms in all)."""
KEEP_BLOCKS = 3
"""Blocks kept: the current one, the one computed ahead, one behind (a stop reads back)."""
CHECK_STEPS = 4096
"""Steps per chunk of the start-up stroke check (numpy only, nothing kept)."""
BUILD_ROWS = 32
"""Steps of the six legs' :class:`Desired` columns built per piece of slack work."""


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


class _Building:
    """A block under construction in slack: its values as floats per leg, and the
    :class:`Desired` columns built so far (``done`` steps of each)."""

    __slots__ = ("columns", "done", "index", "spent_s", "start", "values")

    def __init__(self, index: int, start: int, values: list[tuple[list[float], ...]]) -> None:
        self.index = index
        self.start = start
        self.values = values  # per leg: (q, q_dot, q_ddot) lists
        self.columns: list[list[Desired]] = [[] for _ in values]
        self.done = 0
        self.spent_s = 0.0  # time spent building its columns so far

    @property
    def size(self) -> int:
        return len(self.values[0][0]) if self.values else 0

    def build(self, rows: int) -> None:
        """``rows`` more steps of every leg's column."""
        a, b = self.done, min(self.done + rows, self.size)
        for col, (q, q_dot, q_ddot) in zip(self.columns, self.values, strict=True):
            col.extend(map(_new_desired, zip(q[a:b], q_dot[a:b], q_ddot[a:b], strict=True)))
        self.done = b

    def finish(self) -> Block:
        self.build(self.size)
        return Block(self.start, tuple(tuple(col) for col in self.columns))


def _new_desired(values: tuple[float, float, float]) -> Desired:
    return tuple.__new__(Desired, values)


class JointWindow(DesiredRows):
    """``steps`` trajectory steps of ``joint`` at ``period_s``, computed ``block_steps`` at a
    time; at most ``KEEP_BLOCKS`` blocks in memory (and one under construction)."""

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
        self._building: _Building | None = None
        self.computed = 0  # blocks completed
        self.on_demand = 0  # of which (partly) when their first step was needed, not ahead
        self.evaluate_s = 0.0  # the last block's numpy part (the values), s
        self.chunk_s = 0.0  # the last piece of BUILD_ROWS steps of Desired columns built, s
        self.columns_s = 0.0  # the last completed block's Desired columns in all, s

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
            building = self._building
            if building is None or building.index != index:
                building = self._start(index)
            blk = self._finish(building)
            self.on_demand += 1
        return blk

    def prefetch(self, step: int, until: float = math.inf) -> bool:
        index = step // self.block_steps + 1
        if index * self.block_steps >= self.steps or index in self._blocks:
            return False
        monotonic = time.monotonic
        building = self._building
        if building is None or building.index != index:
            if monotonic() + self.evaluate_s >= until:
                return False
            self._start(index)
            return True
        worked = False
        while monotonic() + self.chunk_s < until:
            t = time.perf_counter()
            building.build(BUILD_ROWS)
            self.chunk_s = time.perf_counter() - t
            building.spent_s += self.chunk_s
            worked = True
            if building.done >= building.size:
                self._finish(building)
                break
        return worked

    def _start(self, index: int) -> _Building:
        """The numpy part of block ``index``: its values, as floats per leg."""
        t = time.perf_counter()
        first = index * self.block_steps
        steps = np.arange(first, min(first + self.block_steps, self.steps))
        q, q_dot, q_ddot = self.evaluate(steps)
        values = list(zip(q.T.tolist(), q_dot.T.tolist(), q_ddot.T.tolist(), strict=True))
        self._building = _Building(index, first, values)  # type: ignore[arg-type]
        self.evaluate_s = time.perf_counter() - t
        return self._building

    def _finish(self, building: _Building) -> Block:
        t = time.perf_counter()
        blk = building.finish()
        self.columns_s = building.spent_s + time.perf_counter() - t
        self._blocks[building.index] = blk
        while len(self._blocks) > KEEP_BLOCKS:
            del self._blocks[next(iter(self._blocks))]  # the oldest computed
        if self._building is building:
            self._building = None
        self.computed += 1
        return blk

    def stats(self) -> dict[str, float | int]:
        return {
            "steps": self.steps,
            "block_steps": self.block_steps,
            "blocks_computed": self.computed,
            "blocks_on_demand": self.on_demand,
            "last_values_us": round(self.evaluate_s * 1e6, 1),
            "last_columns_us": round(self.columns_s * 1e6, 1),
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
