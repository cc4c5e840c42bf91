"""Reading an MCAP log record by record, verifying everything the file lets a reader check.

mcap's own readers skip what they do not know (an unknown opcode is a record of a future
version to them) and trust the summary; a log that lost a chunk to a flipped opcode, or has two
chunks swapped, reads without a word. :class:`VerifyingReader` instead walks the whole file
and refuses, at the first damage, with the byte offset, the region and what it read there
(:class:`LogDamage`). It checks:

* the magic at both ends, then that every record has an opcode of the MCAP specification
  allowed where it stands (data section, summary section, inside a chunk), a length that fits
  in the file (or the chunk) and a body whose fields fill exactly that length;
* every CRC the file has: each chunk's (over its uncompressed records), the data section's in
  the DataEnd record, the summary section's in the footer, each attachment's (a CRC field 0
  means "not computed" in MCAP: such a file, e.g. one recorded before the data-section CRC was
  turned on, is checked for everything else);
* each chunk's sizes and message time range against its records; each message index against
  the messages of its chunk; every message on a channel that a Channel record defines (its
  schema by a Schema record), its log time never before the previous one of its channel, and,
  in a log this project wrote (header library ``stewart-hil``), its sequence number the
  channel's previous one + 1 (so a lost or moved chunk shows at its first message);
* the summary: repeated schemas and channels equal to the data section's, the statistics
  (message count per channel and in all, counts of schemas, channels, chunks, metadata and
  attachments, first and last log time), every chunk index, metadata index and attachment
  index against the record it points to, the summary offsets against their groups, and the
  footer's offsets.

Bytes after the closing magic are not part of the MCAP: when everything before them verified,
they give a warning (:attr:`VerifyingReader.warnings`), not a damage.

The messages come out per chunk, once the whole chunk verified (:class:`Batch`), so that a
reader of the prefix before a damage gets whole chunks in file order, never part of a bad one.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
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

_NAMES = {op.value: op.name.title().replace("_", "") for op in Opcode}
_DATA_SECTION = {
    Opcode.SCHEMA,
    Opcode.CHANNEL,
    Opcode.MESSAGE,
    Opcode.CHUNK,
    Opcode.MESSAGE_INDEX,
    Opcode.ATTACHMENT,
    Opcode.METADATA,
    Opcode.DATA_END,
}
_SUMMARY_SECTION = {
    Opcode.SCHEMA,
    Opcode.CHANNEL,
    Opcode.STATISTICS,
    Opcode.CHUNK_INDEX,
    Opcode.ATTACHMENT_INDEX,
    Opcode.METADATA_INDEX,
    Opcode.SUMMARY_OFFSET,
    Opcode.FOOTER,
}
_IN_CHUNK = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)
_CRC_STEP = 1 << 20
MAX_CHUNK_BYTES = 1 << 30
"""The largest uncompressed chunk this reader accepts (ours are 16 kB; mcap's default 1 MiB):
a damaged size field must not make it allocate terabytes."""
_R = TypeVar("_R")


def opcode_name(opcode: int) -> str:
    """'Chunk (0x06)', or 'opcode 0x46' for a value no MCAP record has."""
    name = _NAMES.get(opcode)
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


class _ShortError(ValueError):
    """A record's fields need more bytes than its length gives."""


class _Fields:
    """The fields of one record body, read exactly: every read inside the body, and
    :meth:`done` checks that the fields filled it."""

    __slots__ = ("data", "end", "pos")

    def __init__(self, data: bytes, pos: int = 0, end: int | None = None) -> None:
        self.data = data
        self.pos = pos
        self.end = len(data) if end is None else end

    def take(self, n: int, what: str) -> bytes:
        if n > self.end - self.pos:
            raise _ShortError(f"{what} needs {n} bytes, the record has {self.end - self.pos} left")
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

    def sub(self, what: str) -> _Fields:
        """A length-prefixed (u32) array of fields, read on its own."""
        n = self.uint(4, f"the length of {what}")
        start = self.pos
        self.take(n, what)
        return _Fields(self.data, start, start + n)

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
def _header(f: _Fields) -> Header:
    return Header(profile=f.string("the profile"), library=f.string("the library"))


def _schema(f: _Fields) -> Schema:
    sid = f.uint(2, "the schema id")
    name = f.string("the schema name")
    encoding = f.string("the schema encoding")
    return Schema(id=sid, name=name, encoding=encoding, data=f.blob(4, "the schema data"))


def _channel(f: _Fields) -> Channel:
    cid = f.uint(2, "the channel id")
    schema_id = f.uint(2, "the schema id")
    topic = f.string("the topic")
    encoding = f.string("the message encoding")
    metadata = f.string_map("the channel metadata")
    return Channel(
        id=cid, schema_id=schema_id, topic=topic, message_encoding=encoding, metadata=metadata
    )


def _metadata(f: _Fields) -> Metadata:
    name = f.string("the metadata name")
    return Metadata(name=name, metadata=f.string_map(f"metadata '{name}'"))


_INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset in the chunk's records


def _message_index(f: _Fields) -> MessageIndex:
    cid = f.uint(2, "the channel id")
    entries = f.sub("the index entries")
    n = entries.end - entries.pos
    if n % _INDEX_ENTRY.size:
        raise ValueError(f"index entries of {n} bytes, not a multiple of {_INDEX_ENTRY.size}")
    raw = entries.data[entries.pos : entries.end]
    return MessageIndex(channel_id=cid, records=list(_INDEX_ENTRY.iter_unpack(raw)))


def _statistics(f: _Fields) -> Statistics:
    message_count = f.uint(8, "the message count")
    schema_count = f.uint(2, "the schema count")
    channel_count = f.uint(4, "the channel count")
    attachment_count = f.uint(4, "the attachment count")
    metadata_count = f.uint(4, "the metadata count")
    chunk_count = f.uint(4, "the chunk count")
    start = f.uint(8, "the first log time")
    end = f.uint(8, "the last log time")
    counts = f.sub("the message counts per channel")
    per_channel: dict[int, int] = {}
    while counts.pos < counts.end:
        cid = counts.uint(2, "a channel id")
        per_channel[cid] = counts.uint(8, f"the message count of channel {cid}")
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


def _chunk_index(f: _Fields) -> ChunkIndex:
    start = f.uint(8, "the first log time")
    end = f.uint(8, "the last log time")
    offset = f.uint(8, "the chunk offset")
    length = f.uint(8, "the chunk length")
    entries = f.sub("the message index offsets")
    offsets: dict[int, int] = {}
    while entries.pos < entries.end:
        cid = entries.uint(2, "a channel id")
        offsets[cid] = entries.uint(8, f"the message index offset of channel {cid}")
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


def _attachment_index(f: _Fields) -> AttachmentIndex:
    return AttachmentIndex(
        offset=f.uint(8, "the attachment offset"),
        length=f.uint(8, "the attachment length"),
        log_time=f.uint(8, "the log time"),
        create_time=f.uint(8, "the create time"),
        data_size=f.uint(8, "the data size"),
        name=f.string("the attachment name"),
        media_type=f.string("the media type"),
    )


def _metadata_index(f: _Fields) -> MetadataIndex:
    return MetadataIndex(
        offset=f.uint(8, "the metadata offset"),
        length=f.uint(8, "the metadata length"),
        name=f.string("the metadata name"),
    )


def _summary_offset(f: _Fields) -> SummaryOffset:
    return SummaryOffset(
        group_opcode=f.uint(1, "the group opcode"),
        group_start=f.uint(8, "the group start"),
        group_length=f.uint(8, "the group length"),
    )


def _footer(f: _Fields) -> Footer:
    return Footer(
        summary_start=f.uint(8, "the summary start"),
        summary_offset_start=f.uint(8, "the summary offset start"),
        summary_crc=f.uint(4, "the summary CRC"),
    )


@dataclass(frozen=True)
class _Attachment:
    offset: int
    length: int
    log_time: int
    create_time: int
    name: str
    media_type: str
    data_size: int


@dataclass
class _ChunkSeen:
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


class VerifyingReader:
    """Reads one MCAP file held in ``data`` (bytes or a read-only mmap).

    :meth:`read` yields :class:`~mcap.records.Metadata` records and :class:`Batch` es in file
    order and raises :class:`LogDamage` at the first damage; :attr:`warnings` holds what was
    found harmless (bytes after the closing magic)."""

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
        self._chunks: list[_ChunkSeen] = []
        self._metadata: list[tuple[int, int, str]] = []  # offset, length, name
        self._attachments: list[_Attachment] = []

    @property
    def counts(self) -> dict[int, int]:
        """Messages read per channel (channels with none left out)."""
        return {cid: state[0] for cid, state in self._state.items() if state[0]}

    def _times(self, first: int, last: int) -> None:
        if self._first_time is None or first < self._first_time:
            self._first_time = first
        self._end_time = max(self._end_time, last)

    # --- the walk ----------------------------------------------------------------------------
    def read(self) -> Iterator[Metadata | Batch]:
        data, size = self.data, self.size
        if size == 0:
            raise LogDamage(0, "the whole file", "the file is empty (0 bytes)", not_mcap=True)
        if data[: len(MAGIC)] != MAGIC[: min(size, len(MAGIC))]:
            raise LogDamage(
                0,
                "the file's first bytes",
                f"it begins with {bytes(data[:8])!r}, an MCAP file with {MAGIC!r}",
                not_mcap=True,
            )
        if size < len(MAGIC):
            raise LogDamage(size, "the magic", f"the file ends after {size} bytes of the magic")
        pos = len(MAGIC)
        open_chunk: _ChunkSeen | None = None  # the chunk whose message indexes may follow
        records = 0
        while True:
            opcode, end = self._head(pos, "the data section", records)
            body = pos + HEAD.size
            if records == 0 and opcode != Opcode.HEADER:
                raise LogDamage(
                    pos, "the header", f"the first record is {opcode_name(opcode)}, not a Header"
                )
            if opcode not in _DATA_SECTION and not (records == 0 and opcode == Opcode.HEADER):
                where = "the data section" if records else "the header"
                raise LogDamage(pos, where, self._misplaced(opcode, end - body, "data section"))
            records += 1
            if opcode != Opcode.MESSAGE_INDEX and open_chunk is not None:
                self._indexes_complete(open_chunk)
                open_chunk = None
            if opcode == Opcode.HEADER:
                self.header = self._parse(_header, pos, end, "the header")
                self._ours = self.header.library.split(" ")[0] == OUR_LIBRARY
            elif opcode == Opcode.CHUNK:
                open_chunk, batch = self._chunk(pos, end)
                yield batch
            elif opcode == Opcode.MESSAGE_INDEX:
                open_chunk = self._message_index(pos, end, open_chunk)
            elif opcode == Opcode.MESSAGE:
                region = f"the data section, a message outside the chunks at byte {pos}"
                message = self._message(self.data, body, end, region, pos)
                self._times(message.log_time, message.log_time)
                yield Batch(pos, region, [(self.channels[message.channel_id], message)])
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._define(self.data, opcode, body, end, "the data section", pos)
            elif opcode == Opcode.METADATA:
                region = f"the data section, metadata record {len(self._metadata) + 1}"
                record = self._parse(_metadata, pos, end, region)
                self._metadata.append((pos, end - pos, record.name))
                yield record
            elif opcode == Opcode.ATTACHMENT:
                self._attachment(pos, end)
            else:  # DataEnd
                self._data_end(pos, end)
                break
            pos = end
        self._summary(end)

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
        if opcode not in _NAMES:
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

    def _parse(self, parse: Callable[[_Fields], _R], pos: int, end: int, region: str) -> _R:
        """``parse`` (a body reader above) over the body of the record at ``pos``."""
        return _parse_body(self.data, parse, pos, pos + HEAD.size, end, region)

    # --- data section ------------------------------------------------------------------------
    def _define(self, data: bytes, opcode: int, body: int, end: int, region: str, pos: int) -> None:
        """A Schema or Channel record: registered; the same id again must be the same."""
        if opcode == Opcode.SCHEMA:
            schema: Schema = _parse_body(data, _schema, pos, body, end, region)
            if schema.id == 0:
                raise LogDamage(pos, region, "a Schema record with id 0 (reserved: no schema)")
            known = self.schemas.setdefault(schema.id, schema)
            if known != schema:
                raise LogDamage(pos, region, f"schema {schema.id} defined twice, differently")
            return
        channel: Channel = _parse_body(data, _channel, pos, body, end, region)
        if channel.schema_id != 0 and channel.schema_id not in self.schemas:
            raise LogDamage(
                pos,
                region,
                f"channel {channel.id} '{channel.topic}' names schema {channel.schema_id}, "
                "which no Schema record before it defines",
            )
        known_channel = self.channels.setdefault(channel.id, channel)
        if known_channel != channel:
            raise LogDamage(
                pos, region, f"channel {channel.id} '{channel.topic}' defined twice, differently"
            )
        self._state.setdefault(channel.id, [0, 0, 0])

    def _message(self, data: bytes, body: int, end: int, region: str, pos: int) -> Message:
        """One Message record: its channel defined, its log time and sequence in order."""
        if end - body < MESSAGE_HEAD.size:
            raise LogDamage(
                pos,
                region,
                f"a Message record of {end - body} bytes, shorter than its "
                f"{MESSAGE_HEAD.size} bytes of fixed fields",
            )
        cid, sequence, log_time, publish_time = MESSAGE_HEAD.unpack_from(data, body)
        state = self._state.get(cid)
        if state is None:
            raise LogDamage(
                pos,
                region,
                f"a message on channel {cid}, which no Channel record before it defines",
            )
        count, last, expected = state
        if log_time < last:
            raise LogDamage(
                pos,
                region,
                f"a message on '{self.channels[cid].topic}' logged at {log_time} ns, before the "
                f"channel's previous message ({last} ns): messages out of order",
            )
        if self._ours and sequence != expected:
            raise LogDamage(
                pos,
                region,
                f"a message on '{self.channels[cid].topic}' with sequence number {sequence} "
                f"where {expected} comes next: "
                + (
                    f"{sequence - expected} messages missing"
                    if sequence > expected
                    else "messages out of order or repeated"
                ),
            )
        state[0], state[1], state[2] = count + 1, log_time, sequence + 1
        return Message(
            channel_id=cid,
            sequence=sequence,
            log_time=log_time,
            publish_time=publish_time,
            data=data[body + MESSAGE_HEAD.size : end],
        )

    def _chunk(self, pos: int, end: int) -> tuple[_ChunkSeen, Batch]:
        number = len(self._chunks) + 1
        region = f"the data section, chunk {number} (bytes {pos}-{end})"
        f = _Fields(self.data, pos + HEAD.size, end)
        try:
            start_time = f.uint(8, "the first log time")
            end_time = f.uint(8, "the last log time")
            usize = f.uint(8, "the uncompressed size")
            crc = f.uint(4, "the CRC")
            compression = f.string("the compression")
            records = f.blob(8, "the records")
            f.done("the Chunk record")
        except ValueError as exc:
            raise LogDamage(
                pos,
                region,
                f"a {opcode_name(Opcode.CHUNK)} record whose fields do not fit its length "
                f"{end - pos - HEAD.size}: {exc}",
            ) from None
        raw = _decompress(compression, records, usize, pos, region)
        if len(raw) != usize:
            raise LogDamage(
                pos,
                region,
                f"uncompressed size {usize} recorded, its records uncompress to {len(raw)} bytes",
            )
        if crc != 0:
            actual = zlib.crc32(raw)
            if actual != crc:
                raise LogDamage(
                    pos,
                    region,
                    f"chunk CRC 0x{crc:08X} recorded, its {usize} uncompressed bytes give "
                    f"0x{actual:08X}",
                )
        seen = _ChunkSeen(
            number, pos, end - pos, start_time, end_time, compression, len(records), usize, {}, {}
        )
        messages: list[tuple[Channel, Message]] = []
        i = 0
        while i < usize:
            where = f"{region}, byte {i} of its uncompressed records"
            if i + HEAD.size > usize:
                raise LogDamage(
                    pos, where, f"{usize - i} bytes left, too few for a record's opcode and length"
                )
            opcode, length = HEAD.unpack_from(raw, i)
            body, rec_end = i + HEAD.size, i + HEAD.size + length
            if opcode not in _IN_CHUNK:
                raise LogDamage(
                    pos,
                    where,
                    f"a record with {opcode_name(opcode)} (length {length}): a chunk holds only "
                    "Schema, Channel and Message records",
                )
            if rec_end > usize:
                raise LogDamage(
                    pos,
                    where,
                    f"a {opcode_name(opcode)} record of {length} bytes, but the chunk's records "
                    f"end {usize - body} bytes into it",
                )
            if opcode == Opcode.MESSAGE:
                message = self._message(raw, body, rec_end, where, pos)
                messages.append((self.channels[message.channel_id], message))
                seen.entries.setdefault(message.channel_id, []).append((message.log_time, i))
            else:
                self._define(raw, opcode, body, rec_end, where, pos)
            i = rec_end
        if messages:
            times = [m.log_time for _, m in messages]
            first, last = min(times), max(times)
            if (start_time, end_time) != (first, last):
                raise LogDamage(
                    pos,
                    region,
                    f"message times {start_time}-{end_time} ns recorded, its messages are logged "
                    f"{first}-{last} ns",
                )
            self._times(first, last)
        self._chunks.append(seen)
        return seen, Batch(pos, region, messages)

    def _message_index(self, pos: int, end: int, chunk: _ChunkSeen | None) -> _ChunkSeen:
        if chunk is None:
            raise LogDamage(
                pos,
                "the data section",
                "a MessageIndex record that does not follow a chunk (or its other indexes)",
            )
        region = f"the data section, a message index of chunk {chunk.number}"
        index: MessageIndex = self._parse(_message_index, pos, end, region)
        cid = index.channel_id
        if cid in chunk.indexes:
            raise LogDamage(pos, region, f"a second message index for channel {cid}")
        wanted = chunk.entries.get(cid)
        if wanted is None:
            raise LogDamage(
                pos, region, f"an index of channel {cid}, which has no message in the chunk"
            )
        if index.records != wanted:
            got = len(index.records)
            raise LogDamage(
                pos,
                region,
                f"{got} entries for channel {cid} that do not match its {len(wanted)} messages "
                "in the chunk (log times and offsets)",
            )
        chunk.indexes[cid] = pos
        chunk.index_length += end - pos
        return chunk

    def _indexes_complete(self, chunk: _ChunkSeen) -> None:
        missing = sorted(set(chunk.entries) - set(chunk.indexes))
        if chunk.indexes and missing:
            raise LogDamage(
                chunk.offset + chunk.length,
                f"the data section, the message indexes of chunk {chunk.number}",
                f"no message index for channel(s) {', '.join(map(str, missing))} of the chunk",
            )

    def _attachment(self, pos: int, end: int) -> None:
        region = f"the data section, attachment {len(self._attachments) + 1}"
        f = _Fields(self.data, pos + HEAD.size, end)
        try:
            log_time = f.uint(8, "the log time")
            create_time = f.uint(8, "the create time")
            name = f.string("the name")
            media_type = f.string("the media type")
            size = len(f.blob(8, "the data"))
            crc_at = f.pos
            crc = f.uint(4, "the CRC")
            f.done("the Attachment record")
        except ValueError as exc:
            raise LogDamage(pos, region, str(exc)) from None
        if crc != 0:
            actual = zlib.crc32(self.data[pos + HEAD.size : crc_at])
            if actual != crc:
                raise LogDamage(
                    pos,
                    region,
                    f"attachment CRC 0x{crc:08X} recorded, its bytes give 0x{actual:08X}",
                )
        self._attachments.append(
            _Attachment(pos, end - pos, log_time, create_time, name, media_type, size)
        )

    def _data_end(self, pos: int, end: int) -> None:
        f = _Fields(self.data, pos + HEAD.size, end)
        try:
            crc = f.uint(4, "the data section CRC")
            f.done("the DataEnd record")
        except ValueError as exc:
            raise LogDamage(pos, "the DataEnd record", str(exc)) from None
        if crc == 0:
            return  # not computed (a log written before the data-section CRC was turned on)
        actual = 0
        for start in range(0, pos, _CRC_STEP):
            actual = zlib.crc32(self.data[start : min(pos, start + _CRC_STEP)], actual)
        if actual != crc:
            raise LogDamage(
                pos,
                f"the data section (bytes 0-{pos})",
                f"data-section CRC 0x{crc:08X} recorded in the DataEnd record, the bytes give "
                f"0x{actual:08X}: bytes outside the chunks' checked records changed (the "
                "header, a metadata record, a message index or a chunk's own fields)",
            )

    # --- summary section and footer ----------------------------------------------------------
    def _summary(self, start: int) -> None:
        """From the end of the DataEnd record: the summary records, the footer, the magic."""
        groups: list[tuple[int, int, int]] = []  # opcode, start, end of each run of records
        statistics: tuple[int, Statistics] | None = None
        chunk_indexes: list[tuple[int, ChunkIndex]] = []
        metadata_indexes: list[tuple[int, MetadataIndex]] = []
        attachment_indexes: list[tuple[int, AttachmentIndex]] = []
        offsets: list[tuple[int, SummaryOffset]] = []
        summary_channels: dict[int, Channel] = {}
        summary_schemas: dict[int, Schema] = {}
        pos = start
        records = 0
        while True:
            opcode, end = self._head(pos, "the summary section", records)
            if opcode not in _SUMMARY_SECTION:
                raise LogDamage(
                    pos, "the summary section", self._misplaced(opcode, end - pos - 9, "summary")
                )
            if opcode == Opcode.FOOTER:
                break
            records += 1
            if groups and groups[-1][0] == opcode and groups[-1][2] == pos:
                groups[-1] = (opcode, groups[-1][1], end)
            else:
                groups.append((opcode, pos, end))
            region = f"the summary section, {_NAMES[opcode]} record at byte {pos}"
            if opcode == Opcode.SCHEMA:
                schema: Schema = self._parse(_schema, pos, end, region)
                known_schema = self.schemas.get(schema.id)
                if known_schema is not None and known_schema != schema:
                    raise LogDamage(
                        pos, region, f"schema {schema.id} differs from the data section's"
                    )
                summary_schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel: Channel = self._parse(_channel, pos, end, region)
                known = self.channels.get(channel.id)
                if known is not None and known != channel:
                    raise LogDamage(
                        pos, region, f"channel {channel.id} differs from the data section's"
                    )
                summary_channels[channel.id] = channel
            elif opcode == Opcode.STATISTICS:
                if statistics is not None:
                    raise LogDamage(pos, region, "a second Statistics record")
                statistics = (pos, self._parse(_statistics, pos, end, region))
            elif opcode == Opcode.CHUNK_INDEX:
                chunk_indexes.append((pos, self._parse(_chunk_index, pos, end, region)))
            elif opcode == Opcode.METADATA_INDEX:
                metadata_indexes.append((pos, self._parse(_metadata_index, pos, end, region)))
            elif opcode == Opcode.ATTACHMENT_INDEX:
                attachment_indexes.append((pos, self._parse(_attachment_index, pos, end, region)))
            else:
                offsets.append((pos, self._parse(_summary_offset, pos, end, region)))
            pos = end
        footer_pos = pos
        footer: Footer = self._parse(_footer, pos, end, "the footer")
        if statistics is not None:
            self._check_statistics(*statistics, summary_channels, summary_schemas)
        self._check_chunk_indexes(chunk_indexes)
        self._check_metadata_indexes(metadata_indexes)
        self._check_attachment_indexes(attachment_indexes)
        self._check_offsets(offsets, groups, footer_pos)
        self._check_footer(footer, footer_pos, start, offsets)
        self._closing_magic(end)

    def _check_statistics(
        self,
        pos: int,
        stats: Statistics,
        summary_channels: dict[int, Channel],
        summary_schemas: dict[int, Schema],
    ) -> None:
        region = f"the summary section, the Statistics record at byte {pos}"
        channels = {**summary_channels, **self.channels}
        counts = {cid: n for cid, n in stats.channel_message_counts.items() if n}
        for cid in sorted(set(counts) | set(self.counts)):
            recorded, held = counts.get(cid, 0), self.counts.get(cid, 0)
            if recorded != held:
                channel = channels.get(cid)
                topic = f"'{channel.topic}'" if channel else f"channel {cid}"
                raise LogDamage(
                    pos,
                    region,
                    f"{recorded} messages on {topic} recorded, the data section holds {held}",
                )
        held_total = sum(self.counts.values())
        first = self._first_time or 0
        expected = (
            ("messages", stats.message_count, held_total),
            ("schemas", stats.schema_count, len({**summary_schemas, **self.schemas})),
            ("channels", stats.channel_count, len(channels)),
            ("chunks", stats.chunk_count, len(self._chunks)),
            ("metadata records", stats.metadata_count, len(self._metadata)),
            ("attachments", stats.attachment_count, len(self._attachments)),
            ("ns first log time", stats.message_start_time, first),
            ("ns last log time", stats.message_end_time, self._end_time),
        )
        for what, recorded, held in expected:
            if recorded != held:
                raise LogDamage(
                    pos, region, f"{recorded} {what} recorded, the data section has {held}"
                )

    def _check_chunk_indexes(self, indexes: list[tuple[int, ChunkIndex]]) -> None:
        if not indexes:
            return  # a writer need not index its chunks (ours always does)
        if len(indexes) != len(self._chunks):
            raise LogDamage(
                indexes[0][0],
                "the summary section, the chunk indexes",
                f"{len(indexes)} chunk indexes for the {len(self._chunks)} chunks of the data "
                "section",
            )
        for (pos, index), chunk in zip(indexes, self._chunks, strict=True):
            actual = ChunkIndex(
                message_start_time=chunk.start_time,
                message_end_time=chunk.end_time,
                chunk_start_offset=chunk.offset,
                chunk_length=chunk.length,
                message_index_offsets=dict(chunk.indexes),
                message_index_length=chunk.index_length,
                compression=chunk.compression,
                compressed_size=chunk.compressed_size,
                uncompressed_size=chunk.uncompressed_size,
            )
            if index != actual:
                differ = [k for k in vars(actual) if getattr(index, k) != getattr(actual, k)]
                raise LogDamage(
                    pos,
                    f"the summary section, the chunk index of chunk {chunk.number}",
                    "; ".join(
                        f"{k} {_short(getattr(index, k))} where the chunk at byte "
                        f"{chunk.offset} has {_short(getattr(actual, k))}"
                        for k in differ
                    ),
                )

    def _check_metadata_indexes(self, indexes: list[tuple[int, MetadataIndex]]) -> None:
        if not indexes:
            return
        if len(indexes) != len(self._metadata):
            raise LogDamage(
                indexes[0][0],
                "the summary section, the metadata indexes",
                f"{len(indexes)} metadata indexes for {len(self._metadata)} metadata records",
            )
        for n, ((pos, index), (offset, length, name)) in enumerate(
            zip(indexes, self._metadata, strict=True), 1
        ):
            if (index.offset, index.length, index.name) != (offset, length, name):
                raise LogDamage(
                    pos,
                    f"the summary section, metadata index {n}",
                    f"offset {index.offset}, length {index.length}, name '{index.name}' where "
                    f"the metadata record is at byte {offset}, {length} bytes, '{name}'",
                )

    def _check_attachment_indexes(self, indexes: list[tuple[int, AttachmentIndex]]) -> None:
        if not indexes:
            return
        if len(indexes) != len(self._attachments):
            raise LogDamage(
                indexes[0][0],
                "the summary section, the attachment indexes",
                f"{len(indexes)} attachment indexes for {len(self._attachments)} attachments",
            )
        for n, ((pos, index), att) in enumerate(zip(indexes, self._attachments, strict=True), 1):
            got = (index.offset, index.length, index.log_time, index.create_time,
                   index.data_size, index.name, index.media_type)  # fmt: skip
            want = (att.offset, att.length, att.log_time, att.create_time, att.data_size,
                    att.name, att.media_type)  # fmt: skip
            if got != want:
                raise LogDamage(
                    pos,
                    f"the summary section, attachment index {n}",
                    f"{got} where the attachment record gives {want}",
                )

    def _check_offsets(
        self,
        offsets: list[tuple[int, SummaryOffset]],
        groups: list[tuple[int, int, int]],
        footer: int,
    ) -> None:
        if not offsets:
            return
        runs = {
            (op, start, end - start) for op, start, end in groups if op != Opcode.SUMMARY_OFFSET
        }
        boundaries = {start for _, start, _ in groups} | {footer}
        covered = set()
        for pos, offset in offsets:
            key = (offset.group_opcode, offset.group_start, offset.group_length)
            empty = offset.group_length == 0 and offset.group_start in boundaries
            if key not in runs and not empty:
                raise LogDamage(
                    pos,
                    "the summary section, the summary offsets",
                    f"a group of {opcode_name(offset.group_opcode)} records at byte "
                    f"{offset.group_start}, {offset.group_length} bytes, which the summary does "
                    "not hold",
                )
            covered.add(key)
        for run in sorted(runs - covered, key=lambda r: r[1]):
            raise LogDamage(
                offsets[0][0],
                "the summary section, the summary offsets",
                f"no summary offset for the group of {opcode_name(run[0])} records at byte "
                f"{run[1]} ({run[2]} bytes)",
            )

    def _check_footer(
        self,
        footer: Footer,
        pos: int,
        summary_start: int,
        offsets: list[tuple[int, SummaryOffset]],
    ) -> None:
        has_summary = pos > summary_start
        want_start = summary_start if has_summary else 0
        want_offsets = offsets[0][0] if offsets else 0
        if (footer.summary_start, footer.summary_offset_start) != (want_start, want_offsets):
            raise LogDamage(
                pos,
                "the footer",
                f"summary start {footer.summary_start} and summary offset start "
                f"{footer.summary_offset_start} recorded, the file has them at {want_start} and "
                f"{want_offsets}",
            )
        if footer.summary_crc == 0:
            return
        crc_end = pos + HEAD.size + 16  # the footer's opcode, length and both offsets
        actual = zlib.crc32(self.data[summary_start if has_summary else pos : crc_end])
        if actual != footer.summary_crc:
            raise LogDamage(
                pos,
                f"the summary section and the footer (bytes {summary_start}-{crc_end})",
                f"summary CRC 0x{footer.summary_crc:08X} recorded in the footer, the bytes give "
                f"0x{actual:08X}",
            )

    def _closing_magic(self, pos: int) -> None:
        size = self.size
        tail = self.data[pos : pos + len(MAGIC)]
        if tail != MAGIC:
            what = (
                f"the file ends {size - pos} bytes after the footer, inside the closing magic "
                "(truncated)"
                if MAGIC.startswith(tail)
                else f"{bytes(tail)!r} where the closing magic {MAGIC!r} belongs"
            )
            raise LogDamage(pos, "the closing magic", what)
        extra = size - pos - len(MAGIC)
        if extra:
            self.warnings.append(
                f"{extra} bytes after the closing magic at byte {pos + len(MAGIC)} (not part of "
                "the MCAP file) ignored; every record before them verified"
            )


def _parse_body(
    data: bytes, parse: Callable[[_Fields], _R], pos: int, body: int, end: int, region: str
) -> _R:
    """``parse`` over ``data[body:end]``, the body of the record whose head is at ``pos``."""
    fields = _Fields(data, body, end)
    name = opcode_name(data[body - HEAD.size])
    try:
        record = parse(fields)
        fields.done(f"the {name} record")
    except ValueError as exc:
        raise LogDamage(
            pos, region, f"a {name} record whose fields do not fit its length {end - body}: {exc}"
        ) from None
    return record


def _decompress(compression: str, records: bytes, usize: int, pos: int, region: str) -> bytes:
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


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
