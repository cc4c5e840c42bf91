"""The SYNC counter (CiA 301, 1..240) and its unwrapping: hil/protocol/sync.py."""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.errors import ProtocolError
from hil.protocol.codec import Decoded, Protocol, Reason, Rejected, default_dbc_path
from hil.protocol.sync import (
    MAX_FORWARD,
    SYNC_COUNTER_OVERFLOW,
    CycleUnwrapper,
    SyncCycle,
    check_counter_signal,
    first_cycle,
    sync_counter,
    sync_sequence,
    unwrap,
)
from hil.runs.lockstep import LoopConfig, make_controller, prepare

PROTOCOL = Protocol.load()


def test_the_counter_is_cia_301_with_overflow_240() -> None:
    assert SYNC_COUNTER_OVERFLOW == 240 and SYNC_COUNTER_OVERFLOW % 16 == 0
    assert [sync_counter(k) for k in (0, 1, 238, 239, 240, 241, 479, 480)] == [
        1, 2, 239, 240, 1, 2, 240, 1
    ]  # fmt: skip
    for bad in (-1, 1.0, True, "3"):
        with pytest.raises(ValueError, match="must be an int >= 0"):
            sync_counter(bad)  # type: ignore[arg-type]


def test_the_dbc_carries_the_counter_in_one_byte_1_to_240() -> None:
    check_counter_signal(PROTOCOL)
    for name in ("SYNC", "SYNC_FD"):
        sig = PROTOCOL.message(name).signal("cycle_counter")
        assert (sig.start, sig.length, sig.minimum, sig.maximum) == (16, 8, 1, 240)
        frame = PROTOCOL.encode_sync(479, fd=name == "SYNC_FD")
        assert frame.data[2] == 240 and frame.data[3] == 0  # byte 2; byte 3 reserved


def test_a_dbc_with_another_counter_range_is_refused_by_the_sequence(tmp_path: Path) -> None:
    text = default_dbc_path().read_text()
    old = " SG_ cycle_counter : 16|8@1+ (1,0) [1|240]"
    assert text.count(old) == 2
    path = tmp_path / "wide.dbc"
    path.write_text(text.replace(old, " SG_ cycle_counter : 16|8@1+ (1,0) [0|255]"))
    wide = Protocol.load(path, check_contract=False)
    with pytest.raises(ProtocolError, match=r"signal 'cycle_counter' has the range \[0, 255\]"):
        sync_sequence(wide, fd=False)


@pytest.mark.parametrize("fd", [False, True])
def test_sync_sequence_is_the_240_distinct_frames_of_encode_sync(fd: bool) -> None:
    frames = sync_sequence(PROTOCOL, fd)
    assert len(frames) == 240
    assert len({bytes(f.data) for f in frames}) == 240
    for k in range(3 * 240):  # the SYNC of cycle k is element k mod 240, byte for byte
        want = PROTOCOL.encode_sync(k, fd=fd)
        got = frames[k % 240]
        assert (got.arbitration_id, bytes(got.data), got.is_fd, got.bitrate_switch) == (
            want.arbitration_id,
            bytes(want.data),
            want.is_fd,
            want.bitrate_switch,
        )
    decoder = PROTOCOL.decoder()
    for k in range(2 * 240):  # a receiver accepts the cycled sequence: alive counter in step
        result = decoder.decode(frames[k % 240])
        assert isinstance(result, Decoded), str(result)
        assert result.values["cycle_counter"] == sync_counter(k)


@pytest.mark.parametrize("counter", [0, 241, 255])
def test_a_sync_counter_outside_1_240_is_rejected_as_out_of_range(counter: int) -> None:
    codec = PROTOCOL.codec("SYNC")
    data = bytearray(PROTOCOL.encode_sync(5).data)
    data[2] = counter
    assert codec.crc is not None
    data[0] = codec.crc(data)  # a valid CRC: only the range check refuses it
    result = PROTOCOL.decoder().decode(codec.message(data))
    assert isinstance(result, Rejected) and result.reason is Reason.OUT_OF_RANGE
    assert "cycle_counter" in str(result) and "[1, 240]" in str(result)


def test_unwrap_forward_up_to_half_the_overflow_else_older() -> None:
    last = 239  # counter 240: the last of the first turn
    assert unwrap(1, last) == 240  # the wrap
    assert unwrap(3, last) == 242  # SYNCs 240 and 241 lost across the wrap
    assert unwrap(120, last) == 239 + MAX_FORWARD  # 119 lost: the largest forward jump
    assert unwrap(121, last) == 239 + MAX_FORWARD + 1 - 240  # 119 behind: an old SYNC
    assert unwrap(240, last) == 239  # a repeat
    assert unwrap(239, last) == 238  # one behind
    assert first_cycle(1) == 0 and first_cycle(240) == 239
    for bad in (0, 241, -1):
        with pytest.raises(ValueError, match=r"outside 1\.\.240"):
            unwrap(bad, last)
        with pytest.raises(ValueError, match=r"outside 1\.\.240"):
            first_cycle(bad)


@given(st.integers(0, 10**6), st.integers(-119, 120))
def test_unwrap_recovers_every_cycle_within_the_window(last: int, delta: int) -> None:
    cycle = last + delta
    if cycle >= 0:
        assert unwrap(sync_counter(cycle), last) == cycle


def test_unwrapper_counts_wraps_over_many_turns() -> None:
    u = CycleUnwrapper()
    for k in range(5 * 240 + 17):
        assert u.update(sync_counter(k)) == SyncCycle(k)
    assert (u.last, u.lost, u.stale) == (5 * 240 + 16, 0, 0)


def test_unwrapper_losses_across_the_wrap() -> None:
    u = CycleUnwrapper()
    for k in range(239):  # up to counter 239 (cycle 238)
        u.update(sync_counter(k))
    assert u.update(sync_counter(241)) == SyncCycle(241, lost=2)  # 239 (240) and 240 (1) lost
    assert u.update(sync_counter(242)) == SyncCycle(242)
    # the largest loss it can tell from an old frame: 119 SYNCs, across the next wrap
    assert u.update(sync_counter(242 + MAX_FORWARD)) == SyncCycle(362, lost=119)
    assert (u.lost, u.stale) == (121, 0)
    for k in range(363, 700):
        u.update(sync_counter(k))
    assert u.last == 699 and u.lost == 121


def test_unwrapper_rejects_repeats_and_old_sync_across_the_wrap() -> None:
    u = CycleUnwrapper()
    for k in range(242):  # just past the wrap: cycle 241 = counter 2
        u.update(sync_counter(k))
    assert u.update(sync_counter(241)) == SyncCycle(241, stale=True)  # a repeat
    assert u.update(sync_counter(239)) == SyncCycle(239, stale=True)  # from before the wrap
    assert u.update(sync_counter(241 - 119)) == SyncCycle(122, stale=True)
    assert (u.last, u.stale, u.lost) == (241, 3, 0)  # stale frames do not move it
    assert u.update(sync_counter(242)) == SyncCycle(242)


def test_unwrapper_starts_in_the_first_turn_and_refuses_a_bad_counter() -> None:
    u = CycleUnwrapper()
    with pytest.raises(ValueError, match=r"SYNC counter 0 is outside 1\.\.240"):
        u.update(0)
    assert u.last is None
    assert u.update(5) == SyncCycle(4)
    with pytest.raises(ValueError, match=r"SYNC counter 241"):
        u.update(241)
    assert u.last == 4


def test_a_non_master_controller_unwraps_the_master_sync() -> None:
    """Legs 4-6 without the SYNC master: the node's cycle follows the master's over three
    wraps, lost SYNCs across a wrap are skipped cycles, a stale one (its alive counter
    passing as +3) is counted and ignored."""
    cfg = LoopConfig(duration_s=1.0)
    setup = prepare(cfg)
    node = make_controller(setup, cfg, legs=(4, 5, 6), sync_master=False)
    with can.Bus(interface="virtual", channel=f"sync-{uuid.uuid4().hex}", fd=True) as bus:
        node.bus = bus

        def sync(k: int) -> None:
            msg = PROTOCOL.encode_sync(k, fd=True)
            msg.is_rx = True
            node.handle(msg)

        for k in range(239):
            sync(k)
            assert node.cycle == k
        sync(241)  # SYNCs 239 and 240 lost across the wrap
        assert node.cycle == 241
        for k in range(242, 3 * 240 + 5):
            sync(k)
            assert node.cycle == k
        assert sum(node.rejections.values()) == 0
        last = 3 * 240 + 4
        sync(last - 29)  # 29 behind: its alive counter passes as +3 (E2E accepts it)
        assert node.cycle == last
        assert node.rejections["stale_sync"] == 1 and sum(node.rejections.values()) == 1
        assert "a repeat or an older SYNC, ignored" in node.rejected[-1]
        sync(last + 4)  # the next SYNC in step with the alive counter the stale one left
        assert node.cycle == last + 4
