"""An MCAP file's records from the specification's framing alone (opcode, u64 length), and the
frames of each chunk from mcap's own reader: independent of :mod:`hil.logs.log_verify`, so that
the damage tests know where they damaged a log and what the reader must still give."""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

HEAD = struct.Struct("<BQ")
CHUNK, MESSAGE_INDEX, CHUNK_INDEX, DATA_END, FOOTER = 0x06, 0x07, 0x08, 0x0F, 0x02
METADATA, METADATA_INDEX, STATISTICS, SUMMARY_OFFSET = 0x0C, 0x0D, 0x0B, 0x0E


@dataclass(frozen=True)
class Record:
    offset: int
    opcode: int
    end: int

    @property
    def body(self) -> int:
        return self.offset + HEAD.size


def walk(data: bytes) -> list[Record]:
    """Every record between the two magics, in file order."""
    out = []
    pos = 8
    while pos < len(data) - 8:
        opcode, length = HEAD.unpack_from(data, pos)
        out.append(Record(pos, opcode, pos + HEAD.size + length))
        pos = out[-1].end
    assert pos == len(data) - 8, "the walk must end at the closing magic"
    return out


def of(records: list[Record], opcode: int) -> list[Record]:
    return [r for r in records if r.opcode == opcode]


def chunk_blocks(records: list[Record]) -> list[tuple[int, int]]:
    """(start, end) of each chunk with the message indexes that follow it."""
    blocks: list[tuple[int, int]] = []
    for r in records:
        if r.opcode == CHUNK:
            blocks.append((r.offset, r.end))
        elif r.opcode == MESSAGE_INDEX:
            blocks[-1] = (blocks[-1][0], r.end)
    return blocks


def frames_per_chunk(path: Path) -> list[int]:
    """How many ``/can/<bus>/frames`` messages each chunk holds (mcap's stream reader)."""
    counts: list[int] = []
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if not isinstance(record, Chunk):
                continue
            n = 0
            for inner in breakup_chunk(record):
                if isinstance(inner, Channel):
                    channels[inner.id] = inner.topic
                elif isinstance(inner, Message) and channels[inner.channel_id].endswith("/frames"):
                    n += 1
            counts.append(n)
    return counts


def frame_records(path: Path) -> list[dict[str, object]]:
    """The JSON records of every raw frame, in file order (mcap's stream reader)."""
    out = []
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message) and channels[record.channel_id].endswith("/frames"):
                out.append(json.loads(record.data))
    return out


def flip(data: bytes, offset: int, mask: int = 0x01) -> bytes:
    out = bytearray(data)
    out[offset] ^= mask
    return bytes(out)


def fix_summary_crc(data: bytes) -> bytes:
    """Recompute the footer's summary CRC (as mcap's writer does) after a summary change, so
    that only the content checks can see it."""
    footer = of(walk(data), FOOTER)[0]
    summary_start, _ = struct.unpack_from("<QQ", data, footer.body)
    start = summary_start or footer.offset
    crc = zlib.crc32(data[start : footer.body + 16])
    out = bytearray(data)
    struct.pack_into("<I", out, footer.body + 16, crc)
    return bytes(out)


def chunk_records(data: bytes, chunk: Record) -> bytes:
    """The uncompressed records of a chunk (zstd or none)."""
    f = io.BytesIO(data[chunk.body : chunk.end])
    f.read(28)
    (n,) = struct.unpack("<I", f.read(4))
    compression = f.read(n).decode()
    (size,) = struct.unpack("<Q", f.read(8))
    records = f.read(size)
    if compression == "zstd":
        import zstandard

        return bytes(zstandard.ZstdDecompressor().decompress(records))
    return records
