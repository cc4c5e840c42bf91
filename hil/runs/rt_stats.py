"""Fixed-size statistics for wall-clock runs: histograms and the per-cycle latency probe.

A realtime run may last hours, so nothing here grows with the run length:

* :class:`Histogram` counts values in fixed bins (``bin_us`` wide up to ``max_us``, one
  overflow bin) and keeps the exact minimum, maximum, count and sum. Percentiles are read from
  the bins: a p50/p99 is the upper edge of the bin that holds it, so it is exact to one bin
  width (5 us by default); values beyond ``max_us`` are counted in the overflow bin and the
  percentile then reports the exact maximum.
* :class:`LatencyProbe` watches the frames a controller node sends and receives (it is a
  :data:`hil.node.transmit.Tap`) and, per cycle, measures from the bus time stamps: SYNC to each
  leg's feedback, each leg's feedback to its command, and SYNC to the last command of the
  cycle. Received frames carry the bus's time stamp (the kernel's on SocketCAN, the sender's
  ``time.time()`` on python-can's virtual bus opened without ``preserve_timestamps``); a frame
  the node sends is stamped with ``time.time()`` right after the bus accepted it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import can

from hil.protocol.codec import COMMAND, FEEDBACK, FEEDBACK_FD, SYNC, SYNC_FD, UNIT, Protocol
from hil.protocol.layout import COUNTER_SIGNAL


class Histogram:
    """Counts of values (microseconds) in fixed bins, with the exact extremes."""

    __slots__ = ("_bin_us", "_counts", "_last", "count", "max", "min", "total")

    def __init__(self, bin_us: float = 5.0, max_us: float = 50_000.0) -> None:
        if not bin_us > 0 or not max_us > bin_us:
            raise ValueError(f"histogram: bin_us {bin_us} and max_us {max_us} must be 0 < b < m")
        self._bin_us = bin_us
        self._last = math.ceil(max_us / bin_us)  # index of the overflow bin
        self._counts = [0] * (self._last + 1)
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, value_us: float) -> None:
        i = int(value_us / self._bin_us) if value_us > 0 else 0
        self._counts[i if i < self._last else self._last] += 1
        self.count += 1
        self.total += value_us
        if value_us > self.max:
            self.max = value_us
        if value_us < self.min:
            self.min = value_us

    def quantile(self, q: float) -> float:
        """The value below which a fraction ``q`` of the counts lie (bin upper edge)."""
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(q * self.count))
        seen = 0
        for i, c in enumerate(self._counts):
            seen += c
            if seen >= rank:
                if i == self._last:
                    return self.max
                return min((i + 1) * self._bin_us, self.max)
        return self.max  # pragma: no cover - the counts always add up

    def summary(self) -> dict[str, float]:
        if self.count == 0:
            return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
        return {
            "n": self.count,
            "p50": self.quantile(0.5),
            "p99": self.quantile(0.99),
            "max": self.max,
            "mean": self.total / self.count,
        }

    def to_dict(self) -> dict[str, Any]:
        """The summary and the non-empty bins (JSON; :meth:`from_dict` reads it back)."""
        return {
            **self.summary(),
            "min": self.min if self.count else math.nan,
            "bin_us": self._bin_us,
            "max_us": self._last * self._bin_us,
            "bins": {str(i): c for i, c in enumerate(self._counts) if c},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Histogram:
        hist = cls(float(data["bin_us"]), float(data["max_us"]))
        for i, c in data["bins"].items():
            hist._counts[int(i)] = int(c)
        hist.count = int(data["n"])
        if hist.count:
            hist.total = float(data["mean"]) * hist.count
            hist.max = float(data["max"])
            hist.min = float(data["min"])
        return hist

    def bins(self) -> tuple[float, list[int]]:
        """(bin width in us, counts per bin; the last bin is the overflow)."""
        return self._bin_us, list(self._counts)

    def merge(self, other: Histogram) -> None:
        if other._bin_us != self._bin_us or other._last != self._last:
            raise ValueError("histogram: merging histograms of different bins")
        for i, c in enumerate(other._counts):
            self._counts[i] += c
        self.count += other.count
        self.total += other.total
        self.max = max(self.max, other.max)
        self.min = min(self.min, other.min)


class LatencyProbe:
    """Per-cycle latencies from the bus time stamps of a controller node's frames.

    The master calls :meth:`begin` with the cycle and the SYNC's send time; the probe, as the
    bus's tap, sees the cycle's feedback and commands; :meth:`close` (at the next SYNC or the
    end of the run) adds the cycle's figures to the histograms. A leg without feedback or
    command in the cycle adds nothing for that leg (the node counts those misses itself)."""

    def __init__(
        self, protocol: Protocol, *, fd: bool, own_legs: Sequence[int] = (1, 2, 3, 4, 5, 6)
    ) -> None:
        legs = 6
        fb = FEEDBACK_FD if fd else FEEDBACK
        cmd = UNIT if fd else COMMAND
        self._feedback = {protocol.message(fb.format(leg=i)).frame_id: i - 1 for i in range(1, 7)}
        self._command = {protocol.message(cmd.format(leg=i)).frame_id: i - 1 for i in range(1, 7)}
        self._sync_id = protocol.message(SYNC_FD if fd else SYNC).frame_id
        start = protocol.message(fb.format(leg=1)).signal(COUNTER_SIGNAL).start
        self._counter_at = divmod(start, 8)  # (byte, bit) of the alive counter (E2E header)
        self._legs = legs
        self._own = frozenset(leg - 1 for leg in own_legs)  # indexes of the legs hosted here
        self._fb_at = [math.nan] * legs
        self._cmd_at = [math.nan] * legs
        self._sync_at = math.nan
        self._open = False
        self._counter = -1
        self.frames_of_other_cycles = 0
        self.sync_to_feedback = Histogram()
        self.feedback_to_command = Histogram()
        self.sync_to_last_command = Histogram()
        self.cycles = 0
        self.cycles_without_command = 0

    def __call__(self, msg: can.Message, direction: str) -> None:
        fid = msg.arbitration_id
        i = self._command.get(fid)
        feedback = False
        if i is None:
            i = self._feedback.get(fid)
            feedback = True
            if i is None:
                return
        data = msg.data
        if direction == "rx" and not feedback and i in self._own:
            return  # our own command back (receive_own_messages): stamped when it was sent
        byte, shift = self._counter_at
        if len(data) <= byte or ((data[byte] >> shift) & 0x0F) != self._counter:
            self.frames_of_other_cycles += 1  # late (an older cycle's) or out of its cycle
            return
        if feedback:
            if math.isnan(self._fb_at[i]):
                self._fb_at[i] = msg.timestamp
        else:  # sent by this process, or a leg hosted by another controller process
            self._cmd_at[i] = time.time() if direction == "tx" else msg.timestamp

    def begin(self, cycle: int, sync_at: float) -> None:
        """Cycle ``cycle`` begins: its SYNC went out at ``sync_at`` (``time.time()``). Only
        frames whose alive counter (bits 8..11, every cyclic frame's E2E header) is this
        cycle's count for it."""
        self.close()
        self._sync_at = sync_at
        self._counter = cycle % 16
        self._open = True

    def close(self) -> None:
        if not self._open:
            return
        self._open = False
        sync = self._sync_at
        fb_at, cmd_at = self._fb_at, self._cmd_at
        last = -math.inf
        for i in range(self._legs):
            f, c = fb_at[i], cmd_at[i]
            if f == f:  # not NaN
                self.sync_to_feedback.add((f - sync) * 1e6)
                if c == c:
                    self.feedback_to_command.add((c - f) * 1e6)
            if c == c and c > last:
                last = c
            fb_at[i] = math.nan
            cmd_at[i] = math.nan
        self.cycles += 1
        if last > -math.inf:
            self.sync_to_last_command.add((last - sync) * 1e6)
        else:
            self.cycles_without_command += 1

    def summary(self) -> dict[str, Any]:
        self.close()
        return {
            "cycles": self.cycles,
            "cycles_without_command": self.cycles_without_command,
            "frames_of_other_cycles": self.frames_of_other_cycles,
            "sync_to_feedback_us": self.sync_to_feedback.to_dict(),
            "feedback_to_command_us": self.feedback_to_command.to_dict(),
            "sync_to_last_command_us": self.sync_to_last_command.to_dict(),
            "method": (
                "fixed 5 us bins up to 50 ms (percentile = bin upper edge, exact max); "
                "bus time stamps of received frames, time.time() after send for own frames"
            ),
        }


LATENCY_KEYS = {
    "SYNC to each leg's feedback": "sync_to_feedback_us",
    "feedback to command": "feedback_to_command_us",
    "SYNC to the cycle's last command": "sync_to_last_command_us",
}


def latency_histograms(latency: dict[str, Any]) -> dict[str, Histogram]:
    """The histograms of a :meth:`LatencyProbe.summary` (as written to stats.json)."""
    return {title: Histogram.from_dict(latency[key]) for title, key in LATENCY_KEYS.items()}


class Taps:
    """Several taps on one bus, called in order."""

    def __init__(self, *taps: Any) -> None:
        self._taps = tuple(t for t in taps if t is not None)

    def __call__(self, msg: can.Message, direction: str) -> None:
        for tap in self._taps:
            tap(msg, direction)
