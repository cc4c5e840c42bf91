"""The MCAP summary section, the footer and the closing magic, checked against what the data
section held (:class:`SummaryChecks`, the base of :class:`hil.logs.log_verify.VerifyingReader`,
which walks the data section): repeated schemas and channels, the statistics, every chunk,
metadata and attachment index against the record it points to, the summary offsets against
their groups, the footer's offsets and CRC. The walk's state and the record heads (opcode,
length against the file), shared by both walks, are :class:`hil.logs.mcap_records.RecordWalk`."""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import TypeVar

from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Footer,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from hil.logs.mcap_records import (
    HEAD,
    MAGIC,
    RECORD_NAMES,
    SUMMARY_SECTION,
    LogDamage,
    RecordWalk,
    opcode_name,
    parse_attachment_index,
    parse_channel,
    parse_chunk_index,
    parse_footer,
    parse_metadata_index,
    parse_schema,
    parse_statistics,
    parse_summary_offset,
    short_repr,
)

_Record = TypeVar("_Record", Schema, Channel)


def _repeated(
    kind: str,
    record: _Record,
    data_section: Mapping[int, _Record],
    summary: dict[int, _Record],
    pos: int,
    region: str,
) -> None:
    """A schema or channel the summary repeats: the data section's, if that had it."""
    known = data_section.get(record.id)
    if known is not None and known != record:
        raise LogDamage(pos, region, f"{kind} {record.id} differs from the data section's")
    summary[record.id] = record


class SummaryChecks(RecordWalk):
    """The checks of the summary section and the footer, against what the walk over the data
    section kept."""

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
            if opcode not in SUMMARY_SECTION:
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
            region = f"the summary section, {RECORD_NAMES[opcode]} record at byte {pos}"
            if opcode == Opcode.SCHEMA:
                schema: Schema = self._parse(parse_schema, pos, end, region)
                _repeated("schema", schema, self.schemas, summary_schemas, pos, region)
            elif opcode == Opcode.CHANNEL:
                channel: Channel = self._parse(parse_channel, pos, end, region)
                _repeated("channel", channel, self.channels, summary_channels, pos, region)
            elif opcode == Opcode.STATISTICS:
                if statistics is not None:
                    raise LogDamage(pos, region, "a second Statistics record")
                statistics = (pos, self._parse(parse_statistics, pos, end, region))
            elif opcode == Opcode.CHUNK_INDEX:
                chunk_indexes.append((pos, self._parse(parse_chunk_index, pos, end, region)))
            elif opcode == Opcode.METADATA_INDEX:
                metadata_indexes.append((pos, self._parse(parse_metadata_index, pos, end, region)))
            elif opcode == Opcode.ATTACHMENT_INDEX:
                attachment_indexes.append(
                    (pos, self._parse(parse_attachment_index, pos, end, region))
                )
            else:
                offsets.append((pos, self._parse(parse_summary_offset, pos, end, region)))
            pos = end
        footer_pos = pos
        footer: Footer = self._parse(parse_footer, pos, end, "the footer")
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
                        f"{k} {short_repr(getattr(index, k))} where the chunk at byte "
                        f"{chunk.offset} has {short_repr(getattr(actual, k))}"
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
