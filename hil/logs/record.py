"""MCAP recording of a run: raw frames, decoded signals, ground truth, metadata.

Channels (all JSON-encoded with a JSON schema, so Foxglove's Plot panel reads them directly):

* ``/can/<bus>/frames``: every raw frame seen on a bus: timestamp, id, flags, data (hex);
* ``/can/<bus>/<MESSAGE>``: the decoded physical signals of each DBC message;
* ``/emulator/truth``: the emulator's ground-truth pose and twist (the plant's state);
* with a scene attached (:mod:`hil.logs.foxglove_scene`), ``/tf`` and ``/scene``: the platform
  for Foxglove's 3D panel, protobuf-encoded with Foxglove's schemas;
* anything else a caller registers with :meth:`McapRecorder.channel` (JSON) or
  :meth:`McapRecorder.binary_channel` (any encoding).

With ``live`` (:class:`hil.logs.foxglove_live.FoxgloveLive`) every channel is also served, as it
is written, over Foxglove's WebSocket protocol.

Metadata records hold the run configuration, the DBC text and the project version. Chunks are
small (``chunk_size``), so a crash loses at most the last chunk; :meth:`close` is idempotent.

Every CRC MCAP has is written: each chunk's (over its uncompressed records), the data
section's (the DataEnd record: everything from the file's start, metadata and message indexes
included) and the summary's (the footer), so that :mod:`hil.logs.log_verify` can check every byte.
Each channel's messages are numbered from 0 (``sequence``) and their log times never go
backwards: a record is logged at its own time stamp, or at the channel's previous log time
when its stamp is earlier (a frame received before one the process sent, stamped with the
bus's earlier receive time); the record itself keeps its time stamp.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import can
from mcap.writer import CompressionType

from hil import __version__
from hil.errors import ConfigError
from hil.logs.mcap_writer import ChunkWriter
from hil.protocol.codec import Decoded, Protocol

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
        "dir": {
            "type": "string",
            "description": "rx: received, tx: sent by the recording process; absent: a tap",
        },
    },
}

DEFAULT_CHUNK_SIZE = 16 * 1024
"""Bytes per chunk: at the FD profile's 1 kHz about 0.1 s of traffic, the most a crash loses."""


def frame_record(
    msg: can.Message, cycle: int = -1, *, timestamp: float | None = None
) -> dict[str, Any]:
    """The JSON record of one raw frame (``timestamp``: instead of the frame's own)."""
    return {
        "timestamp": msg.timestamp if timestamp is None else timestamp,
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


_BOOL = ("false", "true")
_DIRECTION = {None: "}", "rx": ', "dir": "rx"}', "tx": ', "dir": "tx"}'}
_float_repr = float.__repr__


def frame_json(
    msg: can.Message,
    cycle: int = -1,
    *,
    timestamp: float | None = None,
    direction: str | None = None,
) -> bytes:
    """``json.dumps`` of :func:`frame_record` (with ``"dir"`` when ``direction`` is given),
    byte for byte, in one format instead of a dict and the encoder: a third of the time."""
    stamp = msg.timestamp if timestamp is None else timestamp
    tail = _DIRECTION.get(direction)
    if (
        tail is None
        or type(stamp) is not float
        or not math.isfinite(stamp)
        or type(cycle) is not int
    ):
        record = frame_record(msg, cycle, timestamp=timestamp)
        if direction is not None:
            record["dir"] = direction
        return json.dumps(record).encode()
    return (
        f'{{"timestamp": {_float_repr(stamp)}, "id": {int(msg.arbitration_id)}, '
        f'"extended": {_BOOL[bool(msg.is_extended_id)]}, "fd": {_BOOL[bool(msg.is_fd)]}, '
        f'"brs": {_BOOL[bool(msg.bitrate_switch)]}, "error": {_BOOL[bool(msg.is_error_frame)]}, '
        f'"remote": {_BOOL[bool(msg.is_remote_frame)]}, "dlc": {int(msg.dlc)}, '
        f'"data": "{msg.data.hex()}", "cycle": {cycle}{tail}'
    ).encode()


def signals_json(
    template: tuple[tuple[str, ...], str], log_time_s: float, signals: Mapping[str, float]
) -> bytes:
    """``json.dumps({"log_time_s": log_time_s, **signals})`` byte for byte, through the
    record's ``template`` (:func:`signals_template`) when its names are the template's and
    every value is a finite float (written as ``json`` writes a float, ``float.__repr__``);
    anything else (an int, a bool, a NaN, other names) through ``json.dumps``."""
    keys, fmt = template
    if tuple(signals) == keys:
        return _fill(fmt, log_time_s, signals)
    return json.dumps({"log_time_s": log_time_s, **signals}).encode()


def _fill(fmt: str, log_time_s: float, signals: Mapping[str, float]) -> bytes:
    """:func:`signals_json` once the names are known to be the format's."""
    try:
        if math.isfinite(log_time_s + sum(signals.values())):
            return (fmt % (_float_repr(log_time_s), *map(_float_repr, signals.values()))).encode()
    except TypeError:  # a value that is not a float
        pass
    return json.dumps({"log_time_s": log_time_s, **signals}).encode()


def signals_template(signals: Mapping[str, float]) -> tuple[tuple[str, ...], str]:
    """The names of a signals record and its format, ``{"log_time_s": %s, "NAME": %s, ...}``
    (each name quoted as ``json`` quotes it)."""
    keys = tuple(signals)
    fields = "".join(", " + json.dumps(k).replace("%", "%%") + ": %s" for k in keys)
    return keys, '{"log_time_s": %s' + fields + "}"


def _schema_for(title: str, fields: Mapping[str, str]) -> dict[str, Any]:
    props: dict[str, Any] = {"log_time_s": {"type": "number"}}
    for name, unit in fields.items():
        props[name] = {"type": "number", "description": unit}
    return {"type": "object", "title": title, "properties": props}


def _open_log(path: Path) -> IO[bytes]:
    """The log file, created with its directory; a path that cannot be written is a
    configuration error (found when the run starts, before any frame)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return open(path, "wb")  # closed in McapRecorder.close()
    except OSError as exc:
        raise ConfigError(
            f"recording '{path}': cannot write it ({exc.strerror or exc}): name a file in a "
            "writable directory"
        ) from exc


class Discard:
    """Where a recorder without a file writes (``path`` None: a live view only): it counts
    the bytes, so that the writer's offsets are what they would be in a file, and keeps
    nothing."""

    def __init__(self) -> None:
        self.size = 0

    def write(self, data: bytes) -> int:
        self.size += len(data)
        return len(data)

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


class McapRecorder:
    """Writes one run to an MCAP file (``path`` None: to no file, for a live view only); a
    context manager, safe to close twice."""

    def __init__(
        self,
        path: str | Path | None,
        *,
        metadata: Mapping[str, str] | None = None,
        dbc_text: str | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        live: Any = None,
        own_live: bool = False,
    ) -> None:
        self.path = None if path is None else Path(path)
        self._stream: IO[bytes] | Discard
        if self.path is None:  # a live view only: the same records, served and not kept
            self._stream = Discard()
        else:
            self._stream = _open_log(self.path)
        self._writer = ChunkWriter(
            self._stream,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._writer.start(profile="", library=f"stewart-hil {__version__}")
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._log_time_ns: dict[int, int] = {}  # the last log time of each channel
        self._frame_channels: dict[str, int] = {}  # bus name -> its frames channel
        self._templates: dict[int, tuple[tuple[str, ...], str]] = {}  # signals records' formats
        self.frames_recorded: dict[str, int] = {}
        self.messages_recorded = 0
        self._closed = False
        self.scene: Any = None  # a hil.logs.foxglove_scene.FoxgloveScene, once attached
        self.live: Any = live  # a hil.logs.foxglove_live.FoxgloveLive, or None
        self._own_live = own_live  # close() stops it too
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
            name = str(schema.get("title", topic))
            cid = self.binary_channel(
                topic, name, "jsonschema", json.dumps(schema).encode(), "json"
            )
        return cid

    def binary_channel(
        self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, encoding: str
    ) -> int:
        """Register (once) a channel of any encoding (``protobuf``, ...) with its schema."""
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._writer.register_schema(
                name=schema_name, encoding=schema_encoding, data=schema_data
            )
            cid = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=sid
            )
            self._channels[topic] = cid
            self._sequence[cid] = 0
            self._log_time_ns[cid] = 0
            if self.live is not None:
                self.live.channel(cid, topic, schema_name, schema_encoding, schema_data, encoding)
        return cid

    def write(self, channel_id: int, log_time_s: float, record: Mapping[str, Any]) -> None:
        """One record on a channel, logged at ``log_time_s`` (or at the channel's last log
        time, if that is later: log times never go backwards within a channel)."""
        self.write_bytes(channel_id, round(log_time_s * 1e9), json.dumps(record).encode())

    def write_bytes(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        """One encoded message on a channel (log times never go backwards, as :meth:`write`)."""
        ns = max(log_time_ns, self._log_time_ns[channel_id])
        self._log_time_ns[channel_id] = ns
        seq = self._sequence[channel_id]
        self._sequence[channel_id] = seq + 1
        self._writer.add_message(channel_id, log_time=ns, data=data, publish_time=ns, sequence=seq)
        self.messages_recorded += 1
        if self.live is not None:
            self.live.log(channel_id, data, ns)

    # --- convenience -------------------------------------------------------------------------
    def record_frame(
        self,
        bus_name: str,
        msg: can.Message,
        cycle: int = -1,
        *,
        timestamp: float | None = None,
        direction: str | None = None,
    ) -> None:
        cid = self._frame_channels.get(bus_name)
        if cid is None:
            cid = self._frame_channels[bus_name] = self.channel(
                f"/can/{bus_name}/frames", FRAME_SCHEMA
            )
        stamp = msg.timestamp if timestamp is None else timestamp
        data = frame_json(msg, cycle, timestamp=timestamp, direction=direction)
        self.write_bytes(cid, round(stamp * 1e9), data)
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
        template = self._templates.get(cid)
        if template is None or template[0] != tuple(signals):  # the names compared once
            template = self._templates[cid] = signals_template(signals)
        self.write_bytes(cid, round(log_time_s * 1e9), _fill(template[1], log_time_s, signals))
        if self.scene is not None:
            self.scene.on_signals(topic, log_time_s, signals)

    # --- lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()
            if self._own_live:
                self.live.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


TRUTH_UNITS = {"X": "m", "Y": "m", "Z": "m", "alpha": "rad", "beta": "rad", "gamma": "rad"}


def record_truth(recorder: Any, t_s: float, pose: Any) -> None:
    """The emulator's ground-truth pose on ``/emulator/truth`` (of a :class:`McapRecorder`, or
    through a :class:`hil.logs.record_process.RecordingProcess`'s pipe)."""
    if not isinstance(recorder, McapRecorder):
        recorder.record_truth(t_s, pose)
        return
    recorder.record_signals(
        "/emulator/truth", t_s, dict(zip(TRUTH_UNITS, pose.tolist(), strict=True)), TRUTH_UNITS
    )
    if recorder.scene is not None:
        recorder.scene.on_truth(t_s, pose)


class FrameRecorder:
    """What a participant process records of its own bus: every frame it receives (``rx``)
    and every frame it sends (``tx``), raw on ``/can/<bus>/frames`` and decoded per message
    on ``/can/<bus>/<MESSAGE>``. Attached to :class:`hil.node.transmit.GuardedBus` as its ``tap``.

    A received frame keeps its bus timestamp; a sent frame is stamped with the wall time
    (``time.time()``) right after the bus accepted it (a frame the drop policy dropped was
    not sent and is not recorded). ``received + sent == recorded`` (the frame counters)."""

    def __init__(self, recorder: McapRecorder, protocol: Protocol, bus_name: str) -> None:
        self.recorder = recorder
        self.bus_name = bus_name
        self.decoder = protocol.decoder()
        self.received = 0
        self.sent = 0
        self._units = {lay.name: {s.name: s.unit for s in lay.signals} for lay in protocol.messages}

    def __call__(self, msg: can.Message, direction: str) -> None:
        self.write(msg, direction, time.time() if direction == "tx" else msg.timestamp)

    def write(self, msg: can.Message, direction: str, stamp: float) -> None:
        """Record one frame with its time stamp (the bus's, or when it was sent)."""
        if direction == "tx":
            self.sent += 1
        else:
            self.received += 1
        self.recorder.record_frame(self.bus_name, msg, timestamp=stamp, direction=direction)
        result = self.decoder.decode(msg)
        if isinstance(result, Decoded):
            self.recorder.record_signals(
                f"/can/{self.bus_name}/{result.name}",
                stamp,
                {k: float(v) for k, v in result.values.items()},
                self._units.get(result.name),
            )

    def stats(self) -> dict[str, int]:
        return {
            "frames_received": self.received,
            "frames_sent": self.sent,
            "frames_recorded": self.recorder.frames_recorded.get(self.bus_name, 0),
            "messages_recorded": self.recorder.messages_recorded,
        }
