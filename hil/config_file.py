"""Reading a configuration file's bytes: one clear refusal for anything that is not UTF-8 TOML.

Every file a user names as configuration (the parameter file, a bus profile, the run
configuration, a trajectory CSV) is read here first, so that binary bytes, UTF-16 text, an
invalid byte in a comment, a file too large to be a configuration, a nesting too deep for the
TOML parser or a syntax error all give one line that names the file and what is wrong, never a
traceback (``UnicodeDecodeError`` and ``RecursionError`` are not :class:`~hil.errors.HilError`).

The caller chooses the exception class (:class:`~hil.errors.ConfigError`, or the plant's
``ParameterError``) and the words naming the file ("parameter file", "profile file", ...).
A UTF-8 byte-order mark, as some editors write one, is skipped.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

MAX_CONFIG_BYTES = 1 << 20
"""Largest configuration file read (1 MiB; the shipped ones are below 5 KiB)."""

ErrorFactory = Callable[[str], Exception]

_UTF8_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = {b"\xff\xfe": "UTF-16 little-endian", b"\xfe\xff": "UTF-16 big-endian"}


def _where(data: bytes, offset: int) -> str:
    line = data.count(b"\n", 0, offset) + 1
    column = offset - (data.rfind(b"\n", 0, offset) + 1) + 1
    return f"line {line}, column {column} (byte offset {offset})"


def read_text(
    path: str | Path,
    what: str,
    *,
    error: ErrorFactory = ConfigError,
    max_bytes: int = MAX_CONFIG_BYTES,
) -> str:
    """The UTF-8 text of a configuration file; ``error(message)`` for anything else.

    ``what`` names the file's role in the message (``"parameter file"``)."""
    p = Path(path)
    label = f"{what} '{p}'"
    try:
        with p.open("rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{label}: cannot be read ({exc.strerror or exc})") from exc
    if len(data) > max_bytes:
        raise error(
            f"{label}: larger than {max_bytes} bytes, the limit for a configuration file "
            "(is it the right file?)"
        )
    for bom, name in _UTF16_BOMS.items():
        if data.startswith(bom):
            raise error(f"{label}: {name} text (byte-order mark); save it as UTF-8")
    if data.startswith(_UTF8_BOM):
        data = data[len(_UTF8_BOM) :]
    nul = data.find(b"\x00")
    if nul >= 0:
        raise error(
            f"{label}: a NUL byte at {_where(data, nul)}: binary data (or UTF-16), not UTF-8 text"
        )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        byte = data[exc.start]
        raise error(
            f"{label}: not UTF-8 text: byte 0x{byte:02x} at {_where(data, exc.start)} "
            f"({exc.reason}); save the file as UTF-8"
        ) from None


def read_toml(
    path: str | Path,
    what: str,
    *,
    error: ErrorFactory = ConfigError,
    max_bytes: int = MAX_CONFIG_BYTES,
) -> dict[str, Any]:
    """The parsed TOML of a configuration file (:func:`read_text`, then :mod:`tomllib`)."""
    text = read_text(path, what, error=error, max_bytes=max_bytes)
    return parse_toml(text, f"{what} '{Path(path)}'", error=error)


def parse_toml(text: str, label: str, *, error: ErrorFactory = ConfigError) -> dict[str, Any]:
    """``tomllib.loads`` with its failures as ``error("<label>: ...")`` on one line."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{label}: not valid TOML ({' '.join(str(exc).split())})") from None
    except RecursionError:
        raise error(f"{label}: not valid TOML (arrays or tables nested too deeply)") from None
