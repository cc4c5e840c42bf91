"""Straight-line pack/unpack/CRC functions generated per message from its DBC layout.

A 1 kHz loop over six legs cannot afford a generic loop over signal tables (about 6 us per
frame). At load time this module writes, for every message, Python source with that message's
numbers (from :class:`~hil.protocol.layout.MessageLayout`, i.e. from the DBC) as literals and
compiles it: one expression per signal, the CRC unrolled over the payload bytes. Floats are
written with ``repr`` (exact round trip) and the formulas are cantools' own
(``round((value - offset) / scale)``, ``raw * scale + offset``), so the bytes and values equal
cantools' encode/decode exactly (checked by the tests).

On any range failure the generated code defers to the generic, table-driven
:func:`~hil.protocol.layout.pack`/:func:`~hil.protocol.layout.unpack`, which build the precise
error message; the fast path only handles the good case.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hil.protocol.e2e import CRC8_TABLE, CRC8_XOROUT
from hil.protocol.layout import MessageLayout, Number, SignalLayout, pack, unpack

Packer = Callable[..., bytearray]
Unpacker = Callable[[bytes | bytearray], tuple[dict[str, Number], str | None]]
CrcFunction = Callable[[bytes | bytearray], int]


def _is_identity(sig: SignalLayout) -> bool:
    return sig.scale == 1 and sig.offset == 0  # cantools' IdentityConversion: raw ints as-is


def _full_range(sig: SignalLayout) -> bool:
    """True when every raw value of the field is inside the DBC range (no check needed)."""
    lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    return sig.raw_min <= lo and sig.raw_max >= hi


def _crc_expression(layout: MessageLayout, data: str) -> str:
    expr = repr(layout.crc_seed)
    for index in range(layout.length):
        if index != layout.crc_index:
            expr = f"_t[{expr} ^ {data}[{index}]]"
    return f"{expr} ^ {CRC8_XOROUT}"


def _compile(source: str, name: str, namespace: dict[str, Any]) -> Any:
    code = compile(source, f"<hil.protocol.fastpath {name}>", "exec")
    exec(code, namespace)  # source is generated here from DBC numbers only
    return namespace[name]


def compile_crc(layout: MessageLayout) -> CrcFunction:
    """``crc(payload) -> int`` for an E2E message (the CRC byte itself is skipped)."""
    if layout.crc_index is None:
        raise ValueError(f"message {layout.label()} has no E2E CRC")
    source = f"def crc(d):\n    return {_crc_expression(layout, 'd')}\n"
    return _compile(source, "crc", {"_t": CRC8_TABLE})  # type: ignore[no-any-return]


def compile_packer(layout: MessageLayout, order: tuple[str, ...] | None = None) -> Packer:
    """``packer(*values) -> bytearray``, the values in ``order`` (default: the DBC's signal
    order, ``layout.signal_names``); ``order`` must name every signal except ``crc`` once."""
    if order is None:
        order = layout.signal_names
    if sorted(order) != sorted(layout.signal_names):
        raise ValueError(
            f"message {layout.label()}: argument order {list(order)} does not name exactly the "
            f"signals {list(layout.signal_names)}"
        )
    sigs = [layout.signal(name) for name in order]
    args = [f"v{i}" for i in range(len(sigs))]
    checks = []
    terms = []
    for arg, sig in zip(args, sigs, strict=True):
        checks.append(f"{sig.minimum!r} <= {arg} <= {sig.maximum!r}")
        if _is_identity(sig):
            raw = f"round({arg})"
        else:
            raw = f"round(({arg} - {sig.offset!r}) / {sig.scale!r})"
        terms.append(f"(({raw} & {sig.mask}) << {sig.start})")
    lines = [f"def packer({', '.join(args)}):"]
    lines.append("    try:")
    lines.append(f"        ok = {' and '.join(checks) or 'True'}")
    lines.append("    except TypeError:")
    lines.append("        ok = False")
    lines.append("    if not ok:")
    lines.append(f"        return _slow(_layout, dict(zip(_names, ({', '.join(args)},))))")
    lines.append(
        f"    b = bytearray(({' | '.join(terms) or '0'}).to_bytes({layout.length}, 'little'))"
    )
    if layout.crc_index is not None:
        lines.append(f"    b[{layout.crc_index}] = {_crc_expression(layout, 'b')}")
    lines.append("    return b")
    namespace = {"_t": CRC8_TABLE, "_slow": pack, "_layout": layout, "_names": order}
    return _compile("\n".join(lines) + "\n", "packer", namespace)  # type: ignore[no-any-return]


def compile_unpacker(layout: MessageLayout) -> Unpacker:
    """``unpacker(payload) -> (values, bad)`` like :func:`~hil.protocol.layout.unpack`."""
    sigs = [layout.signal(name) for name in layout.signal_names]
    lines = ["def unpacker(d):", "    a = int.from_bytes(d, 'little')"]
    checks = []
    items = []
    for i, sig in enumerate(sigs):
        lines.append(f"    r{i} = (a >> {sig.start}) & {sig.mask}")
        if sig.is_signed:
            lines.append(f"    if r{i} & {1 << (sig.length - 1)}:")
            lines.append(f"        r{i} -= {1 << sig.length}")
        if not _full_range(sig):
            checks.append(f"{sig.raw_min} <= r{i} <= {sig.raw_max}")
        value = f"r{i}" if _is_identity(sig) else f"r{i} * {sig.scale!r} + {sig.offset!r}"
        items.append(f"{sig.name!r}: {value}")
    if checks:
        lines.append(f"    if not ({' and '.join(checks)}):")
        lines.append("        return _slow(_layout, d)")
    lines.append(f"    return {{{', '.join(items)}}}, None")
    namespace = {"_slow": unpack, "_layout": layout}
    return _compile("\n".join(lines) + "\n", "unpacker", namespace)  # type: ignore[no-any-return]
