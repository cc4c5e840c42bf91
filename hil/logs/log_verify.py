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

import zlib
from collections.abc import Iterator

from mcap.opcode import Opcode
from mcap.records import Channel, Message, MessageIndex, Metadata, Schema

from hil.logs.log_summary import SummaryChecks
from hil.logs.mcap_records import (
    CRC_STEP,
    DATA_SECTION,
    HEAD,
    IN_CHUNK,
    MAGIC,
    MESSAGE_HEAD,
    OUR_LIBRARY,
    AttachmentSeen,
    Batch,
    ChunkSeen,
    Fields,
    LogDamage,
    decompress,
    opcode_name,
    parse_body,
    parse_channel,
    parse_header,
    parse_message_index,
    parse_metadata,
    parse_schema,
)

__all__ = ["Batch", "LogDamage", "VerifyingReader"]


class VerifyingReader(SummaryChecks):
    """Reads one MCAP file held in ``data`` (bytes or a read-only mmap).

    :meth:`read` yields :class:`~mcap.records.Metadata` records and :class:`Batch` es in file
    order and raises :class:`LogDamage` at the first damage; :attr:`warnings` holds what was
    found harmless (bytes after the closing magic)."""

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
        open_chunk: ChunkSeen | None = None  # the chunk whose message indexes may follow
        records = 0
        while True:
            opcode, end = self._head(pos, "the data section", records)
            body = pos + HEAD.size
            if records == 0 and opcode != Opcode.HEADER:
                raise LogDamage(
                    pos, "the header", f"the first record is {opcode_name(opcode)}, not a Header"
                )
            if opcode not in DATA_SECTION and not (records == 0 and opcode == Opcode.HEADER):
                where = "the data section" if records else "the header"
                raise LogDamage(pos, where, self._misplaced(opcode, end - body, "data section"))
            records += 1
            if opcode != Opcode.MESSAGE_INDEX and open_chunk is not None:
                self._indexes_complete(open_chunk)
                open_chunk = None
            if opcode == Opcode.HEADER:
                self.header = self._parse(parse_header, pos, end, "the header")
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
                record = self._parse(parse_metadata, pos, end, region)
                self._metadata.append((pos, end - pos, record.name))
                yield record
            elif opcode == Opcode.ATTACHMENT:
                self._attachment(pos, end)
            else:  # DataEnd
                self._data_end(pos, end)
                break
            pos = end
        self._summary(end)

    # --- data section ------------------------------------------------------------------------
    def _define(self, data: bytes, opcode: int, body: int, end: int, region: str, pos: int) -> None:
        """A Schema or Channel record: registered; the same id again must be the same."""
        if opcode == Opcode.SCHEMA:
            schema: Schema = parse_body(data, parse_schema, pos, body, end, region)
            if schema.id == 0:
                raise LogDamage(pos, region, "a Schema record with id 0 (reserved: no schema)")
            known = self.schemas.setdefault(schema.id, schema)
            if known != schema:
                raise LogDamage(pos, region, f"schema {schema.id} defined twice, differently")
            return
        channel: Channel = parse_body(data, parse_channel, pos, body, end, region)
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

    def _chunk(self, pos: int, end: int) -> tuple[ChunkSeen, Batch]:
        number = len(self._chunks) + 1
        region = f"the data section, chunk {number} (bytes {pos}-{end})"
        f = Fields(self.data, pos + HEAD.size, end)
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
        raw = decompress(compression, records, usize, pos, region)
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
        seen = ChunkSeen(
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
            if opcode not in IN_CHUNK:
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

    def _message_index(self, pos: int, end: int, chunk: ChunkSeen | None) -> ChunkSeen:
        if chunk is None:
            raise LogDamage(
                pos,
                "the data section",
                "a MessageIndex record that does not follow a chunk (or its other indexes)",
            )
        region = f"the data section, a message index of chunk {chunk.number}"
        index: MessageIndex = self._parse(parse_message_index, pos, end, region)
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

    def _indexes_complete(self, chunk: ChunkSeen) -> None:
        missing = sorted(set(chunk.entries) - set(chunk.indexes))
        if chunk.indexes and missing:
            raise LogDamage(
                chunk.offset + chunk.length,
                f"the data section, the message indexes of chunk {chunk.number}",
                f"no message index for channel(s) {', '.join(map(str, missing))} of the chunk",
            )

    def _attachment(self, pos: int, end: int) -> None:
        region = f"the data section, attachment {len(self._attachments) + 1}"
        f = Fields(self.data, pos + HEAD.size, end)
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
            AttachmentSeen(pos, end - pos, log_time, create_time, name, media_type, size)
        )

    def _data_end(self, pos: int, end: int) -> None:
        f = Fields(self.data, pos + HEAD.size, end)
        try:
            crc = f.uint(4, "the data section CRC")
            f.done("the DataEnd record")
        except ValueError as exc:
            raise LogDamage(pos, "the DataEnd record", str(exc)) from None
        if crc == 0:
            return  # not computed (a log written before the data-section CRC was turned on)
        actual = 0
        for start in range(0, pos, CRC_STEP):
            actual = zlib.crc32(self.data[start : min(pos, start + CRC_STEP)], actual)
        if actual != crc:
            raise LogDamage(
                pos,
                f"the data section (bytes 0-{pos})",
                f"data-section CRC 0x{crc:08X} recorded in the DataEnd record, the bytes give "
                f"0x{actual:08X}: bytes outside the chunks' checked records changed (the "
                "header, a metadata record, a message index or a chunk's own fields)",
            )

    # --- summary section and footer ----------------------------------------------------------
