"""A long run holds what a short one holds: the memory of a lock-step run does not grow with its
length (objects kept, traced by tracemalloc, not RSS), and the bounded run log and tap."""

from __future__ import annotations

import gc
import tracemalloc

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
