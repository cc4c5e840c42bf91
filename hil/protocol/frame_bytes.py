"""A CAN frame's flags as one integer, and the frame rebuilt from them: what the pipes between
this project's processes carry (:mod:`hil.bus.pair_bus`, :mod:`hil.logs.record_process`)."""

from __future__ import annotations

import can

EXTENDED, FD, BRS, ERROR, REMOTE, RX, TX = (1 << i for i in range(7))


def frame_flags(msg: can.Message) -> int:
    """The frame's format flags (identifier length, FD, bit-rate switch, error, remote)."""
    return (
        (EXTENDED if msg.is_extended_id else 0)
        | (FD if msg.is_fd else 0)
        | (BRS if msg.bitrate_switch else 0)
        | (ERROR if msg.is_error_frame else 0)
        | (REMOTE if msg.is_remote_frame else 0)
    )


def frame_from(
    stamp: float,
    frame_id: int,
    flags: int,
    data: bytes | bytearray,
    *,
    is_rx: bool,
    channel: str | None,
) -> can.Message:
    return can.Message(
        timestamp=stamp,
        arbitration_id=frame_id,
        is_extended_id=bool(flags & EXTENDED),
        is_fd=bool(flags & FD),
        bitrate_switch=bool(flags & BRS),
        is_error_frame=bool(flags & ERROR),
        is_remote_frame=bool(flags & REMOTE),
        is_rx=is_rx,
        channel=channel,
        data=data,
    )
