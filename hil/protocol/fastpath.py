"""Straight-line pack/unpack/CRC functions generated per message from its DBC layout.

A 1 kHz loop over six legs cannot afford a generic loop over signal tables (about 6 us per
frame). At load time this module writes, for every message, Python source with that message's
numbers (from :class:`~hil.protocol.layout.MessageLayout`, i.e. from the DBC) as literals and
compiles it: one expression per signal, the CRC unrolled over the payload bytes. Floats are
written with ``repr`` (exact round trip) and the formulas are cantools' own
(``round((value - offset) / scale)``, ``raw * scale + offset``), so the bytes and values equal
cantools' encode/decode exactly (checked by the tests).

:func:`compile_receiver` writes the receiver's hot path of one message: every check of
:meth:`hil.protocol.codec.Decoder.decode` (identifier format, length and DLC, frame format and
bit-rate switch, CRC, ranges, alive counter +1) in one function that returns the values as a
tuple, or ``None`` -- without touching any state -- for every frame that is not the common good
case, which the caller then hands to the full decoder for its verdict.

On any range failure the generated code defers to the generic, table-driven
:func:`~hil.protocol.layout.pack`/:func:`~hil.protocol.layout.unpack`, which build the precise
error message; the fast path only handles the good case.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from hil.errors import EncodeError
from hil.protocol.e2e import COUNTER_MODULO, CRC8_TABLE, CRC8_XOROUT
from hil.protocol.layout import (
    COUNTER_SIGNAL,
    MessageLayout,
    Number,
    SignalLayout,
    pack,
    unpack,
)

Packer = Callable[..., bytearray]
Receiver = Callable[[Any], tuple[Number, ...] | None]
"""``receive(msg) -> values | None`` (see :func:`compile_receiver`)."""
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


def _compile(source: str, name: str, namespace: dict[str, Any], layout: MessageLayout) -> Any:
    # one file name per message, so that profiles and tracebacks tell the functions apart
    code = compile(source, f"<hil.protocol.fastpath {name} {layout.name}>", "exec")
    exec(code, namespace)  # source is generated here from DBC numbers only
    return namespace[name]


def compile_crc(layout: MessageLayout) -> CrcFunction:
    """``crc(payload) -> int`` for an E2E message (the CRC byte itself is skipped)."""
    if layout.crc_index is None:
        raise ValueError(f"message {layout.label()} has no E2E CRC")
    source = f"def crc(d):\n    return {_crc_expression(layout, 'd')}\n"
    return _compile(source, "crc", {"_t": CRC8_TABLE}, layout)  # type: ignore[no-any-return]


def compile_packer(layout: MessageLayout, order: tuple[str, ...] | None = None) -> Packer:
    """``packer(*values) -> bytearray``, the values in ``order`` (default: the DBC's signal
    order, ``layout.signal_names``); ``order`` must name every signal except ``crc`` once."""
    source, namespace = _packer_source(layout, order, "packer", "b")
    return _compile(source, "packer", namespace, layout)  # type: ignore[no-any-return]


def compile_framer(
    layout: MessageLayout,
    order: tuple[str, ...],
    message: Callable[..., Any],
    fixed: Mapping[str, Number] | None = None,
) -> Callable[..., Any]:
    """``framer(*values) -> message(arbitration_id=..., data=payload, ...)``: the packer of
    :func:`compile_packer` and the frame around it in one call (``message`` is
    ``can.Message``; identifier, format and BRS from the layout).

    ``fixed`` gives signals a constant value (range-checked here, once): they are left out of
    the arguments, which are the other names of ``order`` in that order."""
    frame = (
        f"_message(arbitration_id={layout.frame_id}, data={{}}, is_extended_id=False, "
        f"is_fd={layout.is_fd}, bitrate_switch={layout.bitrate_switch})"
    )
    source, namespace = _packer_source(layout, order, "framer", frame, fixed or {})
    namespace["_message"] = message
    return _compile(source, "framer", namespace, layout)  # type: ignore[no-any-return]


def _packer_source(
    layout: MessageLayout,
    order: tuple[str, ...] | None,
    name: str,
    result: str,
    fixed: Mapping[str, Number] | None = None,
) -> tuple[str, dict[str, Any]]:
    """Source of a packer named ``name`` returning ``result`` (``"b"``, or a format string
    whose ``{}`` is the payload expression); ``fixed`` signals are constants, not arguments."""
    if order is None:
        order = layout.signal_names
    if sorted(order) != sorted(layout.signal_names):
        raise ValueError(
            f"message {layout.label()}: argument order {list(order)} does not name exactly the "
            f"signals {list(layout.signal_names)}"
        )
    fixed = fixed or {}
    constant = 0  # the fixed signals' bits, as the generic pack() computes them
    for fixed_name, value in fixed.items():
        sig = layout.signal(fixed_name)
        if not sig.minimum <= value <= sig.maximum:
            raise EncodeError(
                f"message {layout.label()}: signal '{fixed_name}' value {value!r} is outside "
                f"the DBC range [{sig.minimum}, {sig.maximum}]"
            )
        constant |= (round((value - sig.offset) / sig.scale) & sig.mask) << sig.start
    sigs = [layout.signal(name) for name in order if name not in fixed]
    args = [f"v{i}" for i in range(len(sigs))]
    checks = []
    terms = [str(constant)] if fixed else []
    for arg, sig in zip(args, sigs, strict=True):
        checks.append(f"{sig.minimum!r} <= {arg} <= {sig.maximum!r}")
        if _is_identity(sig):
            raw = f"round({arg})"
        elif sig.offset == 0:  # v - 0 is v exactly (-0.0 included): the same quotient
            raw = f"round({arg} / {sig.scale!r})"
        else:
            raw = f"round(({arg} - {sig.offset!r}) / {sig.scale!r})"
        terms.append(f"(({raw} & {sig.mask}) << {sig.start})")
    wrap = "{}" if result == "b" else result
    slow = f"_slow(_layout, {{**_fixed, **dict(zip(_names, ({', '.join(args)},)))}})"
    lines = [f"def {name}({', '.join(args)}):"]
    lines.append("    try:")
    lines.append(f"        ok = {' and '.join(checks) or 'True'}")
    lines.append("    except TypeError:")
    lines.append("        ok = False")
    lines.append("    if not ok:")
    lines.append(f"        return {wrap.format(slow)}")
    lines.append(
        f"    b = bytearray(({' | '.join(terms) or '0'}).to_bytes({layout.length}, 'little'))"
    )
    if layout.crc_index is not None:
        lines.append(f"    b[{layout.crc_index}] = {_crc_expression(layout, 'b')}")
    lines.append(f"    return {wrap.format('b')}")
    names = tuple(name for name in order if name not in fixed)
    namespace = {
        "_t": CRC8_TABLE,
        "_slow": pack,
        "_layout": layout,
        "_names": names,
        "_fixed": dict(fixed),
    }
    return "\n".join(lines) + "\n", namespace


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
    source = "\n".join(lines) + "\n"
    return _compile(source, "unpacker", namespace, layout)  # type: ignore[no-any-return]


def compile_receiver(layout: MessageLayout, order: tuple[str, ...]) -> Callable[[Any], Receiver]:
    """``receiver(decoder) -> receive``: the hot path of receiving ``layout`` for one decoder.

    ``receive(msg)`` returns the physical values of the signals ``order`` (a tuple, same
    formulas as :func:`compile_unpacker`, so the same floats) when the frame passes every check
    of the full decoder *and* its alive counter is the last one + 1; it then records the
    counter in ``decoder._last`` and counts the frame in ``decoder.accepted``, exactly as the
    full decoder does. Any other frame (bad format, length, CRC, range, the first frame, a
    lost, stale or jumping counter) returns ``None`` with no state changed: the caller passes
    it to the full decoder, which gives the verdict and counts it.
    """
    if layout.crc_index is None:
        raise ValueError(f"message {layout.label()} has no E2E CRC and alive counter")
    names = layout.signal_names
    unknown = [name for name in order if name not in names]
    if unknown:
        raise ValueError(f"message {layout.label()}: no signal(s) {unknown}")
    fd_test = "not msg.is_fd" if layout.is_fd else "msg.is_fd"
    brs_test = "not msg.bitrate_switch" if layout.bitrate_switch else "msg.bitrate_switch"
    body = [
        "    def receive(msg):",
        "        d = msg.data",
        "        if (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame",
        f"                or len(d) != {layout.length} or msg.dlc != {layout.length}",
        f"                or {fd_test} or {brs_test}):",
        "            return None",
        f"        if {_crc_expression(layout, 'd')} != d[{layout.crc_index}]:",
        "            return None",
        "        a = int.from_bytes(d, 'little')",
    ]
    checks = []
    index = {}
    for i, name in enumerate(names):
        sig = layout.signal(name)
        index[name] = i
        if _full_range(sig) and name not in order and name != COUNTER_SIGNAL:
            continue  # no check and not returned: not extracted
        if sig.is_signed:  # two's complement without a branch: (u + h) mod 2h - h
            half = 1 << (sig.length - 1)
            body.append(f"        r{i} = ((a >> {sig.start}) + {half} & {sig.mask}) - {half}")
        else:
            body.append(f"        r{i} = (a >> {sig.start}) & {sig.mask}")
        if not _full_range(sig):
            checks.append(f"{sig.raw_min} <= r{i} <= {sig.raw_max}")
    if checks:
        body.append(f"        if not ({' and '.join(checks)}):")
        body.append("            return None")
    counter = f"r{index[COUNTER_SIGNAL]}"
    body += [
        f"        last = _last.get({layout.frame_id})",
        f"        if last is None or ({counter} - last) % {COUNTER_MODULO} != 1:",
        "            return None",
        f"        _last[{layout.frame_id}] = {counter}",
        "        dec.accepted += 1",
    ]
    items = []
    for name in order:
        sig = layout.signal(name)
        raw = f"r{index[name]}"
        if _is_identity(sig):
            items.append(raw)
        elif sig.offset == 0 and isinstance(sig.scale, float):
            # int * float is never -0.0, so "+ 0" (what compile_unpacker adds) changes nothing
            items.append(f"{raw} * {sig.scale!r}")
        else:
            items.append(f"{raw} * {sig.scale!r} + {sig.offset!r}")
    body.append(f"        return ({', '.join(items)},)")
    head = ["def receiver(dec):", "    _last = dec._last"]
    source = "\n".join([*head, *body, "    return receive", ""])
    return _compile(source, "receiver", {"_t": CRC8_TABLE}, layout)  # type: ignore[no-any-return]
