"""Per-cycle time series of one closed-loop run (what the metrics and the figures read)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hil.metrics import table2

FloatArray = NDArray[np.float64]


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
