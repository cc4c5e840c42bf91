"""The recorder's CRCs and log times, and the verifying reader's checks one by one: each damage
here is built so that only the check under test can see it (CRCs recomputed, or a file
written without them), which the battery of ``test_log_damage.py`` does not isolate."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hil.logs.log_verify import LogDamage, VerifyingReader
from hil.logs.record import McapRecorder
from hil.logs.replay import read_log
from tests import mcap_files as mf

COMMITTED_LOG = Path(__file__).parent / "data" / "demo-fafs-0.2s.mcap"


def frame(t: float, fid: int = 0x181) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=fid, data=bytes(8), is_extended_id=False)


def record(path: Path, stamps: list[float], chunk_size: int = 512) -> Path:
    with McapRecorder(path, metadata={"run": "test"}, dbc_text="", chunk_size=chunk_size) as rec:
        for t in stamps:
            rec.record_frame("b", frame(t))
    return path


def verify(data: bytes) -> LogDamage | None:
    """The reader over the whole file: the damage it raises, or None."""
    try:
        for _ in VerifyingReader(data).read():
            pass
    except LogDamage as damage:
        return damage
    return None


# --- the recorder ----------------------------------------------------------------------------
def test_the_recorder_writes_every_crc(tmp_path: Path) -> None:
    """Chunk CRCs over the uncompressed records, the data-section CRC over every byte before
    the DataEnd record, the summary CRC: each recomputed here from the bytes."""
    path = record(tmp_path / "a.mcap", [i * 1e-3 for i in range(400)])
    data = path.read_bytes()
    records = mf.walk(data)
    chunks = mf.of(records, mf.CHUNK)
    assert len(chunks) > 3
    for chunk in chunks:
        (crc,) = struct.unpack_from("<I", data, chunk.body + 24)
        assert crc != 0 and crc == zlib.crc32(mf.chunk_records(data, chunk))
    data_end = mf.of(records, mf.DATA_END)[0]
    (data_crc,) = struct.unpack_from("<I", data, data_end.body)
    assert data_crc != 0 and data_crc == zlib.crc32(data[: data_end.offset])
    footer = mf.of(records, mf.FOOTER)[0]
    (summary_crc,) = struct.unpack_from("<I", data, footer.body + 16)
    assert summary_crc != 0 and mf.fix_summary_crc(data) == data
    assert verify(data) is None


def test_log_times_never_go_backwards_within_a_channel(tmp_path: Path) -> None:
    """A frame received before one the process sent carries the bus's earlier receive time:
    it is logged at the channel's last log time, and its record keeps its own time stamp."""
    stamps = [1.0, 1.002, 1.001, 1.003, 0.5, 1.004]
    path = record(tmp_path / "b.mcap", stamps)
    with open(path, "rb") as f:
        log_times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert log_times == [1_000_000_000, 1_002_000_000, 1_002_000_000, 1_003_000_000,
                         1_003_000_000, 1_004_000_000]  # fmt: skip
    assert [r["timestamp"] for r in mf.frame_records(path)] == stamps
    contents = read_log(path)
    assert contents.error is None
    assert [m.timestamp for _, m in contents.frames] == stamps


def test_the_committed_log_without_a_data_section_crc_is_verified_for_the_rest(
    tmp_path: Path,
) -> None:
    """Recorded before the data-section CRC was turned on (its DataEnd holds 0, "not
    computed"): accepted, every other check still on; two of its chunks swapped are found at
    the first of them (sequence numbers), a chunk's flipped byte by its CRC."""
    data = COMMITTED_LOG.read_bytes()
    records = mf.walk(data)
    data_end = mf.of(records, mf.DATA_END)[0]
    assert struct.unpack_from("<I", data, data_end.body) == (0,)
    contents = read_log(COMMITTED_LOG)
    assert contents.error is None and len(contents.frames) == 5362
    (a0, a1), (b0, b1) = mf.chunk_blocks(records)[10:12]
    damage = verify(data[:a0] + data[b0:b1] + data[a0:a1] + data[b1:])
    assert damage is not None and damage.offset == a0 and "sequence number" in damage.detail
    chunk = mf.of(records, mf.CHUNK)[20]
    damage = verify(mf.flip(data, chunk.end - 100))
    assert damage is not None and damage.offset == chunk.offset


def _foreign(path: Path, *, compression: CompressionType, crcs: bool) -> Path:
    """A log of another writer: sequence numbers all 0 (not checked), chunks of 5 messages."""
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=200, compression=compression, enable_crcs=crcs)
        writer.start(library="another writer")
        sid = writer.register_schema("s", "jsonschema", b"{}")
        cid = writer.register_channel("/can/x/frames", "json", sid)
        for i in range(40):
            msg = {"timestamp": i, "id": i, "extended": False, "fd": False, "brs": False,
                   "error": False, "remote": False, "dlc": 0, "data": ""}  # fmt: skip
            writer.add_message(cid, i * 1000, json.dumps(msg).encode(), i * 1000)
        writer.finish()
    return path


def test_log_times_going_backwards_are_found_without_sequence_numbers(tmp_path: Path) -> None:
    data = _foreign(tmp_path / "f.mcap", compression=CompressionType.ZSTD, crcs=True).read_bytes()
    assert verify(data) is None
    assert [m.arbitration_id for _, m in read_log(tmp_path / "f.mcap").frames] == list(range(40))
    records = mf.walk(data)
    (a0, a1), (b0, b1) = mf.chunk_blocks(records)[2:4]
    damage = verify(data[:a0] + data[b0:b1] + data[a0:a1] + data[b1:])
    # the later chunk first reads in order; the earlier one after it goes back in time
    assert damage is not None and damage.offset == a0 + (b1 - b0)
    assert "before the channel's previous message" in damage.detail


def test_a_record_inside_a_chunk_must_be_a_schema_channel_or_message(tmp_path: Path) -> None:
    """Uncompressed chunks without CRCs: a changed inner opcode or length is seen only by the
    check of the chunk's records."""
    data = _foreign(tmp_path / "g.mcap", compression=CompressionType.NONE, crcs=False).read_bytes()
    assert verify(data) is None
    chunk = mf.of(mf.walk(data), mf.CHUNK)[3]
    inner = chunk.body + 8 + 8 + 8 + 4 + 4 + 8  # times, size, crc, "" compression, length
    assert data[inner] == 0x05  # its first record: a message
    damage = verify(data[:inner] + b"\x0b" + data[inner + 1 :])
    assert damage is not None and damage.offset == chunk.offset
    assert "Statistics (0x0B)" in damage.detail and "a chunk holds only" in damage.detail
    assert "byte 0 of its uncompressed records" in damage.region
    length = struct.unpack_from("<Q", data, inner + 1)[0]
    longer = bytearray(data)
    struct.pack_into("<Q", longer, inner + 1, length + 4000)
    damage = verify(bytes(longer))
    assert damage is not None and "the chunk's records end" in damage.detail


def test_statistics_are_checked_against_the_data_section(tmp_path: Path) -> None:
    """The per-channel message count changed and the summary CRC recomputed."""
    path = record(tmp_path / "s.mcap", [i * 1e-3 for i in range(50)])
    data = path.read_bytes()
    stats = mf.of(mf.walk(data), mf.STATISTICS)[0]
    count_at = stats.end - 8  # the last channel's count (the frames channel: the only one)
    (count,) = struct.unpack_from("<Q", data, count_at)
    assert count == 50
    bad = bytearray(data)
    struct.pack_into("<Q", bad, count_at, 49)
    damage = verify(mf.fix_summary_crc(bytes(bad)))
    assert damage is not None and damage.offset == stats.offset
    assert "49 messages on '/can/b/frames' recorded, the data section holds 50" in damage.detail
    # the same change without the CRC recomputed is still found at the Statistics record
    damage = verify(bytes(bad))
    assert damage is not None and damage.offset == stats.offset


def test_a_chunk_index_is_checked_against_its_chunk(tmp_path: Path) -> None:
    path = record(tmp_path / "c.mcap", [i * 1e-3 for i in range(200)])
    data = path.read_bytes()
    records = mf.walk(data)
    index = mf.of(records, mf.CHUNK_INDEX)[1]
    bad = bytearray(data)
    start = struct.unpack_from("<Q", bad, index.body)[0]  # message_start_time
    struct.pack_into("<Q", bad, index.body, start + 1)
    damage = verify(mf.fix_summary_crc(bytes(bad)))
    assert damage is not None and damage.offset == index.offset
    assert damage.region == "the summary section, the chunk index of chunk 2"
    assert f"message_start_time {start + 1} where the chunk at byte" in damage.detail


@pytest.mark.parametrize("cut", [9, 20, 100, 300])
def test_a_file_cut_early_is_reported_at_the_record_it_cuts(tmp_path: Path, cut: int) -> None:
    data = record(tmp_path / "h.mcap", [0.0]).read_bytes()
    cut_record = next(r for r in mf.walk(data) if r.offset < cut < r.end)
    damage = verify(data[:cut])
    assert damage is not None and damage.offset == cut_record.offset
    assert "truncated" in damage.detail
