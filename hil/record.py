"""MCAP recording of a run: raw frames, decoded signals, ground truth, metadata.

Channels (all JSON-encoded with a JSON schema, so Foxglove's Plot panel reads them directly):

* ``/can/<bus>/frames``: every raw frame seen on a bus: timestamp, id, flags, data (hex);
* ``/can/<bus>/<MESSAGE>``: the decoded physical signals of each DBC message;
* ``/emulator/truth``: the emulator's ground-truth pose and twist (the plant's state);
* anything else a caller registers with :meth:`McapRecorder.channel`.

Metadata records hold the run configuration, the DBC text and the project version. Chunks are
small (``chunk_size``), so a crash loses at most the last chunk; :meth:`close` is idempotent.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import can
from mcap.writer import CompressionType, Writer

from hil import __version__

FRAME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "stewart_hil.CanFrame",
    "properties": {
        "timestamp": {"type": "number", "description": "bus timestamp, s"},
        "id": {"type": "integer"},
        "extended": {"type": "boolean"},
        "fd": {"type": "boolean"},
        "brs": {"type": "boolean"},
        "error": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "description": "payload, hex"},
        "cycle": {"type": "integer", "description": "control cycle (SYNC counter) or -1"},
    },
}

DEFAULT_CHUNK_SIZE = 16 * 1024
"""Bytes per chunk: at the FD profile's 1 kHz about 0.1 s of traffic, the most a crash loses."""


def frame_record(msg: can.Message, cycle: int = -1) -> dict[str, Any]:
    """The JSON record of one raw frame."""
    return {
        "timestamp": msg.timestamp,
        "id": msg.arbitration_id,
        "extended": msg.is_extended_id,
        "fd": msg.is_fd,
        "brs": msg.bitrate_switch,
        "error": msg.is_error_frame,
        "remote": msg.is_remote_frame,
        "dlc": msg.dlc,
        "data": bytes(msg.data).hex(),
        "cycle": cycle,
    }


def _schema_for(title: str, fields: Mapping[str, str]) -> dict[str, Any]:
    props: dict[str, Any] = {"log_time_s": {"type": "number"}}
    for name, unit in fields.items():
        props[name] = {"type": "number", "description": unit}
    return {"type": "object", "title": title, "properties": props}


class McapRecorder:
    """Writes one run to an MCAP file; a context manager, safe to close twice."""

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, str] | None = None,
        dbc_text: str | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"stewart-hil {__version__}")
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.frames_recorded: dict[str, int] = {}
        self.messages_recorded = 0
        self._closed = False
        self._writer.add_metadata("stewart-hil", {"version": __version__})
        if metadata:
            self._writer.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        if dbc_text is not None:
            self._writer.add_metadata("dbc", {"text": dbc_text})

    # --- channels ----------------------------------------------------------------------------
    def channel(self, topic: str, schema: Mapping[str, Any]) -> int:
        """Register (once) a JSON channel with its JSON schema; returns its id."""
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._writer.register_schema(
                name=str(schema.get("title", topic)),
                encoding="jsonschema",
                data=json.dumps(schema).encode(),
            )
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
            self._sequence[cid] = 0
        return cid

    def write(self, channel_id: int, log_time_s: float, record: Mapping[str, Any]) -> None:
        ns = round(log_time_s * 1e9)
        seq = self._sequence[channel_id]
        self._sequence[channel_id] = seq + 1
        self._writer.add_message(
            channel_id, log_time=ns, data=json.dumps(record).encode(), publish_time=ns, sequence=seq
        )
        self.messages_recorded += 1

    # --- convenience -------------------------------------------------------------------------
    def record_frame(self, bus_name: str, msg: can.Message, cycle: int = -1) -> None:
        cid = self.channel(f"/can/{bus_name}/frames", FRAME_SCHEMA)
        self.write(cid, msg.timestamp, frame_record(msg, cycle))
        self.frames_recorded[bus_name] = self.frames_recorded.get(bus_name, 0) + 1

    def record_signals(
        self,
        topic: str,
        log_time_s: float,
        signals: Mapping[str, float],
        units: Mapping[str, str] | None = None,
    ) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self.channel(topic, _schema_for(topic, units or {k: "" for k in signals}))
        self.write(cid, log_time_s, {"log_time_s": log_time_s, **signals})

    # --- lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
