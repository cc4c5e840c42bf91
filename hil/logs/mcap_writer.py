"""mcap's :class:`mcap.writer.Writer` with a cheaper :meth:`ChunkWriter.add_message`.

The stock ``add_message`` builds a ``Message`` dataclass, then writes it field by field
(six ``struct.pack`` calls, a seek back for the record length) and keeps the chunk's index
and the file's statistics in several more calls: about 20 us a message, half of what
recording a CAN frame costs (``make bench-record``). Here the same record is one
``struct.pack`` of its fixed part and one write, the same indexes and statistics are kept
in the writer's own objects, and a chunk's message index is one pack too; everything else
(chunks, compression, every CRC, the summary) is mcap's own code.

The bytes written are the stock writer's, byte for byte: ``tests/test_mcap_writer.py``
writes the same messages through both and compares the files. The fast path reaches into
the writer's private state (``_Writer__statistics``, ``_Writer__chunk_builder``, ...); if an
mcap release renames it, the writer falls back to the stock ``add_message`` (:attr:`fast`
is then False, which that test also checks, so the change is seen, not silently slower).
"""

from __future__ import annotations

import struct
from itertools import chain
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""opcode, record length, channel id, sequence, log time, publish time (then the data)."""
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_OPCODE = int(Opcode.MESSAGE)
_INDEX_OPCODE = int(Opcode.MESSAGE_INDEX)


class _MessageIndex(MessageIndex):
    """A chunk's index of one channel, written in one pack (the stock record writes two
    ``struct.pack`` calls per message); the same record."""

    def write(self, stream: RecordBuilder) -> None:
        n = len(self.records)
        stream.write(
            struct.pack(
                f"<BQHI{2 * n}Q",
                _INDEX_OPCODE,
                2 + 4 + 16 * n,
                self.channel_id,
                16 * n,
                *chain.from_iterable(self.records),
            )
        )


class ChunkWriter(Writer):
    """A chunked :class:`mcap.writer.Writer` (the only kind this project writes) whose
    :meth:`add_message` costs one pack and one write; same arguments, same bytes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        try:
            self._stats = self._Writer__statistics  # type: ignore[attr-defined]
            self._chunk = self._Writer__chunk_builder  # type: ignore[attr-defined]
            self._chunk_limit: int = self._Writer__chunk_size  # type: ignore[attr-defined]
            self._finalize = self._Writer__finalize_chunk  # type: ignore[attr-defined]
            self._chunk.record_writer._buffer  # noqa: B018 - the buffer the records go to
            self._chunk.message_indices  # noqa: B018
        except AttributeError:
            self.fast = False
        else:
            self.fast = self._chunk is not None

    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: bytes,
        publish_time: int,
        sequence: int = 0,
    ) -> None:
        if not self.fast:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        stats = self._stats
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1

        chunk = self._chunk
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buffer = chunk.record_writer._buffer
        offset = buffer.tell()
        index = chunk.message_indices.get(channel_id)
        if not index:  # as the stock builder: a new index when there is none (or it is empty)
            index = chunk.message_indices[channel_id] = _MessageIndex(
                channel_id=channel_id, records=[]
            )
        index.records.append((log_time, offset))
        chunk.num_messages += 1
        buffer.write(
            _MESSAGE_HEAD.pack(
                _OPCODE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time
            )
        )
        buffer.write(data)
        if offset + _MESSAGE_HEAD.size + len(data) > self._chunk_limit:
            self._finalize()
