"""Reading a recorded run back: an MCAP log written by :class:`~hil.logs.record.McapRecorder`.

:func:`read_log` reads it and verifies all of it (:mod:`hil.logs.log_verify`: every record's
opcode and length, every CRC, the indexes, the statistics, log times and sequence numbers per
channel): the metadata records and every raw frame of the ``/can/<bus>/frames`` channels, in
file order. A damaged file is read up to its first damage; :attr:`LogContents.error` then says
where (byte offset, region), what was read there and how many frames before it. A crash loses
at most the open chunk.
"""

from __future__ import annotations

import hashlib
import mmap
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from mcap.records import Metadata

from hil.errors import HilError
from hil.logs.log_verify import LogDamage, VerifyingReader
from hil.protocol.codec import Protocol

FRAMES_TOPIC_SUFFIX = "/frames"


@dataclass(frozen=True)
class ReadError:
    """Where reading a damaged log stopped, and what it read there
    (:class:`hil.logs.log_verify.LogDamage`)."""

    path: Path
    offset: int  # bytes: where the damage was read (the start of the record holding it)
    size: int  # bytes in the file
    frames: int  # raw frames read and verified before the damage (those of whole chunks)
    region: str
    detail: str
    not_mcap: bool = False  # the file is not an MCAP file at all (empty, another format)

    def __str__(self) -> str:
        if self.not_mcap:
            return (
                f"log '{self.path}' is not an MCAP file ({self.detail}); a python-can log "
                "(.log .asc .blf .csv .mf4 .trc) is converted with --import OUT.mcap"
            )
        return (
            f"log '{self.path}' is damaged at byte {self.offset} of {self.size}, in "
            f"{self.region}: {self.detail}; {self.frames} frames read and verified before it"
        )


@dataclass
class LogContents:
    """What a log holds: metadata by record name, raw frames by bus in file order.

    ``error``: the log is damaged, and ``frames`` are those before the damage (whole chunks,
    in file order); ``warnings``: harmless findings (bytes after the end of the MCAP file)."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    frames: list[tuple[str, can.Message]] = field(default_factory=list)  # (bus, frame)
    error: ReadError | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("run", {})


def message_from_record(record: Mapping[str, Any]) -> can.Message:
    """A ``can.Message`` from a ``/can/<bus>/frames`` record
    (:func:`hil.logs.record.frame_record`)."""
    return can.Message(
        timestamp=float(record["timestamp"]),
        arbitration_id=int(record["id"]),
        is_extended_id=bool(record["extended"]),
        is_fd=bool(record["fd"]),
        bitrate_switch=bool(record["brs"]),
        is_error_frame=bool(record["error"]),
        is_remote_frame=bool(record["remote"]),
        dlc=int(record["dlc"]),
        data=bytes.fromhex(record["data"]),
    )


def _frame_bus(topic: str) -> str | None:
    """The bus of a ``/can/<bus>/frames`` topic, else None."""
    if topic.startswith("/can/") and topic.endswith(FRAMES_TOPIC_SUFFIX):
        return topic[len("/can/") : -len(FRAMES_TOPIC_SUFFIX)]
    return None


def read_log(path: str | Path) -> LogContents:
    """Read an MCAP log and verify it (:mod:`hil.logs.log_verify`): every record, CRC, index and
    statistic. A damaged log is read up to its first damage: ``error`` says where and what,
    ``frames`` holds the frames of the whole chunks before it."""
    import json

    path = Path(path)
    contents = LogContents(path)
    try:
        raw = open(path, "rb")  # noqa: SIM115 - closed below
        size = os.fstat(raw.fileno()).st_size
    except OSError as exc:
        raise HilError(f"log '{path}': cannot be read ({exc.strerror})") from exc
    with raw, mmap.mmap(raw.fileno(), 0, access=mmap.ACCESS_READ) if size else _Empty() as data:
        reader = VerifyingReader(data)  # type: ignore[arg-type]
        buses: dict[int, str | None] = {}
        try:
            for item in reader.read():
                if isinstance(item, Metadata):
                    contents.metadata[item.name] = dict(item.metadata)
                    continue
                frames = []
                for channel, message in item.messages:
                    bus = buses.get(channel.id, "")
                    if bus == "":
                        bus = buses[channel.id] = _frame_bus(channel.topic)
                    if bus is None:
                        continue
                    try:
                        msg = message_from_record(json.loads(message.data))
                    except (ValueError, KeyError, TypeError) as exc:
                        raise LogDamage(
                            item.offset,
                            item.region,
                            f"message {message.sequence} on '{channel.topic}' is not a frame "
                            f"record ({type(exc).__name__}: {exc})",
                        ) from None
                    frames.append((bus, msg))
                contents.frames.extend(frames)
        except LogDamage as damage:
            contents.error = ReadError(
                path, damage.offset, size, len(contents.frames), damage.region, damage.detail,
                damage.not_mcap,
            )  # fmt: skip
        contents.warnings = [f"warning: log '{path}': {w}" for w in reader.warnings]
    return contents


class _Empty(bytes):
    """An empty file's contents (mmap cannot map 0 bytes), as a context manager."""

    def __enter__(self) -> bytes:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


# --- DBC version -----------------------------------------------------------------------------
def dbc_sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def current_dbc_sha256(protocol: Protocol) -> str:
    return dbc_sha256(Path(protocol.source).read_text(encoding="utf-8"))
