"""The desired joint trajectory of a run, evaluated in blocks of cycles as the run reaches them.

A rig may run a trajectory for hours, so no participant tables it for the whole run: a
:class:`JointWindow` computes ``q^d, q_dot^d, q_ddot^d`` for a block of ``block_steps``
consecutive trajectory steps at once (:meth:`hil.trajectory.JointTrajectory.evaluate`:
vectorised, bit-identical to one ``sample`` per step, so the frames on the wire are the same
as with a whole-run table) and keeps only the last ``KEEP_BLOCKS`` blocks. Step k is the time
``start_s + k * period_s``, exactly as :meth:`hil.trajectory.JointTrajectory.tabulate` has it.

A block costs about 0.4 ms for 128 steps (the ``Desired`` rows of six legs included), which a
cycle of a 1 kHz loop cannot absorb on top of its own work: the realtime masters call
:meth:`ControllerNode.in_slack <hil.controller_node.ControllerNode.in_slack>` once the cycle's
commands are out, which computes the next block ahead when the slack left allows it; a block
not ready when its first step comes is computed then (lock-step, a follower process, a loop
without slack), counted in :attr:`JointWindow.on_demand`.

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
"""Trajectory steps computed at once (about 0.4 ms)."""
KEEP_BLOCKS = 3
"""Blocks kept: the current one, the one computed ahead, one behind (a stop reads back)."""
CHECK_STEPS = 4096
"""Steps per chunk of the start-up stroke check (numpy only, nothing kept)."""


class Block:
    """Rows ``start .. start + len(rows) - 1``: per step one :class:`Desired` per leg."""

    __slots__ = ("_columns", "rows", "start")

    def __init__(self, start: int, rows: tuple[tuple[Desired, ...], ...]) -> None:
        self.start = start
        self.rows = rows
        self._columns: dict[int, tuple[Desired, ...]] = {}

    def column(self, leg: int) -> tuple[Desired, ...]:
        """Leg ``leg``'s (1-based) rows of the block (built once)."""
        col = self._columns.get(leg)
        if col is None:
            col = self._columns[leg] = tuple(row[leg - 1] for row in self.rows)
        return col


class DesiredRows(ABC):
    """Desired rows by trajectory step: ``len()`` steps, each a tuple of one :class:`Desired`
    per leg, handed out in blocks."""

    @abstractmethod
    def __len__(self) -> int:
        """Trajectory steps of the run."""

    @abstractmethod
    def block(self, step: int) -> Block:
        """The block holding ``step`` (0 <= step < len())."""

    def row(self, step: int) -> tuple[Desired, ...]:
        """Step ``step``'s row (one :class:`Desired` per leg)."""
        blk = self.block(step)
        return blk.rows[step - blk.start]

    def column(self, leg: int) -> LegColumn:
        """Leg ``leg``'s desired values by step (what a leg unit's port holds)."""
        return LegColumn(self, leg)

    def prefetch(self, step: int, until: float = math.inf) -> bool:
        """Compute ahead the block after ``step``'s, if ``time.monotonic()`` plus its cost
        stays before ``until``; True if a block was computed."""
        return False

    def stats(self) -> dict[str, float | int]:
        """How the rows were computed (for a run's statistics)."""
        return {"steps": len(self)}


class TabledRows(DesiredRows):
    """Rows already in memory, as one block (tests, benches, short experiments)."""

    def __init__(self, rows: Sequence[Sequence[Desired]]) -> None:
        self._block = Block(0, tuple(tuple(row) for row in rows))

    def __len__(self) -> int:
        return len(self._block.rows)

    def block(self, step: int) -> Block:
        return self._block


class JointWindow(DesiredRows):
    """``steps`` trajectory steps of ``joint`` at ``period_s``, computed ``block_steps`` at a
    time; at most ``KEEP_BLOCKS`` blocks in memory."""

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
        self.computed = 0  # blocks computed
        self.on_demand = 0  # of which when their first step was needed (not ahead)
        self.cost_s = 0.0  # the last block's computation time

    def __len__(self) -> int:
        return self.steps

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
            blk = self._compute(index)
            self.on_demand += 1
        return blk

    def prefetch(self, step: int, until: float = math.inf) -> bool:
        index = step // self.block_steps + 1
        if index * self.block_steps >= self.steps or index in self._blocks:
            return False
        if time.monotonic() + self.cost_s >= until:
            return False
        self._compute(index)
        return True

    def _compute(self, index: int) -> Block:
        t = time.perf_counter()
        first = index * self.block_steps
        steps = np.arange(first, min(first + self.block_steps, self.steps))
        q, q_dot, q_ddot = self.evaluate(steps)
        rows = tuple(
            tuple(Desired(*leg) for leg in zip(qk, qdk, qddk, strict=True))
            for qk, qdk, qddk in zip(q.tolist(), q_dot.tolist(), q_ddot.tolist(), strict=True)
        )
        blk = Block(first, rows)
        self._blocks[index] = blk
        while len(self._blocks) > KEEP_BLOCKS:
            del self._blocks[next(iter(self._blocks))]  # the oldest computed
        self.computed += 1
        self.cost_s = time.perf_counter() - t
        return blk

    def stats(self) -> dict[str, float | int]:
        return {
            "steps": self.steps,
            "block_steps": self.block_steps,
            "blocks_computed": self.computed,
            "blocks_on_demand": self.on_demand,
            "last_block_ms": round(self.cost_s * 1e3, 3),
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
