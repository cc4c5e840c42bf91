"""What the receiving side refuses (copies, replays, wrong shapes), its documented limits, and
that a running loop listens on no network socket.

Known limits, tested as such so that they stay visible:

* An EMCY frame carries its CRC in byte 7 (bytes 0..2 keep the CiA 301 EMCY layout); the other
  8-byte E2E messages carry it in byte 0. A copy between two such messages is checked against
  a *different* byte of the payload, so it passes the CRC for about 1/256 of payloads instead
  of never (alive counter and ranges must then still pass).
* A 4-bit alive counter cannot tell a frame replayed 16 (or 13..15 with lost frames)
  transmissions later from a fresh one.
* NMT and heartbeat frames have no E2E protection (as in CANopen): any in-range payload, and
  a heartbeat copied onto another heartbeat identifier, is accepted.
"""

from __future__ import annotations

import itertools
import os
import random
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hil.protocol.codec import Decoded, Protocol, Reason, Rejected
from hil.protocol.e2e import STALE_WINDOW
from hil.protocol.fuzz import CLASSICAL_SIZES, FD_SIZES
from hil.protocol.layout import MessageLayout

PROTOCOL = Protocol.load()
E2E = [layout for layout in PROTOCOL.messages if layout.is_e2e]
REPO = Path(__file__).resolve().parents[1]


def genuine(layout: MessageLayout, counter: int, rng: random.Random) -> can.Message:
    """A frame of ``layout`` with alive counter ``counter`` and random in-range values."""
    values: dict[str, float] = {}
    for sig in layout.signals:
        if sig.name == "crc":
            continue
        raw = rng.randint(sig.raw_min, sig.raw_max)
        values[sig.name] = min(max(raw * sig.scale + sig.offset, sig.minimum), sig.maximum)
    values["alive_counter"] = counter
    return PROTOCOL.encode(layout.name, values)


def on(layout: MessageLayout, data: bytes | bytearray, *, fd: bool | None = None) -> can.Message:
    is_fd = layout.is_fd if fd is None else fd
    return can.Message(
        arbitration_id=layout.frame_id,
        data=data,
        is_extended_id=False,
        is_fd=is_fd,
        bitrate_switch=is_fd and layout.bitrate_switch,
    )


def reason(result: Decoded | Rejected) -> str:
    return "accepted" if isinstance(result, Decoded) else result.reason.value


def equal_length_pairs(*, same_crc_byte: bool) -> Iterator[tuple[MessageLayout, MessageLayout]]:
    for a, b in itertools.permutations(E2E, 2):
        if a.length == b.length and (a.crc_index == b.crc_index) is same_crc_byte:
            yield a, b


SAME = list(equal_length_pairs(same_crc_byte=True))
MIXED = list(equal_length_pairs(same_crc_byte=False))


def pair_id(pair: tuple[MessageLayout, MessageLayout]) -> str:
    return f"{pair[0].name}->{pair[1].name}"


# --- copies onto another identifier ----------------------------------------------------------
def test_there_are_equal_length_pairs_of_both_kinds() -> None:
    assert len(SAME) > 300  # 8-byte classical, 8-byte FD, 6-byte COMMAND, 12-byte UNIT, SYNCs
    assert {(a.name, b.name) for a, b in SAME} >= {("SYNC", "SYNC_FD"), ("SYNC_FD", "SYNC")}
    assert all("EMCY" in a.name or "EMCY" in b.name for a, b in MIXED)


@pytest.mark.parametrize("pair", SAME, ids=pair_id)
def test_copy_onto_an_equal_length_id_fails_the_crc(
    pair: tuple[MessageLayout, MessageLayout],
) -> None:
    """With the CRC in the same byte the CRC is linear in (data id, payload): a copy changes
    only the data id, so the CRC mismatch is the same non-zero value for every payload. The
    sample shows it; the constant difference proves it for all payloads."""
    source, dest = pair
    rng = random.Random(f"{source.name}->{dest.name}")
    decoder = PROTOCOL.decoder()
    differences = set()
    for counter in range(32):
        msg = genuine(source, counter % 16, rng)
        copy = on(dest, msg.data)  # in the destination's own format: the strongest copy
        result = decoder.decode(copy)
        assert reason(result) == "bad_crc", str(result)
        assert isinstance(result, Rejected) and f"data id 0x{dest.data_id:04X}" in result.detail
        crc_of = PROTOCOL.codec(dest.name).crc
        assert crc_of is not None and dest.crc_index is not None
        differences.add(msg.data[dest.crc_index] ^ crc_of(msg.data))
    assert len(differences) == 1 and 0 not in differences


def test_copy_between_sync_and_sync_fd_in_the_source_format_is_a_format_error() -> None:
    rng = random.Random(1)
    sync, sync_fd = PROTOCOL.message("SYNC"), PROTOCOL.message("SYNC_FD")
    decoder = PROTOCOL.decoder()
    result = decoder.decode(on(sync_fd, genuine(sync, 0, rng).data, fd=False))
    assert reason(result) == "wrong_format"


def test_copy_onto_an_emcy_id_passes_the_crc_only_by_chance() -> None:
    """Known limit: EMCY's CRC is in byte 7, the others' in byte 0, so a copy is compared with
    an unrelated byte: about 1/256 of copies pass the CRC (never all, never none)."""
    rng = random.Random(2)
    trials = passed = 0
    for source, dest in MIXED:
        codec = PROTOCOL.codec(dest.name)
        assert codec.crc is not None
        for _ in range(400):
            data = genuine(source, rng.randrange(16), rng).data
            trials += 1
            passed += data[codec.crc_index] == codec.crc(data)
    rate = passed / trials
    print(f"\ncopies between EMCY and other 8-byte E2E ids passing the CRC: {passed}/{trials}")
    assert 0.3 / 256 < rate < 3 / 256


def test_a_heartbeat_copied_onto_another_heartbeat_is_accepted() -> None:
    """Known limit: heartbeats (CANopen) carry no E2E protection."""
    decoder = PROTOCOL.decoder()
    hb1, hb2 = PROTOCOL.message("HEARTBEAT_1"), PROTOCOL.message("HEARTBEAT_2")
    copy = on(hb2, PROTOCOL.encode_heartbeat(1, state=0x05).data)
    assert reason(decoder.decode(copy)) == "accepted"
    assert not hb1.is_e2e and not hb2.is_e2e


# --- replays ---------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", E2E, ids=lambda layout: layout.name)
def test_replayed_frames_are_rejected_as_stale(layout: MessageLayout) -> None:
    rng = random.Random(layout.name)
    decoder = PROTOCOL.decoder()
    sent = [genuine(layout, counter, rng) for counter in range(10)]
    for msg in sent:
        assert reason(decoder.decode(msg)) == "accepted"
    # a repeat of the last frame and each of the STALE_WINDOW frames before it
    for back in range(STALE_WINDOW + 1):
        replay = on(layout, sent[-1 - back].data)
        result = decoder.decode(replay)
        assert reason(result) == "stale", (back, str(result))
        assert isinstance(result, Rejected) and "replayed or delayed" in result.detail
    assert decoder.rejections == {Reason.STALE: STALE_WINDOW + 1}
    # the receiver's state is unchanged: the sender's next frame is accepted
    assert reason(decoder.decode(genuine(layout, 10, rng))) == "accepted"


def test_a_replay_after_the_counter_wrapped_is_accepted() -> None:
    """Known limit of a 4-bit counter: a frame recorded 16 transmissions ago looks fresh."""
    layout = PROTOCOL.message("FEEDBACK_1")
    rng = random.Random(4)
    decoder = PROTOCOL.decoder()
    sent = [genuine(layout, counter % 16, rng) for counter in range(17)]
    for msg in sent:
        assert reason(decoder.decode(msg)) == "accepted"
    assert reason(decoder.decode(on(layout, sent[1].data))) == "accepted"  # counter 1 after 0


# --- wrong shapes ----------------------------------------------------------------------------
@pytest.mark.parametrize("layout", PROTOCOL.messages, ids=lambda layout: layout.name)
def test_wrong_length_format_or_kind_is_rejected(layout: MessageLayout) -> None:
    rng = random.Random(layout.name)
    decoder = PROTOCOL.decoder()
    payload = genuine(layout, 0, rng).data if layout.is_e2e else bytes(layout.length)
    sizes = FD_SIZES if layout.is_fd else CLASSICAL_SIZES
    for size in sizes:
        if size == layout.length:
            continue
        data = (bytes(payload) + bytes(64))[:size]
        assert reason(decoder.decode(on(layout, data))) == "wrong_length", size
    assert reason(decoder.decode(on(layout, payload, fd=not layout.is_fd))) == "wrong_format"
    remote = can.Message(
        arbitration_id=layout.frame_id,
        is_extended_id=False,
        is_remote_frame=True,
        dlc=layout.length,
    )
    assert reason(decoder.decode(remote)) == "wrong_length"
    extended = can.Message(
        arbitration_id=layout.frame_id, data=payload, is_extended_id=True, is_fd=layout.is_fd
    )
    assert reason(decoder.decode(extended)) == "unknown_id"
    error = can.Message(
        arbitration_id=layout.frame_id, data=payload, is_extended_id=False, is_error_frame=True
    )
    assert reason(decoder.decode(error)) == "unknown_id"
    assert decoder.accepted == 0


# --- no network listener ---------------------------------------------------------------------
_LOOP = textwrap.dedent(
    """
    import sys
    from hil.runs.lockstep import LoopConfig, run_lockstep

    def pause(label):
        print(label, flush=True)
        sys.stdin.readline()

    def injector(cycle):
        if cycle == 10:
            pause("in-loop")  # every participant's bus is open here
        return []

    result = run_lockstep(LoopConfig(duration_s=0.05), injector=injector)
    pause(f"after-loop {result.stats['cycles']}")
    """
)
TCP_LISTEN = "0A"
UNIX_ACCEPTCON = 0x00010000


def socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:["):
            inodes.add(target[len("socket:[") : -1])
    return inodes


def network_sockets(pid: int, inodes: set[str]) -> list[str]:
    """The process's sockets found in the kernel's inet tables, and its listening unix ones."""
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
        lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        for line in lines:
            fields = line.split()
            if fields[9] in inodes:
                state = "LISTEN" if table.startswith("tcp") and fields[3] == TCP_LISTEN else ""
                found.append(f"{table} {fields[1]} {state}".strip())
    for line in Path(f"/proc/{pid}/net/unix").read_text().splitlines()[1:]:
        fields = line.split()
        if len(fields) >= 7 and fields[6] in inodes and int(fields[3], 16) & UNIX_ACCEPTCON:
            found.append(f"unix listening {fields[7] if len(fields) > 7 else '(unnamed)'}")
    return found


def read_line(proc: subprocess.Popen[str], deadline_s: float) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        _, err = proc.communicate(timeout=deadline_s)
        pytest.fail(f"the loop process ended early (status {proc.returncode}): {err}")
    return line.strip()


@pytest.mark.skipif(not Path("/proc/self/net/tcp").exists(), reason="needs Linux /proc")
def test_a_running_loop_listens_on_no_network_socket() -> None:
    """python-can's virtual bus is an in-process queue: a lock-step loop opens no socket at
    all. (On SocketCAN each bus would be an AF_CAN raw socket: not in the inet tables, bound to
    a CAN interface, reachable only from the CAN bus, never a network listener.)"""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _LOOP],
        cwd=REPO,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    start = time.monotonic()
    try:
        assert read_line(proc, 60) == "in-loop"
        inodes = socket_inodes(proc.pid)
        assert network_sockets(proc.pid, inodes) == []
        assert inodes == set(), f"the loop opened sockets {sorted(inodes)}"
        assert proc.stdin is not None
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert read_line(proc, 60).startswith("after-loop ")
        inodes = socket_inodes(proc.pid)
        assert network_sockets(proc.pid, inodes) == [] and inodes == set()
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert proc.wait(timeout=60) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
    assert time.monotonic() - start < 120


def test_the_socket_inspection_sees_a_listener() -> None:
    """The check above can fail: a process with a listening TCP socket is reported."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        found = network_sockets(os.getpid(), socket_inodes(os.getpid()))
    assert any(entry.startswith("tcp ") and entry.endswith("LISTEN") for entry in found), found
