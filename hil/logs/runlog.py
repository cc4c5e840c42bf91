"""Per-cycle time series of one closed-loop run (what the metrics and the figures read).

The run log is the one record of a run that is kept in memory (the MCAP file is on disk), so
its size is bounded: a run of up to :data:`RUNLOG_MAX_ROWS` trajectory steps
(``LoopConfig.log_max_rows``) keeps every cycle; a longer one keeps every ``every``-th cycle
(:func:`log_every`, evenly: the SYNC cycles that are multiples of ``every``), so its Table 2
and figures are read from that many rows, evenly spread over the run (``RunLog.every_cycles``
says which). The recording has every frame either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hil.analysis.metrics import table2

FloatArray = NDArray[np.float64]

RUNLOG_MAX_ROWS = 20_000
"""Rows a run log keeps at most (20 s at 1 kHz; about 12 MB): longer runs are decimated."""


def log_every(steps: int, max_rows: int = RUNLOG_MAX_ROWS) -> int:
    """The decimation of a run of ``steps`` trajectory steps: keep every this-many cycles."""
    return max(1, math.ceil(steps / max_rows))


@dataclass
class RunLog:
    """Arrays indexed by control cycle; ``(N, 6)`` unless noted."""

    t_s: FloatArray  # (N,)
    pose: FloatArray  # emulator's true pose at the cycle's SYNC
    pose_desired: FloatArray
    q: FloatArray  # true leg lengths
    q_desired: FloatArray
    force: FloatArray  # commanded force (as decoded by the drives)
    coupling: FloatArray  # c_i used by the controller (ones for unity coupling)
    gains: dict[str, FloatArray] = field(default_factory=dict)  # name -> (N, 6)
    estimates: FloatArray | None = None  # (N, k) parameter estimates (A-S)
    estimate_labels: list[str] | None = None
    estimate_truth: FloatArray | None = None
    every_cycles: int = 1  # rows are this many cycles apart (1 unless decimated, see above)
    pose_error: FloatArray = field(init=False, repr=False)
    dq: FloatArray = field(init=False, repr=False)
    eps: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.derive_errors()

    def derive_errors(self) -> None:
        self.pose_error = self.pose_desired - self.pose
        self.dq = self.q_desired - self.q  # (5)
        c_dq = self.coupling * self.dq
        self.eps = c_dq - np.roll(c_dq, -1, axis=1)  # (9)

    def table2(self, t_from_s: float = 1.0) -> dict[str, float]:
        return table2(
            self.t_s, self.pose, self.pose_desired, self.q, self.q_desired, self.coupling, t_from_s
        )
