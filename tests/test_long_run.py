"""A long run holds what a short one holds: the memory of a lock-step run does not grow with its
length (objects kept, traced by tracemalloc, not RSS), and the bounded run log and tap."""

from __future__ import annotations

import gc
import sys
import tracemalloc
from collections import Counter
from types import FrameType
from typing import Any

import can
import numpy as np
import pytest

from hil.runs.lockstep import FrameDropper, LoopConfig, RunResult, run_lockstep

SHORT_S = 6.0
LONG_S = 3600.0  # an hour of trajectory; the run is stopped after MARKS[-1] cycles
MARKS = (1000, 1000 + 20 * 128)  # 20 blocks of the joint window apart: the same phase
UPFRONT_BOUND_B = 256 * 1024  # what an hour may hold more than 6 s, up front
GROWTH_BOUND_B = 64 * 1024  # what 2560 cycles may add (25 bytes a cycle)
LOG_ROWS = 500  # the run log and the tap capped early, so that they are flat too


class _StopError(Exception):
    """Ends the run at the last mark."""


def _traced(duration_s: float, marks: tuple[int, ...]) -> list[int]:
    """The memory held by the run (every allocation since before its set-up, still alive) at
    each mark cycle; the run is stopped at the last one."""
    held: list[int] = []

    def progress(k: int) -> None:
        if k in marks:
            gc.collect()
            held.append(tracemalloc.get_traced_memory()[0])
            if len(held) == len(marks):
                raise _StopError

    gc.collect()
    tracemalloc.start(1)
    try:
        with pytest.raises(_StopError):
            cfg = LoopConfig(duration_s=duration_s, log_max_rows=LOG_ROWS)
            run_lockstep(cfg, progress=progress)
    finally:
        tracemalloc.stop()
    return held


def test_memory_of_a_long_lock_step_run_does_not_grow_with_its_length() -> None:
    """An hour's run holds at cycle 1000 what a 6 s run holds (nothing tabled for the whole
    run: before, the joint table alone was ~1 KB a cycle), and from cycle 1000 to 3560 it
    keeps nothing per cycle (before, the desired rows, the tap's payloads and the run log
    grew every cycle)."""
    run_lockstep(LoopConfig(duration_s=0.05))  # imports, compiled kernels, caches: untraced
    short = _traced(SHORT_S, MARKS[:1])
    long = _traced(LONG_S, MARKS)
    assert long[0] - short[0] < UPFRONT_BOUND_B, (short, long)
    assert long[1] - long[0] < GROWTH_BOUND_B, long


WINDOW = 128  # cycles: one block of the joint window, so both windows hold the same work
EVENTS_BOUND = 0.002  # measured: the two windows differ by 0.04 % (60 of 157 000 calls)


def _events(marks: tuple[int, ...]) -> list[Counter[str]]:
    """The interpreter's events while the run is in cycles ``m .. m + WINDOW`` of each mark,
    in the loop's thread: Python calls and returns (``sys.setprofile``), calls into C, and the
    lines executed (``sys.settrace``, every frame of the loop's stack included). Counts, not
    time: the same on a loaded machine."""
    got: list[Counter[str]] = []
    now: Counter[str] = Counter()

    def profile(frame: FrameType, event: str, arg: Any) -> None:
        now[event] += 1

    def trace(frame: FrameType, event: str, arg: Any) -> Any:
        now["line" if event == "line" else "traced_" + event] += 1
        return trace

    def stack(tracer: Any) -> None:
        frame = sys._getframe(2)
        while frame is not None:
            frame.f_trace = tracer
            frame = frame.f_back

    def progress(k: int) -> None:
        nonlocal now
        if k in marks:
            now = Counter()
            stack(trace)
            sys.settrace(trace)
            sys.setprofile(profile)
        elif k - WINDOW in marks:
            sys.setprofile(None)
            sys.settrace(None)
            stack(None)
            got.append(now)
            if len(got) == len(marks):
                raise _StopError

    tracer, profiler = sys.gettrace(), sys.getprofile()
    try:
        with pytest.raises(_StopError):
            run_lockstep(LoopConfig(duration_s=LONG_S, log_max_rows=LOG_ROWS), progress=progress)
    finally:
        sys.settrace(tracer)
        sys.setprofile(profiler)
    return got


def test_the_work_of_a_cycle_does_not_grow_with_the_run() -> None:
    """A cycle of an hour's run does the same work at cycle 3560 as at cycle 1000 (128 cycles
    each, the same phase of the joint window's blocks): as many Python calls, calls into C
    and lines executed, within 0.2 %. Noise-free where a timing is not (the flat-cost
    complement of ``make bench-soak``): a list that grew by one entry a cycle and was scanned
    every cycle would add some 2560 lines (or calls) to each cycle of the second window, 35 %
    more lines; one entry a block, 20 entries, 0.3 % more at the least."""
    first, later = _events(MARKS)
    for event in ("call", "c_call", "line", "return"):
        assert first[event] > WINDOW, (event, first)
        assert abs(later[event] - first[event]) <= EVENTS_BOUND * first[event], (
            event,
            first[event],
            later[event],
        )


def _lossy(log_max_rows: int) -> RunResult:
    return run_lockstep(
        LoopConfig(
            duration_s=1.5,
            frame_loss=0.002,
            monitor={"counter_jump": {"reaction": "warn"}},
            log_max_rows=log_max_rows,
        )
    )


def test_beyond_the_limit_the_run_log_is_decimated_and_the_tap_capped() -> None:
    """The same run with the log limited to 300 rows: every frame is the same (digests over
    all of them), the log's rows are the full log's rows at the kept cycles in every bit."""
    full = _lossy(100_000)
    small = _lossy(300)
    assert small.digest() == full.digest()
    n = full.stats["trajectory_cycles"]
    every = small.stats["log_every_cycles"]
    assert every == -(-n // 300) and full.stats["log_every_cycles"] == 1
    assert small.log.every_cycles == every and len(small.log.t_s) <= 300
    active = full.stats["active_cycle"]
    steps = np.flatnonzero((active + np.arange(len(full.log.t_s))) % every == 0)
    assert len(steps) == len(small.log.t_s) > 0
    for name in ("t_s", "pose", "pose_desired", "q", "q_desired", "force", "coupling"):
        np.testing.assert_array_equal(getattr(small.log, name), getattr(full.log, name)[steps])
    assert all(len(p) <= 300 for p in small.frames.values())
    assert small.stats["frames_not_kept"] == sum(map(len, full.frames.values())) - sum(
        map(len, small.frames.values())
    )
    assert small.stats["frames_dropped"] == full.stats["frames_dropped"] > 0


def test_frame_dropper_forgets_old_decisions_and_decides_the_same() -> None:
    """Decisions older than the horizon are forgotten (bounded), and none is drawn again."""
    period = 0.001
    kept = FrameDropper(0.1, 7, period, set(), horizon=10**9)
    bounded = FrameDropper(0.1, 7, period, set(), horizon=64)
    for k in range(5000):
        for fid in (0x181, 0x182, 0x201):
            for _ in range(2):  # every frame seen by two receivers
                msg = can.Message(arbitration_id=fid, timestamp=k * period)
                assert bounded.drops(msg) == kept.drops(msg)
    assert bounded.dropped == kept.dropped and sum(kept.dropped.values()) > 0
    assert bounded.decisions_kept <= 3 * 2 * 64 + 3 < kept.decisions_kept == 3 * 5000
