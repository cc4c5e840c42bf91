"""The controller's lifecycle, ros2_control style, with every transition logged.

States (:class:`Phase`):

* ``INACTIVE`` -- the drives are read, the enable handshake runs (CiA 402 controlwords
  shutdown -> switch on -> enable operation, see :data:`hil.protocol.cia402.ENABLE_SEQUENCE`);
  every command frame carries force 0. Also the state after a normal end of run.
* ``ACTIVE`` -- the control law runs and its forces are sent (only to drives that reported
  operation enabled in this cycle's feedback).
* ``STOPPING`` -- the fault reaction: the safe stop (:mod:`hil.node.safe_stop`) runs; forces are
  still sent while it decelerates to hold, then quick stop.
* ``FAULT`` -- a monitor tripped and the stop is complete (or could not run): force 0, the
  drives braked; leaving it needs a new run (no automatic reset).

:class:`Lifecycle` keeps the transition history (cycle, from, to, reason) and logs each one
with :mod:`logging` (logger ``hil.node.lifecycle``) at WARNING for a fault, INFO otherwise.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

log = logging.getLogger("hil.node.lifecycle")


class Phase(enum.Enum):
    INACTIVE = "inactive"
    ACTIVE = "active"
    STOPPING = "stopping"
    FAULT = "fault"


_ALLOWED: frozenset[tuple[Phase, Phase]] = frozenset(
    {
        (Phase.INACTIVE, Phase.ACTIVE),  # every drive operation enabled
        (Phase.INACTIVE, Phase.FAULT),  # enable handshake failed / a monitor tripped
        (Phase.INACTIVE, Phase.STOPPING),  # a monitor tripped while enabling
        (Phase.ACTIVE, Phase.STOPPING),  # a monitor tripped, or the end of the run
        (Phase.ACTIVE, Phase.FAULT),  # a monitor whose reaction is immediate
        (Phase.STOPPING, Phase.FAULT),  # stop complete after a trip
        (Phase.STOPPING, Phase.INACTIVE),  # stop complete at the end of the run
    }
)


@dataclass(frozen=True)
class Transition:
    cycle: int
    source: Phase
    target: Phase
    reason: str

    def __str__(self) -> str:
        return f"cycle {self.cycle}: {self.source.value} -> {self.target.value}: {self.reason}"


class Lifecycle:
    """Current phase and the transition history of one controller node."""

    def __init__(self, name: str = "controller") -> None:
        self.name = name
        self.phase = Phase.INACTIVE
        self.history: list[Transition] = []
        self.active_cycle: int | None = None  # the cycle the control law started at

    def go(self, target: Phase, cycle: int, reason: str) -> Transition:
        if (self.phase, target) not in _ALLOWED:
            raise RuntimeError(  # a programming error in the node, never an input
                f"{self.name}: lifecycle transition {self.phase.value} -> {target.value} "
                f"is not allowed (cycle {cycle}: {reason})"
            )
        step = Transition(cycle, self.phase, target, reason)
        self.history.append(step)
        self.phase = target
        if target is Phase.ACTIVE and self.active_cycle is None:
            self.active_cycle = cycle
        level = logging.WARNING if target is Phase.FAULT else logging.INFO
        log.log(level, "%s: %s", self.name, step)
        return step

    def as_records(self) -> list[dict[str, object]]:
        return [
            {"cycle": t.cycle, "from": t.source.value, "to": t.target.value, "reason": t.reason}
            for t in self.history
        ]
