"""The safe stop: a controlled deceleration to hold, then quick stop and brake.

When a monitor trips with reaction ``safe_stop`` (or the run ends) at cycle ``k0``:

1. **Ramp.** Every leg's desired trajectory is replaced by a constant deceleration from the
   leg's measured length ``q0`` and velocity ``v0`` at ``k0`` to rest. All legs stop at the
   same time ``T = max |v0_i| / decel`` (each leg decelerates at ``v0_i / T`` <= decel), so the
   legs stay synchronized: ``q^d(t) = q0 + v0 t - v0 t^2 / (2T)`` for ``t < T``, then
   ``q0 + v0 T / 2``. The control law keeps running on this desired trajectory (a law that
   produced NaN or raised is not trusted: that check's reaction is quick stop, no ramp).
2. **Hold.** After ``T`` the law holds the legs for ``hold_cycles`` cycles. The hold is a fixed
   time, not gated on measured rest, so that controller nodes hosting different legs go to
   quick stop at the same cycle; what speed is left (the law's residual motion, mm/s) the
   drives' own quick-stop ramps take out in a few milliseconds.
3. **Quick stop.** The controlword quick stop (0x02) goes to every drive with force 0: the
   drive decelerates on its own quick-stop ramp (already at rest here), engages its holding
   brake and reports switch on disabled (quick-stop option code 2). The stop is complete when
   every drive reports switch on disabled or fault (or ``quick_stop_timeout_s`` passed: then
   disable voltage, which engages the brake at once).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hil.controllers.base import Desired
from hil.schema import Field, validate

SCHEMA: dict[str, Any] = {
    # >= 0.01 m/s^2: from the DBC's fastest 4 m/s the ramp lasts at most 400 s
    "decel_m_s2": Field(float, 2.0, minimum=0.01, maximum=1000.0, doc="ramp, m/s^2"),
    "hold_cycles": Field(int, 5, minimum=1, maximum=100_000, doc="cycles of hold after the ramp"),
    "quick_stop_timeout_s": Field(
        float, 0.5, minimum=0.0, maximum=60.0, doc="s for the drives to brake"
    ),
}


def load_config(table: Mapping[str, Any] | None) -> dict[str, Any]:
    return validate(table, SCHEMA, "safe_stop.")


@dataclass(frozen=True)
class Ramp:
    """Synchronized deceleration of every leg from (q0, v0) at ``start_cycle`` to rest."""

    start_cycle: int
    period_s: float
    q0_m: Mapping[int, float]
    v0_m_s: Mapping[int, float]
    duration_s: float

    @classmethod
    def plan(
        cls,
        start_cycle: int,
        period_s: float,
        state: Mapping[int, tuple[float, float]],
        decel_m_s2: float,
        *,
        duration_s: float | None = None,
    ) -> Ramp:
        """``state``: leg -> (q0, v0). ``duration_s`` (at least what ``decel_m_s2`` needs for
        these legs) lets nodes that host different legs stop in the same time."""
        q0 = {leg: q for leg, (q, _) in state.items()}
        v0 = {leg: v for leg, (_, v) in state.items()}
        fastest = max((abs(v) for v in v0.values()), default=0.0)
        duration = max(fastest / decel_m_s2, duration_s or 0.0, period_s)
        return cls(start_cycle, period_s, q0, v0, duration)

    @property
    def end_cycle(self) -> int:
        return self.start_cycle + math.ceil(self.duration_s / self.period_s - 1e-9)

    def desired(self, leg: int, cycle: int) -> Desired:
        q0, v0, big_t = self.q0_m[leg], self.v0_m_s[leg], self.duration_s
        t = (cycle - self.start_cycle) * self.period_s
        if t >= big_t:
            return Desired(q0 + 0.5 * v0 * big_t, 0.0, 0.0)
        a = -v0 / big_t
        return Desired(q0 + v0 * t + 0.5 * a * t * t, v0 + a * t, a)
