"""Bounded detail logs: the first and the last N kept, every entry counted; the nodes' rejection
logs stay bounded under a flood of bad frames."""

from __future__ import annotations

import uuid

import can
import pytest

from hil.bounded_log import DETAIL_KEEP, BoundedLog
from hil.protocol.codec import Protocol
from hil.runs.lockstep import LoopConfig, make_controller, make_driven_plant, make_emulator, prepare

PROTOCOL = Protocol.load()


def test_keeps_the_first_and_the_last_and_counts_all() -> None:
    log: BoundedLog[int] = BoundedLog(first=3, last=2)
    assert log == [] and len(log) == 0 and log.dropped == 0
    for i in range(3):
        log.append(i)
    assert log == [0, 1, 2] and log[-1] == 2
    for i in range(3, 10):
        log.append(i)
    assert list(log) == [0, 1, 2, 8, 9]
    assert (log.total, log.dropped, len(log)) == (10, 5, 5)
    assert log[3] == 8 and log[-1] == 9 and log[:2] == [0, 1] and log[-2:] == [8, 9]
    other: BoundedLog[int] = BoundedLog(first=5, last=0)
    for i in (0, 1, 2, 8, 9):
        other.append(i)
    assert log == other and log != [0, 1, 2, 3, 4]  # compared by the entries kept
    assert log.summary() == {"total": 10, "dropped": 5, "kept": [0, 1, 2, 8, 9]}
    with pytest.raises(IndexError, match="out of range"):
        log[5]
    none_last: BoundedLog[int] = BoundedLog(first=1, last=0)
    for i in range(4):
        none_last.append(i)
    assert list(none_last) == [0] and none_last.total == 4
    with pytest.raises(ValueError, match="must be >= 0"):
        BoundedLog(first=-1)


def _bad_feedback(leg: int, i: int) -> can.Message:
    """A feedback frame with a wrong CRC (its text names the expected CRC, which varies)."""
    msg = PROTOCOL.encode_feedback(
        leg, position_m=3.5 + 1e-4 * (i % 997), velocity_m_s=0.0, status=0x27, counter=i % 16
    )
    data = bytearray(msg.data)
    data[0] ^= 0xFF
    msg.data = data
    msg.is_rx = True
    return msg


def test_a_flood_of_bad_frames_keeps_the_controller_and_emulator_logs_bounded() -> None:
    """5000 frames with a bad CRC: the counts are exact, the detail lists keep the first and
    the last DETAIL_KEEP texts (before, they kept the first 1000 and stopped)."""
    cfg = LoopConfig(duration_s=0.01, profile="classical-1M")
    setup = prepare(cfg)
    controller = make_controller(setup, cfg)
    emulator = make_emulator(setup, make_driven_plant(setup, cfg))
    reference = PROTOCOL.decoder()
    n = 5 * DETAIL_KEEP
    frames = [_bad_feedback(1, i) for i in range(n)]
    with can.Bus(interface="virtual", channel=f"flood-{uuid.uuid4().hex}") as bus:
        controller.bus = bus
        for msg in frames:
            controller.handle(msg)
    texts = [str(reference.decode(m)) for m in frames]
    assert controller.rejections["bad_crc"] == n
    assert len(controller.rejected) == 2 * DETAIL_KEEP and controller.rejected.total == n
    assert controller.rejected[:DETAIL_KEEP] == texts[:DETAIL_KEEP]
    assert controller.rejected[DETAIL_KEEP:] == texts[-DETAIL_KEEP:]
    command = PROTOCOL.encode_command(1, force_n=0.0, controlword=6, mode=10, counter=0)
    data = bytearray(command.data)
    data[0] ^= 0xFF
    command.data = data
    for _ in range(n):
        emulator.handle(command)
    assert emulator.rejected.total == n and len(emulator.rejected) == 2 * DETAIL_KEEP
    assert sum(emulator.decoder.rejections.values()) == n
