"""Transmit policy: what a participant does when the kernel refuses a frame.

On SocketCAN a full transmit queue makes ``send`` fail with ENOBUFS (python-can raises
``CanOperationError`` with ``error_code`` 105), and a full socket send buffer with "Transmit
buffer full" (``error_code`` None). python-can does not retry. :class:`GuardedBus` wraps a bus
and applies one documented policy, never losing a frame silently:

* ``"retry"`` (lock-step): wait ``backoff_s`` and send again, up to ``retries`` times; every
  retry is counted; when they are exhausted, :class:`TransmitError` stops the participant
  with the frame, the error and the count.
* ``"drop"`` (realtime): a late frame is worth less than the next cycle's, so the frame is
  dropped and counted per identifier (``dropped``); the loop goes on. The counts are printed
  and logged with the run's statistics.

Any other send error (interface down: ENETDOWN; an FD frame on a classical-only interface:
EINVAL) is not a full queue and is raised at once as :class:`TransmitError`.
"""

from __future__ import annotations

import errno
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Literal

import can

from hil.errors import RunError

Policy = Literal["retry", "drop"]
Tap = Callable[[can.Message, str], None]
"""Called with every frame received (``"rx"``) and every frame sent (``"tx"``)."""


class TransmitError(RunError):
    """The bus refused a frame and the policy gives up (the message says why)."""


def _queue_full(exc: can.CanOperationError) -> bool:
    code = getattr(exc, "error_code", None)
    return code == errno.ENOBUFS or (code is None and "buffer full" in str(exc).lower())


class GuardedBus:
    """A bus whose ``send`` follows a transmit policy; everything else is the bus's own."""

    def __init__(
        self,
        bus: can.BusABC,
        policy: Policy = "retry",
        *,
        retries: int = 200,
        backoff_s: float = 0.001,
        tap: Tap | None = None,
    ) -> None:
        if policy not in ("retry", "drop"):
            raise TransmitError(f"transmit policy {policy!r}: must be 'retry' or 'drop'")
        self.bus = bus
        self.policy: Policy = policy
        self.retries = retries
        self.backoff_s = backoff_s
        self.sent = 0
        self.retried = 0
        self.dropped: Counter[int] = Counter()
        self.tap = tap  # e.g. hil.logs.record.FrameRecorder: sees every frame sent and received

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None and self.tap is not None:
            self.tap(msg, "rx")
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        attempt = 0
        while True:
            try:
                self.bus.send(msg, timeout)
                self.sent += 1
                if self.tap is not None:
                    self.tap(msg, "tx")
                return
            except can.CanOperationError as exc:
                if not _queue_full(exc):
                    raise TransmitError(
                        f"send 0x{msg.arbitration_id:03X} on {self.bus.channel_info}: {exc}"
                    ) from exc
                if self.policy == "drop":
                    self.dropped[msg.arbitration_id] += 1
                    return
                if attempt >= self.retries:
                    raise TransmitError(
                        f"send 0x{msg.arbitration_id:03X} on {self.bus.channel_info}: transmit "
                        f"queue still full after {attempt} retries ({exc})"
                    ) from exc
                attempt += 1
                self.retried += 1
                time.sleep(self.backoff_s)

    def stats(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "sent": self.sent,
            "retries": self.retried,
            "dropped": {f"0x{k:03X}": v for k, v in sorted(self.dropped.items())},
        }

    def __getattr__(self, name: str) -> Any:  # shutdown, channel_info, ...
        return getattr(self.bus, name)
