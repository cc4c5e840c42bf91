"""How a closed-loop run ended: a normal end, a stop on a trip, or never active.

Every command that closes the loop (``hil demo``, ``hil run``, ``hil compare``, the realtime
demo) reads its run's end from the same statistics -- the controller's final ``phase``, its
``active_cycle`` and its ``lifecycle`` transitions (:mod:`hil.node.lifecycle`) -- with
:func:`run_outcome`, and exits 1 when it is not a normal end. A normal end is the phase
``inactive`` after the controller went active (the end-of-run stop complete, or the run ended
without it: ``--no-stop-at-end``). Anything else is a failure whose reason is the first trip
(the first transition into ``stopping`` or ``fault`` that is not the end of the run; a trip
during the end-of-run stop is the stop's ``stopping -> fault``, "... after: end of run; then
<trip>"), its SYNC cycle and its time on the trajectory (the time axis of Table 2 and the
figures); without such a transition (a controller that was killed), the phase it ended in.

``hil emulate`` sees the drives, not the controller: :func:`emulator_outcome` calls a run
failed when a drive faulted (it sent an EMCY with an error code) or the drives were never all
enabled. A stop that the controller decides without a drive fault looks like the end of the
run from the drives' side; ``hil run`` reports it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hil.protocol.cia402 import EmcyCode

NEVER_ACTIVE = "never became active"
_END_OF_RUN = "end of run"


@dataclass(frozen=True)
class Outcome:
    """The end of one run. ``reason`` is ``None`` for a normal end."""

    phase: str | None
    active_cycle: int | None
    reason: str | None = None
    cycle: int | None = None  # SYNC cycle of the trip
    t_s: float | None = None  # trajectory time of the trip (None: before activation)

    @property
    def ok(self) -> bool:
        return self.reason is None

    @property
    def never_active(self) -> bool:
        return self.active_cycle is None

    def where(self) -> str:
        """``at SYNC cycle 153 (t = 0.600 s)``, or ``""`` when nothing is known."""
        if self.cycle is None:
            return ""
        at = f"at SYNC cycle {self.cycle}"
        return at if self.t_s is None else f"{at} (t = {self.t_s:.3f} s)"

    def __str__(self) -> str:
        """``stopped on a trip at SYNC cycle 68 (t = 0.065 s): tracking: leg 1: ...``, or
        ``never became active: stopped at SYNC cycle 3: drive: leg 6: ...``."""
        if self.ok:
            return "normal end"
        at = self.where()
        if self.never_active:
            stopped = f"stopped {at}: " if at else ""
            return f"{NEVER_ACTIVE}: {stopped}{self.reason}"
        return f"stopped on a trip {at}: {self.reason}" if at else f"stopped: {self.reason}"

    def as_dict(self) -> dict[str, Any]:
        """The ``trip`` entry of a run in ``results.json``."""
        return {
            "reason": self.reason,
            "cycle": self.cycle,
            "t_s": None if self.t_s is None else round(self.t_s, 9),
            "never_active": self.never_active,
            "phase": self.phase,
        }


def run_outcome(stats: Mapping[str, Any], *, period_s: float, start_s: float = 0.0) -> Outcome:
    """The outcome of a run from the controller's statistics (``phase``, ``active_cycle``,
    ``lifecycle``: a lock-step run's ``stats``, a realtime demo's, ``hil run``'s ``extra``).
    ``period_s`` and ``start_s`` (the trajectory's start) place the trip on the trajectory."""
    phase = stats.get("phase")
    active = stats.get("active_cycle")
    if phase == "inactive" and active is not None:
        return Outcome(phase, active)
    history: Sequence[Mapping[str, Any]] = stats.get("lifecycle") or []
    trip = next(
        (
            t
            for t in history
            if t.get("to") in ("stopping", "fault")
            and not str(t.get("reason", "")).startswith(_END_OF_RUN)
        ),
        None,
    )
    if trip is None:
        reason = f"the run ended in phase {phase}"
        cycle = None
    else:
        reason = str(trip.get("reason"))
        cycle = int(trip["cycle"]) if trip.get("cycle") is not None else None
    t_s = None
    if cycle is not None and active is not None and cycle >= active:
        t_s = start_s + (cycle - active) * period_s
    return Outcome(phase, active, reason, cycle, t_s)


def emulator_outcome(stats: Mapping[str, Any]) -> Outcome:
    """The outcome of ``hil emulate`` from the emulator's statistics: ``emcy_sent`` ((period,
    leg, error code) per EMCY) and ``enabled_cycle`` (the first SYNC at which every drive was
    operation enabled, None if never)."""
    enabled = stats.get("enabled_cycle")
    for period, leg, code in stats.get("emcy_sent") or []:
        if code != EmcyCode.NO_ERROR:
            try:
                name = EmcyCode(code).name.lower().replace("_", " ")
            except ValueError:
                name = "unknown code"
            return Outcome(
                "fault",
                enabled,
                f"drive {leg} faulted: EMCY 0x{code:04X} ({name})",
                int(period),
            )
    if enabled is None:
        return Outcome(None, None, "the drives were never all in operation enabled")
    return Outcome("inactive", enabled)
