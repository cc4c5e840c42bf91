"""Export to and import from the log formats python-can reads and writes.

:func:`export_log` writes the raw frames with python-can's writers (``can.Logger`` picks one by
the suffix: ``.log`` candump -L, ``.asc``, ``.blf``, ``.csv``; ``.mf4`` and ``.trc``: python-can's
writers as subclassed in :mod:`hil.logs.mf4_trc`); :func:`import_log` reads any
``can.LogReader`` format into an MCAP with raw and decoded channels.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import can

from hil.errors import LogDamagedError
from hil.logs.log_read import dbc_sha256
from hil.logs.mf4_trc import Mf4Writer, TrcWriter, mf4_problem
from hil.logs.record import McapRecorder
from hil.mf4_deferred import load_mf4
from hil.protocol.codec import Decoded, Protocol

DEFAULT_BUS = "log"
EXPORT_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".mf4", ".trc")
"""The formats ``replay --export`` writes (python-can's writers; ``--import`` reads these and
any other format ``can.LogReader`` knows)."""
FORMATS_WITHOUT_FD = (".csv",)
"""python-can's CSV has no FD/BRS columns: on import, a frame whose identifier and length match
a DBC message takes the DBC's FD and BRS flags (any other frame stays classical)."""


def writer_for(out: str | Path) -> Any:
    """python-can's writer of ``out``'s format (:data:`EXPORT_SUFFIXES`): ``can.Logger`` picks
    it by the suffix; MF4 and TRC are :mod:`hil.logs.mf4_trc`'s subclasses."""
    suffix = Path(out).suffix.lower()
    if suffix == ".mf4":
        load_mf4()  # deferred at `import hil` (hil.mf4_deferred); without asammdf: refused
        return Mf4Writer(str(out))
    if suffix == ".trc":
        return TrcWriter(str(out))
    return can.Logger(str(out))  # type: ignore[abstract]


def format_problem(path: str | Path, option: str, suffixes: tuple[str, ...]) -> str | None:
    """Why ``path`` (given with ``option``) is no log this command can write or read: an
    unknown suffix, or MF4 without asammdf; None if it is one."""
    suffix = Path(path).suffix.lower()
    if suffix not in suffixes:
        return (
            f"{option} {str(path)!r}: unknown format {suffix or '(none)'!r}: name a file ending "
            f"in {', '.join(suffixes)}"
        )
    if suffix == ".mf4" and (problem := mf4_problem()) is not None:
        return f"{option} {str(path)!r}: {problem}"
    return None


def export_log(frames: Iterable[tuple[str, can.Message]], out: str | Path) -> int:
    """Write raw frames with python-can's writer of the format (:func:`writer_for`); returns
    the number written (a TRC file leaves error frames out: :mod:`hil.logs.mf4_trc`)."""
    count = 0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with writer_for(out) as writer:
        for bus, msg in frames:
            msg.channel = bus
            writer.on_message_received(msg)
            count += 1
    return count - getattr(writer, "error_frames_left_out", 0)


def import_log(
    source: str | Path,
    out: str | Path,
    *,
    protocol: Protocol | None = None,
    bus_name: str | None = None,
) -> int:
    """Read any ``can.LogReader`` format into an MCAP with raw and decoded channels (bus name:
    ``bus_name``, else the frame's channel as the format gives it, else ``log``); returns the
    number of frames. A source that python-can cannot read to its end, or a BLF file whose
    size is not the one its header gives, raises :class:`~hil.errors.LogDamagedError` naming
    the frames read (they are in ``out``). (The text formats carry no check of their own: a
    file cut at the end of a line reads as a shorter log.)"""
    protocol = protocol or Protocol.load()
    decoder = protocol.decoder()
    units = {lay.name: {s.name: s.unit for s in lay.signals} for lay in protocol.messages}
    dbc_text = Path(protocol.source).read_text(encoding="utf-8")
    count = 0
    suffix = Path(source).suffix.lower()
    infer_fd = suffix in FORMATS_WITHOUT_FD
    # ASC stores times relative to a start given to the millisecond: absolute ones from it
    options: dict[str, Any] = {"relative_timestamp": False} if suffix == ".asc" else {}
    if suffix == ".mf4":
        load_mf4()  # deferred at `import hil` (hil.mf4_deferred)
    reader = can.LogReader(str(source), **options)  # before the output: an unknown format
    with (
        reader,
        McapRecorder(
            out,
            metadata={"imported_from": str(source), "dbc_sha256": dbc_sha256(dbc_text)},
            dbc_text=dbc_text,
        ) as recorder,
    ):
        for msg in _frames_of(reader, source, out):
            if msg.is_fd and not msg.is_remote_frame:
                msg.dlc = len(msg.data)  # TRC gives the data length code, the others the length
            if infer_fd:
                layout = None if msg.is_extended_id else protocol.by_id(msg.arbitration_id)
                if layout is not None and len(msg.data) == layout.length:
                    msg.is_fd, msg.bitrate_switch = layout.is_fd, layout.bitrate_switch
            bus = bus_name or (str(msg.channel) if msg.channel is not None else DEFAULT_BUS)
            recorder.record_frame(bus, msg)
            result = decoder.decode(msg)
            if isinstance(result, Decoded):
                recorder.record_signals(
                    f"/can/{bus}/{result.name}",
                    msg.timestamp,
                    {k: float(v) for k, v in result.values.items()},
                    units.get(result.name),
                )
            count += 1
    declared = getattr(reader, "file_size", 0) if suffix == ".blf" else 0
    if declared and declared != os.path.getsize(source):
        raise LogDamagedError(
            f"log '{source}' is damaged: its BLF header gives {declared} bytes, the file has "
            f"{os.path.getsize(source)} (truncated, or bytes added); the {count} frames read "
            f"were imported into '{out}'"
        )
    return count


def _frames_of(
    reader: Iterable[can.Message], source: str | Path, out: str | Path
) -> Iterator[can.Message]:
    """The frames of a ``can.LogReader``; what its parser raises (each format's own errors:
    ValueError, UnicodeDecodeError, zlib.error, struct.error, ...) as a damaged log."""
    frames = iter(reader)
    count = 0
    while True:
        try:
            msg = next(frames)
        except StopIteration:
            return
        except Exception as exc:  # a third-party parser: any error of it is damage
            what = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise LogDamagedError(
                f"log '{source}' is damaged after frame {count} (python-can's reader of its "
                f"format: {what}); the {count} frames before it were imported into '{out}'"
            ) from exc
        count += 1
        yield msg
