"""The byte level of an MCAP file, for :mod:`hil.logs.log_verify`: the specification's
constants, :class:`LogDamage` (where a damage is and what was read there), the exact reader of
a record's fields (:class:`Fields`), one parser per record body (fields in the order of the
specification), the chunks' decompression, what the walk keeps of chunks and attachments, and
the walk's state and record heads (:class:`RecordWalk`)."""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
HEAD = struct.Struct("<BQ")  # opcode, length of the body
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
OUR_LIBRARY = "stewart-hil"
"""The header's library of a log :class:`hil.logs.record.McapRecorder` wrote: its sequence numbers
count each channel's messages from 0."""

RECORD_NAMES = {op.value: op.name.title().replace("_", "") for op in Opcode}
DATA_SECTION = {
    Opcode.SCHEMA,
    Opcode.CHANNEL,
    Opcode.MESSAGE,
    Opcode.CHUNK,
    Opcode.MESSAGE_INDEX,
    Opcode.ATTACHMENT,
    Opcode.METADATA,
    Opcode.DATA_END,
}
SUMMARY_SECTION = {
    Opcode.SCHEMA,
    Opcode.CHANNEL,
    Opcode.STATISTICS,
    Opcode.CHUNK_INDEX,
    Opcode.ATTACHMENT_INDEX,
    Opcode.METADATA_INDEX,
    Opcode.SUMMARY_OFFSET,
    Opcode.FOOTER,
}
IN_CHUNK = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)
CRC_STEP = 1 << 20
MAX_CHUNK_BYTES = 1 << 30
"""The largest uncompressed chunk this reader accepts (ours are 16 kB; mcap's default 1 MiB):
a damaged size field must not make it allocate terabytes."""
_R = TypeVar("_R")


def opcode_name(opcode: int) -> str:
    """'Chunk (0x06)', or 'opcode 0x46' for a value no MCAP record has."""
    name = RECORD_NAMES.get(opcode)
    return f"opcode 0x{opcode:02X}" if name is None else f"{name} (0x{opcode:02X})"


class LogDamage(Exception):  # noqa: N818 - a finding, carried to the caller; not a HilError
    """The first damage found: where (byte ``offset``, ``region``) and what was read there.

    ``not_mcap``: the file is not an MCAP file at all (empty, or another format)."""

    def __init__(self, offset: int, region: str, detail: str, *, not_mcap: bool = False) -> None:
        super().__init__(f"byte {offset} ({region}): {detail}")
        self.offset = offset
        self.region = region
        self.detail = detail
        self.not_mcap = not_mcap


class ShortFieldsError(ValueError):
    """A record's fields need more bytes than its length gives."""


class Fields:
    """The fields of one record body, read exactly: every read inside the body, and
    :meth:`done` checks that the fields filled it."""

    __slots__ = ("data", "end", "pos")

    def __init__(self, data: bytes, pos: int = 0, end: int | None = None) -> None:
        self.data = data
        self.pos = pos
        self.end = len(data) if end is None else end

    def take(self, n: int, what: str) -> bytes:
        if n > self.end - self.pos:
            raise ShortFieldsError(
                f"{what} needs {n} bytes, the record has {self.end - self.pos} left"
            )
        start = self.pos
        self.pos += n
        return self.data[start : self.pos]

    def uint(self, size: int, what: str) -> int:
        return int.from_bytes(self.take(size, what), "little")

    def string(self, what: str) -> str:
        raw = self.take(self.uint(4, f"the length of {what}"), what)
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{what} is not UTF-8 ({exc.reason} at byte {exc.start})") from None

    def blob(self, prefix: int, what: str) -> bytes:
        return self.take(self.uint(prefix, f"the length of {what}"), what)

    def sub(self, what: str) -> Fields:
        """A length-prefixed (u32) array of fields, read on its own."""
        n = self.uint(4, f"the length of {what}")
        start = self.pos
        self.take(n, what)
        return Fields(self.data, start, start + n)

    def string_map(self, what: str) -> dict[str, str]:
        fields = self.sub(what)
        out: dict[str, str] = {}
        while fields.pos < fields.end:
            key = fields.string(f"a key of {what}")
            out[key] = fields.string(f"the value of {what} '{key}'")
        return out

    def done(self, what: str) -> None:
        if self.pos != self.end:
            raise ValueError(f"{self.end - self.pos} bytes after the last field of {what}")


# --- record bodies (fields in the order of the MCAP specification) ---------------------------
def parse_header(f: Fields) -> Header:
    return Header(profile=f.string("the profile"), library=f.string("the library"))


def parse_schema(f: Fields) -> Schema:
    sid = f.uint(2, "the schema id")
    name = f.string("the schema name")
    encoding = f.string("the schema encoding")
    return Schema(id=sid, name=name, encoding=encoding, data=f.blob(4, "the schema data"))


def parse_channel(f: Fields) -> Channel:
    cid = f.uint(2, "the channel id")
    schema_id = f.uint(2, "the schema id")
    topic = f.string("the topic")
    encoding = f.string("the message encoding")
    metadata = f.string_map("the channel metadata")
    return Channel(
        id=cid, schema_id=schema_id, topic=topic, message_encoding=encoding, metadata=metadata
    )


def parse_metadata(f: Fields) -> Metadata:
    name = f.string("the metadata name")
    return Metadata(name=name, metadata=f.string_map(f"metadata '{name}'"))


INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset in the chunk's records


def parse_message_index(f: Fields) -> MessageIndex:
    cid = f.uint(2, "the channel id")
    entries = f.sub("the index entries")
    n = entries.end - entries.pos
    if n % INDEX_ENTRY.size:
        raise ValueError(f"index entries of {n} bytes, not a multiple of {INDEX_ENTRY.size}")
    raw = entries.data[entries.pos : entries.end]
    return MessageIndex(channel_id=cid, records=list(INDEX_ENTRY.iter_unpack(raw)))


def _per_channel(f: Fields, what: str, each: str) -> dict[int, int]:
    """A map of channel id (uint16) to uint64, prefixed by its byte length."""
    entries = f.sub(what)
    out: dict[int, int] = {}
    while entries.pos < entries.end:
        cid = entries.uint(2, "a channel id")
        out[cid] = entries.uint(8, f"{each} of channel {cid}")
    return out


def parse_statistics(f: Fields) -> Statistics:
    message_count = f.uint(8, "the message count")
    schema_count = f.uint(2, "the schema count")
    channel_count = f.uint(4, "the channel count")
    attachment_count = f.uint(4, "the attachment count")
    metadata_count = f.uint(4, "the metadata count")
    chunk_count = f.uint(4, "the chunk count")
    start = f.uint(8, "the first log time")
    end = f.uint(8, "the last log time")
    per_channel = _per_channel(f, "the message counts per channel", "the message count")
    return Statistics(
        message_count=message_count,
        schema_count=schema_count,
        channel_count=channel_count,
        attachment_count=attachment_count,
        metadata_count=metadata_count,
        chunk_count=chunk_count,
        message_start_time=start,
        message_end_time=end,
        channel_message_counts=per_channel,
    )


def parse_chunk_index(f: Fields) -> ChunkIndex:
    start = f.uint(8, "the first log time")
    end = f.uint(8, "the last log time")
    offset = f.uint(8, "the chunk offset")
    length = f.uint(8, "the chunk length")
    offsets = _per_channel(f, "the message index offsets", "the message index offset")
    return ChunkIndex(
        message_start_time=start,
        message_end_time=end,
        chunk_start_offset=offset,
        chunk_length=length,
        message_index_offsets=offsets,
        message_index_length=f.uint(8, "the message index length"),
        compression=f.string("the compression"),
        compressed_size=f.uint(8, "the compressed size"),
        uncompressed_size=f.uint(8, "the uncompressed size"),
    )


def parse_attachment_index(f: Fields) -> AttachmentIndex:
    return AttachmentIndex(
        offset=f.uint(8, "the attachment offset"),
        length=f.uint(8, "the attachment length"),
        log_time=f.uint(8, "the log time"),
        create_time=f.uint(8, "the create time"),
        data_size=f.uint(8, "the data size"),
        name=f.string("the attachment name"),
        media_type=f.string("the media type"),
    )


def parse_metadata_index(f: Fields) -> MetadataIndex:
    return MetadataIndex(
        offset=f.uint(8, "the metadata offset"),
        length=f.uint(8, "the metadata length"),
        name=f.string("the metadata name"),
    )


def parse_summary_offset(f: Fields) -> SummaryOffset:
    return SummaryOffset(
        group_opcode=f.uint(1, "the group opcode"),
        group_start=f.uint(8, "the group start"),
        group_length=f.uint(8, "the group length"),
    )


def parse_footer(f: Fields) -> Footer:
    return Footer(
        summary_start=f.uint(8, "the summary start"),
        summary_offset_start=f.uint(8, "the summary offset start"),
        summary_crc=f.uint(4, "the summary CRC"),
    )


@dataclass(frozen=True)
class AttachmentSeen:
    offset: int
    length: int
    log_time: int
    create_time: int
    name: str
    media_type: str
    data_size: int


@dataclass
class ChunkSeen:
    """What the data section held of one chunk (for its message indexes and chunk index)."""

    number: int  # 1-based
    offset: int
    length: int  # the whole record, head included
    start_time: int
    end_time: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    entries: dict[int, list[tuple[int, int]]]  # channel -> (log time, offset in the chunk)
    indexes: dict[int, int]  # channel -> offset of its message index record
    index_length: int = 0


@dataclass(frozen=True)
class Batch:
    """Messages that verified, in file order: one chunk's, or one message outside a chunk."""

    offset: int  # of the chunk (or message) record
    region: str
    messages: list[tuple[Channel, Message]]


def parse_body(
    data: bytes, parse: Callable[[Fields], _R], pos: int, body: int, end: int, region: str
) -> _R:
    """``parse`` over ``data[body:end]``, the body of the record whose head is at ``pos``."""
    fields = Fields(data, body, end)
    name = opcode_name(data[body - HEAD.size])
    try:
        record = parse(fields)
        fields.done(f"the {name} record")
    except ValueError as exc:
        raise LogDamage(
            pos, region, f"a {name} record whose fields do not fit its length {end - body}: {exc}"
        ) from None
    return record


def decompress(compression: str, records: bytes, usize: int, pos: int, region: str) -> bytes:
    if compression == "":
        return records
    if usize > MAX_CHUNK_BYTES:
        raise LogDamage(
            pos, region, f"uncompressed size {usize}, above the {MAX_CHUNK_BYTES} this reader takes"
        )
    if compression == "zstd":
        import io

        import zstandard

        try:  # at most usize + 1 bytes out, whatever the frame claims
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(records)) as reader:
                return reader.read(usize + 1)
        except zstandard.ZstdError as exc:
            raise LogDamage(pos, region, f"its zstd records do not uncompress ({exc})") from None
    if compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            raise LogDamage(
                pos, region, "lz4-compressed, and the lz4 package is not installed"
            ) from None
        try:
            return bytes(lz4.frame.decompress(records))
        except RuntimeError as exc:
            raise LogDamage(pos, region, f"its lz4 records do not uncompress ({exc})") from None
    raise LogDamage(pos, region, f"compression {compression!r}, which MCAP does not define")


def short_repr(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class RecordWalk:
    """The state of a walk over one MCAP file held in ``data`` (what the data section defined
    and held, for the summary's checks) and the record heads: an opcode and a length checked
    against the file, a body parsed exactly."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.size = len(data)
        self.header: Header | None = None
        self.warnings: list[str] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._state: dict[int, list[int]] = {}  # per channel: messages, last log time, sequence
        self._ours = False
        self._first_time: int | None = None
        self._end_time = 0
        self._chunks: list[ChunkSeen] = []
        self._metadata: list[tuple[int, int, str]] = []  # offset, length, name
        self._attachments: list[AttachmentSeen] = []

    @property
    def counts(self) -> dict[int, int]:
        """Messages read per channel (channels with none left out)."""
        return {cid: state[0] for cid, state in self._state.items() if state[0]}

    def _times(self, first: int, last: int) -> None:
        if self._first_time is None or first < self._first_time:
            self._first_time = first
        self._end_time = max(self._end_time, last)

    def _head(self, pos: int, region: str, records: int) -> tuple[int, int]:
        """Opcode and end of the record at ``pos`` (its length checked against the file)."""
        size = self.size
        if pos >= size:
            raise LogDamage(
                pos,
                region,
                f"the file ends here, after {records} complete records, without "
                + (
                    "the rest of the summary and the footer"
                    if region.startswith("the summary")
                    else "the DataEnd record, the summary and the footer"
                )
                + " (truncated: a crash or a cut copy)",
            )
        if pos + HEAD.size > size:
            raise LogDamage(
                pos,
                region,
                f"the file ends {size - pos} bytes into the opcode and length of a record "
                "(truncated: a crash or a cut copy)",
            )
        opcode, length = HEAD.unpack_from(self.data, pos)
        if opcode not in RECORD_NAMES:
            raise LogDamage(
                pos,
                region,
                f"record opcode 0x{opcode:02X}, which no MCAP record has (length field {length})",
            )
        end = pos + HEAD.size + length
        if end > size:
            raise LogDamage(
                pos,
                region,
                f"a {opcode_name(opcode)} record of {length} bytes, but the file ends "
                f"{size - pos - HEAD.size} bytes into it (truncated: a crash or a cut copy; "
                "or its length field is damaged)",
            )
        return opcode, end

    @staticmethod
    def _misplaced(opcode: int, length: int, section: str) -> str:
        return (
            f"a {opcode_name(opcode)} record (length {length}), which has no place in the {section}"
        )

    def _parse(self, parse: Callable[[Fields], _R], pos: int, end: int, region: str) -> _R:
        """``parse`` (a body reader above) over the body of the record at ``pos``."""
        return parse_body(self.data, parse, pos, pos + HEAD.size, end, region)
