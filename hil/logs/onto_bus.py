"""``hil replay --onto-bus``: logged frames sent on a bus with their logged timing
(:func:`replay_onto_bus`), optionally only some senders or messages (:func:`select_frames`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import can

from hil.errors import HilError
from hil.protocol.codec import Protocol


def select_frames(
    frames: Iterable[tuple[str, can.Message]],
    protocol: Protocol,
    *,
    senders: Iterable[str] | None = None,
    messages: Iterable[str] | None = None,
) -> list[tuple[str, can.Message]]:
    """The frames of the DBC messages sent by one of ``senders`` (DBC node names, e.g.
    ``DRIVE_1``) and named in ``messages``; None: no filter of that kind. Frames of no DBC
    message pass only when neither filter is given. An unknown name is refused."""
    layouts = list(protocol.messages)
    nodes = {s for lay in layouts for s in lay.senders}
    names = {lay.name for lay in layouts}
    keep: set[int] | None = None
    if senders is not None:
        wanted = set(senders)
        if unknown := sorted(wanted - nodes):
            known = ", ".join(sorted(nodes))
            raise HilError(f"--only-senders: no DBC node {', '.join(unknown)} (nodes: {known})")
        keep = {lay.frame_id for lay in layouts if wanted & set(lay.senders)}
    if messages is not None:
        wanted = set(messages)
        if unknown := sorted(wanted - names):
            raise HilError(f"--only-messages: no DBC message {', '.join(unknown)}")
        ids = {lay.frame_id for lay in layouts if lay.name in wanted}
        keep = ids if keep is None else keep & ids
    frames = list(frames)
    if keep is None:
        return frames
    return [(bus, m) for bus, m in frames if not m.is_extended_id and m.arbitration_id in keep]


def replay_onto_bus(
    frames: Iterable[tuple[str, can.Message]],
    bus: can.BusABC,
    *,
    speed: float | None = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Send the frames on ``bus`` in log order with their logged timing: frame i goes out at
    ``start + (t_i - t_0) / speed`` (``speed`` None: as fast as possible). Error frames are
    not sent (a node cannot send one). Returns the number of frames sent."""
    count = 0
    t0: float | None = None
    start = clock()
    for _bus, logged in frames:
        if logged.is_error_frame:
            continue
        if speed is not None:
            if t0 is None:
                t0 = logged.timestamp
            wait = start + (logged.timestamp - t0) / speed - clock()
            if wait > 0:
                sleep(wait)
        msg = can.Message(
            arbitration_id=logged.arbitration_id,
            is_extended_id=logged.is_extended_id,
            is_fd=logged.is_fd,
            bitrate_switch=logged.bitrate_switch,
            is_remote_frame=logged.is_remote_frame,
            is_error_frame=logged.is_error_frame,
            dlc=logged.dlc,
            data=logged.data,
        )
        bus.send(msg)
        count += 1
    return count
