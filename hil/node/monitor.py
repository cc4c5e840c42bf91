"""Per-cycle monitoring of the controller node: each check has a threshold and a reaction.

Every check runs every cycle on what the node decoded from the bus and what its control law
produced; only the node's supervisor (:mod:`hil.node.supervisor`) asks: once per cycle
(:meth:`Monitor.end_of_cycle`, :meth:`Monitor.enable_timeout`) and in the frame where the
reaction must precede a command (:meth:`Monitor.feedback`, :meth:`Monitor.command`, ...). A
check that trips returns a :class:`Trip` and the supervisor applies its reaction:

* ``warn`` -- logged and counted, the run goes on;
* ``safe_stop`` (the default) -- controlled deceleration to hold, then quick stop and brake
  (:mod:`hil.node.safe_stop`);
* ``quick_stop`` -- quick stop at once: the drives decelerate on their own quick-stop ramp
  and brake (for a control law that can no longer be trusted).

The checks, their thresholds (``[monitor]`` keys, defaults in :data:`SCHEMA`) and what trips:

=====================  ====================================================================
feedback_timeout       a leg's feedback missing or late for ``cycles`` consecutive cycles
counter_jump           ``count`` alive-counter jumps (frames lost, accepted or rejected) in
                       ``window_cycles``
stale                  ``count`` stale frames (repeats, replays, duplicates) in the window
crc_failure            ``count`` CRC failures in ``window_cycles``
stroke                 a measured leg length beyond the stroke less ``margin_m``
velocity               a measured leg speed above ``limit_m_s``
force                  the law's force beyond the drive limit for ``cycles`` consecutive cycles
tracking               |q - q^d| above ``limit_m``
sensor                 |dq - (v_k-1 + v_k)/2 T| above ``tolerance_m`` for ``cycles`` cycles
                       (a stuck or noisy sensor: position and velocity disagree)
non_finite             NaN or inf anywhere in the control law, or the law raised
gains                  an adaptive gain of eq. (22) beyond its bound
sync_overrun           ``count`` SYNC overruns (realtime master) in ``window_cycles``
drive                  a drive left operation enabled on its own, or sent an EMCY
enable                 the enable handshake not complete after ``timeout_cycles``
=====================  ====================================================================
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping, Set
from dataclasses import dataclass
from typing import Any

from hil.bounded_log import BoundedLog
from hil.schema import Field, validate

REACTIONS = ("warn", "safe_stop", "quick_stop")
MAX_CYCLES = 100_000
"""Largest cycle count of a check (100 s at 1 kHz): a bigger one would never trip in a run."""
MAX_WINDOW_CYCLES = 1_000_000
ENABLE_HANDSHAKE_CYCLES = 4
"""SYNCs the enable handshake takes (0..3, README "The controller's lifecycle"): the least
``enable.timeout_cycles`` with which a platform can ever become active."""


def _reaction(default: str = "safe_stop") -> Field:
    return Field(str, default, choices=REACTIONS, doc="what a trip does")


def _cycles(default: int, doc: str, minimum: int = 1, maximum: int = MAX_CYCLES) -> Field:
    return Field(int, default, minimum=minimum, maximum=maximum, doc=doc)


def _limit(default: float, maximum: float, doc: str) -> Field:
    return Field(float, default, minimum=0.0, maximum=maximum, exclusive_minimum=True, doc=doc)


def _window(count: int, doc: str) -> dict[str, Field]:
    return {
        "count": _cycles(count, doc),
        "window_cycles": _cycles(1000, "sliding window, cycles", maximum=MAX_WINDOW_CYCLES),
        "reaction": _reaction(),
    }


SCHEMA: dict[str, Any] = {
    "feedback_timeout": {
        "cycles": _cycles(3, "consecutive cycles without valid feedback", maximum=10_000),
        "reaction": _reaction(),
    },
    "counter_jump": _window(3, "alive-counter jumps in the window"),
    "stale": {
        **_window(50, "stale (repeated/replayed) frames in the window"),
        "reaction": _reaction("warn"),
    },
    "crc_failure": _window(3, "CRC failures in the window"),
    "stroke": {
        "margin_m": Field(
            float, 0.02, minimum=0.0, maximum=1.0, doc="kept clear of each stroke end, m"
        ),
        "reaction": _reaction(),
    },
    "velocity": {
        "limit_m_s": _limit(1.0, 100.0, "m/s; <= the DBC's velocity_m_s range"),
        "reaction": _reaction(),
    },
    "force": {
        "cycles": _cycles(20, "consecutive cycles at the drive's force limit"),
        "reaction": _reaction(),
    },
    "tracking": {
        "limit_m": _limit(0.05, 10.0, "|q - q^d|, m; <= the stroke span"),
        "reaction": _reaction(),
    },
    "sensor": {
        "tolerance_m": _limit(5e-5, 1.0, "m"),
        "cycles": _cycles(3, "consecutive inconsistent cycles", maximum=10_000),
        "reaction": _reaction(),
    },
    "non_finite": {"reaction": _reaction("quick_stop")},
    "gains": {
        "K_r_hat_max": _limit(5.0e5, 1e12, "N s/m"),
        "D_M_hat_max": _limit(10.0, 1e9, "kg"),
        "D_C_hat_max": _limit(10.0, 1e9, "kg/s"),
        "D_G_hat_max": _limit(2000.0, 1e9, "N"),
        "every_cycles": _cycles(10, "check the gains every N cycles"),
        "reaction": _reaction(),
    },
    "sync_overrun": _window(5, "SYNC overruns in the window"),
    "drive": {"reaction": _reaction()},
    "enable": {
        "timeout_cycles": _cycles(
            200, "cycles to operation enabled", minimum=ENABLE_HANDSHAKE_CYCLES
        )
    },
}
GAIN_BOUNDS = ("K_r_hat", "D_M_hat", "D_C_hat", "D_G_hat")
LOSSY_BUS: dict[str, Any] = {"counter_jump": {"reaction": "warn"}}
"""Monitor table for experiments that lose frames on purpose (``LoopConfig.frame_loss``): a
lost frame is an alive-counter jump, which by default (3 in 1000 cycles) stops the run."""


@dataclass(frozen=True)
class Trip:
    """A check that tripped: which, when, for which leg, the reaction and a clear message."""

    check: str
    cycle: int
    leg: int | None
    reaction: str
    message: str

    def __str__(self) -> str:
        where = f"leg {self.leg}: " if self.leg is not None else ""
        return f"{self.check}: {where}{self.message}"


class _Window:
    def __init__(self, count: int, window: int) -> None:
        self.count = count
        self.window = window
        self.events: deque[int] = deque()

    def add(self, cycle: int, n: int) -> bool:
        for _ in range(min(n, self.count)):
            self.events.append(cycle)
        while self.events and self.events[0] <= cycle - self.window:
            self.events.popleft()
        return len(self.events) >= self.count


class Monitor:
    """The checks of one controller node (legs ``legs``). Feed it every cycle; read ``trips``
    (every trip, warnings included) and ``counts`` (trips per check)."""

    def __init__(
        self,
        config: Mapping[str, Any] | None,
        *,
        legs: tuple[int, ...],
        period_s: float,
        stroke_m: tuple[float, float],
        force_limit_n: float,
    ) -> None:
        self.config = validate(config, SCHEMA, "monitor.")
        c = self.config
        self.legs = legs
        self.period_s = period_s
        margin = c["stroke"]["margin_m"]
        self.stroke_m = (stroke_m[0] + margin, stroke_m[1] - margin)
        self.force_limit_n = force_limit_n
        self.trips: BoundedLog[Trip] = BoundedLog()  # the first and the last (warnings repeat)
        self.counts: Counter[str] = Counter()
        self._missing = dict.fromkeys(legs, 0)
        self._saturated = dict.fromkeys(legs, 0)
        self.saturated_legs: set[int] = set()  # legs at the force limit in the last command
        self.tracking_limit_m: float = c["tracking"]["limit_m"]
        # thresholds of the per-frame checks, read once (the validated config is not changed)
        self._velocity_limit: float = c["velocity"]["limit_m_s"]
        self._sensor_tolerance_m: float = c["sensor"]["tolerance_m"]
        self._sensor_cycles: int = c["sensor"]["cycles"]
        self._inconsistent = dict.fromkeys(legs, 0)
        # per leg the last valid feedback: [cycle, q_m, v_m_s], updated in place (cycle None:
        # none in the previous cycle)
        self._last: dict[int, list[Any]] = {leg: [None, 0.0, 0.0] for leg in legs}
        self._windows = {
            name: _Window(c[name]["count"], c[name]["window_cycles"])
            for name in ("counter_jump", "stale", "crc_failure", "sync_overrun")
        }

    # --- helpers ---------------------------------------------------------------------------
    def _trip(self, check: str, cycle: int, leg: int | None, message: str) -> Trip:
        trip = Trip(check, cycle, leg, self.config[check]["reaction"], message)
        self.trips.append(trip)
        self.counts[check] += 1
        return trip

    # --- per frame / per command ------------------------------------------------------------
    def feedback(self, cycle: int, leg: int, q_m: float, v_m_s: float) -> Trip | None:
        """A leg's valid feedback of ``cycle``: stroke, velocity and sensor consistency."""
        self._missing[leg] = 0
        lo, hi = self.stroke_m
        trip = None
        if not lo <= q_m <= hi:
            trip = self._trip(
                "stroke", cycle, leg, f"length {q_m:.6f} m outside [{lo:.4f}, {hi:.4f}] m"
            )
        limit = self._velocity_limit
        if trip is None and abs(v_m_s) > limit:
            trip = self._trip("velocity", cycle, leg, f"speed {v_m_s:+.5f} m/s beyond {limit} m/s")
        last = self._last.get(leg)
        if last is None:
            last = self._last[leg] = [None, 0.0, 0.0]
        last_cycle, last_q_m, last_v_m_s = last
        last[0], last[1], last[2] = cycle, q_m, v_m_s
        if last_cycle is not None and last_cycle == cycle - 1:
            dq = q_m - last_q_m
            expected = 0.5 * (last_v_m_s + v_m_s) * self.period_s
            tolerance = self._sensor_tolerance_m
            if abs(dq - expected) > tolerance:
                self._inconsistent[leg] += 1
                if self._inconsistent[leg] >= self._sensor_cycles and trip is None:
                    trip = self._trip(
                        "sensor",
                        cycle,
                        leg,
                        f"position moved {dq * 1e3:+.4f} mm while the velocity says "
                        f"{expected * 1e3:+.4f} mm, {self._inconsistent[leg]} cycles in a row "
                        f"(tolerance {tolerance * 1e3:g} mm): stuck or noisy sensor",
                    )
            else:
                self._inconsistent[leg] = 0
        return trip

    def command(self, cycle: int, leg: int, force_n: float, q_m: float, qd_m: float) -> Trip | None:
        """The law's (unclipped) force and the tracking error of this cycle."""
        if abs(force_n) >= self.force_limit_n:
            self._saturated[leg] += 1
            self.saturated_legs.add(leg)
            n = self.config["force"]["cycles"]
            if self._saturated[leg] >= n:
                return self._trip(
                    "force",
                    cycle,
                    leg,
                    f"force {force_n:+.1f} N at the drive limit {self.force_limit_n:g} N for "
                    f"{self._saturated[leg]} cycles (limit {n})",
                )
        else:
            self._saturated[leg] = 0
            self.saturated_legs.discard(leg)
        limit = self.tracking_limit_m
        if abs(q_m - qd_m) > limit:
            return self._trip(
                "tracking",
                cycle,
                leg,
                f"tracking error {(q_m - qd_m) * 1e3:+.3f} mm beyond {limit * 1e3:g} mm",
            )
        return None

    def gains(self, cycle: int, leg: int, state: Mapping[str, float]) -> Trip | None:
        cfg = self.config["gains"]
        for key in GAIN_BOUNDS:
            value = state.get(key)
            if value is None:
                continue
            bound = cfg[f"{key}_max"]
            if not math.isfinite(value):
                return self.non_finite(cycle, leg, f"adaptive gain {key} = {value!r}")
            if abs(value) > bound:
                return self._trip(
                    "gains", cycle, leg, f"adaptive gain {key} = {value:.6g} beyond {bound:g}"
                )
        return None

    def non_finite(self, cycle: int, leg: int, what: str) -> Trip:
        return self._trip("non_finite", cycle, leg, what)

    def drive(self, cycle: int, leg: int, what: str) -> Trip:
        return self._trip("drive", cycle, leg, what)

    def enable_timeout(self, cycle: int, waiting: str) -> Trip | None:
        limit = self.config["enable"]["timeout_cycles"]
        if cycle < limit:
            return None
        trip = Trip(
            "enable",
            cycle,
            None,
            "safe_stop",
            f"not operation enabled after {limit} cycles: {waiting}",
        )
        self.trips.append(trip)
        self.counts["enable"] += 1
        return trip

    # --- per cycle --------------------------------------------------------------------------
    def end_of_cycle(
        self, cycle: int, fed: Set[int], late: Set[int], events: Mapping[str, int]
    ) -> list[Trip]:
        """After the cycle's traffic: legs without valid feedback (``fed`` had one, ``late``
        got one of an older cycle) and the cycle's new decoder events per check name
        (``counter_jump``, ``stale``, ``crc_failure``, ``sync_overrun``)."""
        trips: list[Trip] = []
        n = self.config["feedback_timeout"]["cycles"]
        for leg in self.legs:
            if leg in fed:
                continue
            self._missing[leg] += 1
            last = self._last.get(leg)
            if last is not None:
                last[0] = None  # no feedback in this cycle: no sensor check against it
            if self._missing[leg] >= n:
                how = "late" if leg in late else "missing"
                trips.append(
                    self._trip(
                        "feedback_timeout",
                        cycle,
                        leg,
                        f"feedback {how} for {self._missing[leg]} consecutive cycles (limit {n})",
                    )
                )
        for name, count in events.items():
            if count and self._windows[name].add(cycle, count):
                w = self._windows[name]
                trips.append(
                    self._trip(
                        name,
                        cycle,
                        None,
                        f"{len(w.events)} in the last {w.window} cycles (limit {w.count})",
                    )
                )
                w.events.clear()  # one trip per filled window
        return trips
