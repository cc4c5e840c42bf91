"""Per-message bit layouts derived from the DBC at load time, and the fast pack/unpack on them.

cantools' own encode/decode is general and slow for a 1 kHz loop. This module reads every
number it needs (start bit, length, signedness, scale, offset, minimum, maximum, length in
bytes, frame format, E2E data id) from cantools' ``Message``/``Signal`` objects once, and packs
with plain integer arithmetic. Nothing here knows an identifier or a scale; the tests check the
bytes against cantools' encode and the values against its decode.

Supported shape (refused with :class:`~hil.errors.ProtocolError` otherwise): little-endian
integer signals, no multiplexing, standard (11-bit) identifiers; an E2E-protected message has an
8-bit byte-aligned ``crc`` signal, a 4-bit ``alive_counter`` signal and an ``E2EDataId``
attribute.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

import cantools.database.can as cdb

from hil.errors import EncodeError, ProtocolError
from hil.protocol.e2e import CRC8_TABLE, CRC8_XOROUT, data_id_seed

CRC_SIGNAL = "crc"
COUNTER_SIGNAL = "alive_counter"
DATA_ID_ATTRIBUTE = "E2EDataId"
BRS_ATTRIBUTE = "CANFD_BRS"
_LEG_SUFFIX = re.compile(r"_(\d+)$")

Number = int | float


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One signal: where its raw integer sits and how it maps to the physical value.

    ``physical = raw * scale + offset`` (cantools' formula, so results are bit-identical);
    ``raw_min``/``raw_max`` are the DBC minimum/maximum in raw counts.
    """

    name: str
    start: int
    length: int
    is_signed: bool
    scale: Number
    offset: Number
    minimum: Number
    maximum: Number
    raw_min: int
    raw_max: int
    unit: str

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    def to_raw(self, value: Number) -> int:
        """cantools' rounding: ``round((value - offset) / scale)``."""
        return round((value - self.offset) / self.scale)


@dataclass(frozen=True, slots=True)
class MessageLayout:
    """One DBC message, with precomputed tables for :func:`pack` and :func:`unpack`."""

    name: str
    frame_id: int
    length: int
    is_fd: bool
    bitrate_switch: bool
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    leg: int | None
    signals: tuple[SignalLayout, ...]
    data_id: int | None
    crc_index: int | None  # byte holding the CRC (E2E messages only)
    crc_seed: int  # CRC register after the data id bytes
    # (name, start, mask, sign_bit, modulus, scale, offset, raw_min, raw_max), CRC excluded
    unpack_table: tuple[tuple[str, int, int, int, int, Number, Number, int, int], ...]
    # (name, start, mask, minimum, maximum, scale, offset, unit), CRC excluded
    pack_table: tuple[tuple[str, int, int, Number, Number, Number, Number, str], ...]

    @property
    def is_e2e(self) -> bool:
        return self.data_id is not None

    @property
    def signal_names(self) -> tuple[str, ...]:
        """Names :func:`pack` needs (every signal except the CRC, which it computes)."""
        return tuple(entry[0] for entry in self.pack_table)

    def signal(self, name: str) -> SignalLayout:
        for sig in self.signals:
            if sig.name == name:
                return sig
        raise KeyError(f"message {self.name} has no signal {name!r}")

    def label(self) -> str:
        return f"{self.name} (0x{self.frame_id:03X})"


def _raw_limit(sig: cdb.Signal, value: Number, which: str, message: str) -> int:
    raw = round((value - sig.offset) / sig.scale)
    lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    if not lo <= raw <= hi:
        raise ProtocolError(
            f"DBC message {message}: signal '{sig.name}' {which} {value} is raw {raw}, "
            f"which a {sig.length}-bit {'signed' if sig.is_signed else 'unsigned'} field "
            f"({lo}..{hi}) cannot hold"
        )
    return raw


def _signal_layout(sig: cdb.Signal, message: str) -> SignalLayout:
    where = f"DBC message {message}: signal '{sig.name}'"
    if sig.byte_order != "little_endian":
        raise ProtocolError(f"{where} is {sig.byte_order}; the fast codec supports little endian")
    if sig.is_float:
        raise ProtocolError(f"{where} is a float signal; the fast codec supports integers")
    if sig.is_multiplexer or sig.multiplexer_ids:
        raise ProtocolError(f"{where} is multiplexed; the fast codec does not support that")
    if sig.minimum is None or sig.maximum is None:
        raise ProtocolError(f"{where} has no [minimum|maximum] range; every signal needs one")
    if sig.scale == 0:
        raise ProtocolError(f"{where} has scale 0")
    return SignalLayout(
        name=sig.name,
        start=sig.start,
        length=sig.length,
        is_signed=sig.is_signed,
        scale=sig.scale,
        offset=sig.offset,
        minimum=sig.minimum,
        maximum=sig.maximum,
        raw_min=_raw_limit(sig, sig.minimum, "minimum", message),
        raw_max=_raw_limit(sig, sig.maximum, "maximum", message),
        unit=sig.unit or "",
    )


def _attribute(message: cdb.Message, name: str) -> object | None:
    attributes = message.dbc.attributes if message.dbc is not None else {}
    attribute = attributes.get(name)
    return None if attribute is None else attribute.value


def message_layout(message: cdb.Message) -> MessageLayout:
    """Build the layout of one cantools message, checking the shape the codec relies on."""
    label = f"{message.name} (0x{message.frame_id:03X})"
    if message.is_extended_frame:
        raise ProtocolError(f"DBC message {label} has an extended id; only 11-bit ids are used")
    signals = tuple(_signal_layout(sig, label) for sig in message.signals)
    names = {sig.name for sig in signals}
    data_id_value = _attribute(message, DATA_ID_ATTRIBUTE)
    has_e2e = CRC_SIGNAL in names or COUNTER_SIGNAL in names or data_id_value is not None
    data_id: int | None = None
    crc_index: int | None = None
    crc_seed = 0
    if has_e2e:
        if CRC_SIGNAL not in names or COUNTER_SIGNAL not in names or data_id_value is None:
            raise ProtocolError(
                f"DBC message {label}: E2E protection needs signals '{CRC_SIGNAL}' and "
                f"'{COUNTER_SIGNAL}' and a BA_ \"{DATA_ID_ATTRIBUTE}\" attribute; it has "
                f"signals {sorted(names)} and data id {data_id_value!r}"
            )
        crc = next(sig for sig in signals if sig.name == CRC_SIGNAL)
        counter = next(sig for sig in signals if sig.name == COUNTER_SIGNAL)
        if crc.length != 8 or crc.start % 8 or crc.is_signed:
            raise ProtocolError(f"DBC message {label}: '{CRC_SIGNAL}' must be an unsigned byte")
        if counter.length != 4 or counter.is_signed or counter.scale != 1 or counter.offset != 0:
            raise ProtocolError(
                f"DBC message {label}: '{COUNTER_SIGNAL}' must be a raw unsigned 4-bit field"
            )
        data_id = int(str(data_id_value))
        crc_index = crc.start // 8
        crc_seed = data_id_seed(data_id)
    brs_value = _attribute(message, BRS_ATTRIBUTE)
    bitrate_switch = bool(message.is_fd) and str(brs_value if brs_value is not None else 1) != "0"
    match = _LEG_SUFFIX.search(message.name)
    unpack_table = []
    pack_table = []
    for sig in signals:
        if sig.name == CRC_SIGNAL:
            continue
        sign_bit = 1 << (sig.length - 1) if sig.is_signed else 0
        unpack_table.append(
            (
                sig.name,
                sig.start,
                sig.mask,
                sign_bit,
                1 << sig.length,
                sig.scale,
                sig.offset,
                sig.raw_min,
                sig.raw_max,
            )
        )
        pack_table.append(
            (
                sig.name,
                sig.start,
                sig.mask,
                sig.minimum,
                sig.maximum,
                sig.scale,
                sig.offset,
                sig.unit,
            )
        )
    return MessageLayout(
        name=message.name,
        frame_id=message.frame_id,
        length=message.length,
        is_fd=bool(message.is_fd),
        bitrate_switch=bitrate_switch,
        senders=tuple(message.senders),
        receivers=tuple(sorted(message.receivers)),
        leg=int(match.group(1)) if match else None,
        signals=signals,
        data_id=data_id,
        crc_index=crc_index,
        crc_seed=crc_seed,
        unpack_table=tuple(unpack_table),
        pack_table=tuple(pack_table),
    )


def frame_crc(layout: MessageLayout, payload: bytes | bytearray) -> int:
    """E2E CRC of ``payload`` for ``layout`` (the CRC byte itself is skipped)."""
    table = CRC8_TABLE
    crc = layout.crc_seed
    skip = layout.crc_index
    for index, byte in enumerate(payload):
        if index != skip:
            crc = table[crc ^ byte]
    return crc ^ CRC8_XOROUT


def _limit_error(layout: MessageLayout, name: str, value: object, limit: str) -> EncodeError:
    return EncodeError(f"message {layout.label()}: signal '{name}' value {value!r} {limit}")


def pack(layout: MessageLayout, values: Mapping[str, Number]) -> bytearray:
    """Payload of ``layout`` from physical ``values`` (every signal but ``crc``), CRC filled in.

    Raises :class:`EncodeError` for a missing, unknown, non-numeric, non-finite or out-of-range
    value; nothing is saturated.
    """
    acc = 0
    for name, start, mask, minimum, maximum, scale, offset, unit in layout.pack_table:
        try:
            value = values[name]
        except KeyError:
            raise EncodeError(
                f"message {layout.label()}: signal '{name}' is missing "
                f"(needs {', '.join(layout.signal_names)})"
            ) from None
        try:
            in_range = minimum <= value <= maximum
        except TypeError:
            raise _limit_error(layout, name, value, "is not a number") from None
        if not in_range:
            if value != value:  # NaN of any float type (NumPy's float32 is not a float)
                raise _limit_error(layout, name, value, "is not a number")
            bound = (
                f"below the minimum {minimum}"
                if value < minimum
                else f"above the maximum {maximum}"
            )
            raise _limit_error(layout, name, value, f"is {bound} {unit}".rstrip())
        acc |= (round((value - offset) / scale) & mask) << start
    if len(values) > len(layout.pack_table):
        unknown = sorted(set(values) - set(layout.signal_names))
        if unknown:
            raise EncodeError(f"message {layout.label()}: no signal(s) {unknown} in the DBC")
    payload = bytearray(acc.to_bytes(layout.length, "little"))
    if layout.crc_index is not None:
        payload[layout.crc_index] = frame_crc(layout, payload)
    return payload


def unpack(
    layout: MessageLayout, payload: bytes | bytearray
) -> tuple[dict[str, Number], str | None]:
    """Physical values of every signal except ``crc``; the second item names a signal whose raw
    value is outside the DBC range (``None`` when all are in range). The payload length must
    already have been checked."""
    acc = int.from_bytes(payload, "little")
    values: dict[str, Number] = {}
    bad: str | None = None
    for (
        name,
        start,
        mask,
        sign_bit,
        modulus,
        scale,
        offset,
        raw_min,
        raw_max,
    ) in layout.unpack_table:
        raw = (acc >> start) & mask
        if raw & sign_bit:
            raw -= modulus
        if (raw < raw_min or raw > raw_max) and bad is None:
            bad = name
        values[name] = raw * scale + offset
    return values, bad
