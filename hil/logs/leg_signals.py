"""``/controller/legs``: what each leg unit computes, per cycle, for the plots (the layout's).

The bus carries the forces and ``c_i dq_i`` (UNIT frames), not the leg errors, the
synchronization errors or the adaptive gains; the controller's process records them here, once
per cycle, from the controller node's command hook.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

LEGS = 6
CONTROLLER_TOPIC = "/controller/legs"
LEG_KEYS = ("dq", "eps", "c", "K_r_hat", "D_M_hat", "D_C_hat", "D_G_hat")
"""The leg units' values recorded per cycle (those a unit has): the leg error ``dq_i`` (5),
the synchronization error ``eps_i`` (9), the coupling ``c_i`` and the adaptive gains (22)."""


class LegSignals:
    """``/controller/legs``: one JSON record per control cycle with each leg unit's ``dq_i``,
    ``eps_i``, force and adaptive gains (``<key>_<leg>``), what the bus does not carry.

    :meth:`on_command` is the controller node's command hook; the record of a cycle is written
    with its last leg's command (``legs``: the process's last leg), at ``now_s`` (lock-step in
    one process: the plant time of that cycle's SYNC, set by the caller) or, with ``clock``, at
    ``clock()`` (a process of its own: the wall time, as its sent frames are stamped)."""

    def __init__(
        self, recorder: Any, legs: int = LEGS, clock: Callable[[], float] | None = None
    ) -> None:
        self.recorder = recorder
        self.legs = legs
        self.clock = clock
        self.now_s = 0.0
        self._row: dict[str, float] = {}
        self._units = {"dq": "m", "eps": "m", "force": "N"}

    def on_command(self, cycle: int, step: int, leg: int, f: float, unit: Any) -> None:
        state = unit.state()
        row = self._row
        row[f"force_{leg}"] = float(f)
        for key in LEG_KEYS:
            value = state.get(key)
            if value is not None:
                row[f"{key}_{leg}"] = float(value)
        if leg == self.legs:
            row["step"] = float(step)
            now = self.now_s if self.clock is None else self.clock()
            self.recorder.record_signals(CONTROLLER_TOPIC, now, row)
            self._row = {}
