"""The DBC contract check: the wire format the code relies on, checked when a DBC is loaded.

Every number of the wire format comes from the DBC (STYLE: the DBC is the single source of
truth). The contract guards against the DBC being *changed* under the code: a scale edited, a
message dropped, an identifier moved, a signal removed. Such a DBC is refused at start by
:meth:`hil.protocol.codec.Protocol.load` with a :class:`~hil.errors.ProtocolError` naming the
message, the field, the value found and the value expected.

The expected contract is the data file ``dbc/contract.json``, generated from the DBC by
:mod:`hil.protocol.contract`::

    python -m hil.protocol.contract --write        # regenerate dbc/contract.json
    python -m hil.protocol.contract                # check dbc/stewart_hil.dbc against it
    python -m hil.protocol.contract --dbc X.dbc    # check another DBC against it

Regenerate it only for an intended wire-format change, and review its diff like code: the
diff *is* the wire-format change. ``tests/test_contract.py`` checks that ``--write`` reproduces
the committed file byte for byte, so the file cannot drift from the DBC unnoticed.

Format (JSON, UTF-8; messages by identifier, one line per message header and per signal, signals
by start bit, so a change shows up in the diff as the line it changes)::

    {
      "format": 1,
      "generated_by": "python -m hil.protocol.contract --write",
      "dbc": "stewart_hil.dbc",
      "dbc_sha256": "<sha256 of the DBC bytes; for information, not compared>",
      "extra_messages": "refused",
      "messages": {
        "<name>": {
          "frame_id": <int>, "length": <bytes>, "is_fd": <bool>, "bitrate_switch": <bool>,
          "e2e": <bool>, "data_id": <int or null>,
          "signals": {
            "<name>": {"start": <bit>, "length": <bits>, "is_signed": <bool>,
                       "scale": <num>, "offset": <num>, "minimum": <num>, "maximum": <num>}
          }
        }
      }
    }

What the check compares, per message named in the contract: presence, ``frame_id``,
``length``, ``is_fd``, ``bitrate_switch``, ``e2e`` (``crc`` + ``alive_counter`` signals +
``E2EDataId`` attribute), ``data_id``, the set of signal names (missing and extra signals are
both refused) and, per signal, every field above. Numbers are compared exactly (the DBC's
decimal text parses to the same float every time).

Decisions:

* **An extra message is refused.** A message in the DBC that the contract does not list would
  make every :class:`~hil.protocol.codec.Decoder` accept frames on an identifier it rejects
  today as ``unknown_id``: that widens the attack and fault surface, so it needs the same
  deliberate ``--write`` as any other wire-format change.
* The ``dbc_sha256`` is informational: a DBC that differs only in comments or value tables
  passes the check (the byte-exact regeneration test still flags it in CI).
* The contract file must list every message the code relies on (:data:`REQUIRED_MESSAGES`,
  built from the message-name constants of :mod:`hil.protocol.names`), so a hand-edited
  contract cannot drop one either; ``--write`` refuses a DBC that lacks one.

Import order: this module uses the codec only as a type (the codec calls it on every
load); the generator, which loads DBCs, is :mod:`hil.protocol.contract` above both.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import ProtocolError
from hil.protocol.layout import MessageLayout, SignalLayout
from hil.protocol.names import (
    COMMAND,
    EMCY,
    EXCHANGE,
    FEEDBACK,
    FEEDBACK_FD,
    HEARTBEAT,
    NMT,
    SYNC,
    SYNC_FD,
    UNIT,
    UNIT_HEARTBEAT,
    default_dbc_path,
)

if TYPE_CHECKING:
    from hil.protocol.codec import Protocol

CONTRACT_NAME = "contract.json"
FORMAT_VERSION = 1
GENERATOR = "python -m hil.protocol.contract --write"
LEGS = range(1, 7)
"""The six legs of a Stewart platform: the code expects a leg message for each."""

_PER_LEG = (FEEDBACK, FEEDBACK_FD, COMMAND, EXCHANGE, UNIT, HEARTBEAT, UNIT_HEARTBEAT, EMCY)
REQUIRED_MESSAGES: tuple[str, ...] = (
    SYNC,
    SYNC_FD,
    NMT,
    *(pattern.format(leg=leg) for pattern in _PER_LEG for leg in LEGS),
)
"""Every message the code relies on, by name."""

MESSAGE_FIELDS = ("frame_id", "length", "is_fd", "bitrate_switch", "e2e", "data_id")
SIGNAL_FIELDS = ("start", "length", "is_signed", "scale", "offset", "minimum", "maximum")
_HEX_FIELDS = frozenset({"frame_id", "data_id"})

Contract = dict[str, Any]


def default_contract_path() -> Path:
    """``dbc/contract.json`` next to the shipped DBC."""
    return default_dbc_path().with_name(CONTRACT_NAME)


def _signal_entry(sig: SignalLayout) -> dict[str, Any]:
    return {
        "start": sig.start,
        "length": sig.length,
        "is_signed": sig.is_signed,
        "scale": sig.scale,
        "offset": sig.offset,
        "minimum": sig.minimum,
        "maximum": sig.maximum,
    }


def _message_entry(layout: MessageLayout) -> dict[str, Any]:
    return {
        "frame_id": layout.frame_id,
        "length": layout.length,
        "is_fd": layout.is_fd,
        "bitrate_switch": layout.bitrate_switch,
        "e2e": layout.is_e2e,
        "data_id": layout.data_id,
        "signals": {
            sig.name: _signal_entry(sig) for sig in sorted(layout.signals, key=lambda s: s.start)
        },
    }


def contract_of(protocol: Protocol) -> dict[str, dict[str, Any]]:
    """The contract entries of every message of ``protocol`` (as found in its DBC)."""
    return {layout.name: _message_entry(layout) for layout in protocol.messages}


def load_contract(path: str | Path | None = None) -> Contract:
    """Read and shape-check a contract file (default: ``dbc/contract.json``)."""
    path = Path(path) if path is not None else default_contract_path()
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ProtocolError(f"contract '{path}': cannot be read ({exc.strerror})") from exc
    except ValueError as exc:
        raise ProtocolError(f"contract '{path}': not valid JSON ({exc})") from exc
    if not isinstance(document, dict) or document.get("format") != FORMAT_VERSION:
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        raise ProtocolError(
            f"contract '{path}': format is {found!r}, expected {FORMAT_VERSION} "
            f"(regenerate with `{GENERATOR}`)"
        )
    messages = document.get("messages")
    if not isinstance(messages, dict):
        raise ProtocolError(f"contract '{path}': has no 'messages' table")
    missing = [name for name in REQUIRED_MESSAGES if name not in messages]
    if missing:
        raise ProtocolError(
            f"contract '{path}': lacks the message(s) the code relies on: {', '.join(missing)}"
        )
    for name, entry in messages.items():
        fields = (*MESSAGE_FIELDS, "signals")
        absent = [f for f in fields if not isinstance(entry, dict) or f not in entry]
        if absent or not isinstance(entry["signals"], dict):
            raise ProtocolError(f"contract '{path}': message {name} lacks field(s) {absent}")
        for sig_name, sig in entry["signals"].items():
            absent = [f for f in SIGNAL_FIELDS if not isinstance(sig, dict) or f not in sig]
            if absent:
                raise ProtocolError(
                    f"contract '{path}': message {name} signal '{sig_name}' lacks field(s) {absent}"
                )
    return document


def _show(field: str, value: object) -> str:
    if field in _HEX_FIELDS and isinstance(value, int) and not isinstance(value, bool):
        return f"0x{value:03X}"
    if value is None:
        return "none"
    return repr(value)


def _label(name: str, entry: Mapping[str, Any]) -> str:
    return f"{name} (0x{entry['frame_id']:03X})"


def _mismatch(where: str, field: str, found: object, expected: object) -> str:
    return (
        f"{where}: {field} is {_show(field, found)}, the contract expects {_show(field, expected)}"
    )


def _same(a: object, b: object) -> bool:
    # bool is an int in Python: True == 1 must not pass for a bool field and vice versa
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return a == b


def compare(
    found: Mapping[str, Mapping[str, Any]], expected: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    """Every difference between the messages found in a DBC and the contract, one line each."""
    problems: list[str] = []
    for name, want in expected.items():
        got = found.get(name)
        if got is None:
            problems.append(
                f"message {_label(name, want)}: missing from the DBC (the contract expects it)"
            )
            continue
        where = f"message {_label(name, want)}"
        for field in MESSAGE_FIELDS:
            if not _same(got[field], want[field]):
                problems.append(_mismatch(where, field, got[field], want[field]))
        got_signals, want_signals = got["signals"], want["signals"]
        for sig_name, want_sig in want_signals.items():
            got_sig = got_signals.get(sig_name)
            if got_sig is None:
                problems.append(
                    f"{where}: signal '{sig_name}' is missing from the DBC (the contract "
                    f"expects it at bit {want_sig['start']})"
                )
                continue
            for field in SIGNAL_FIELDS:
                if not _same(got_sig[field], want_sig[field]):
                    problems.append(
                        _mismatch(
                            f"{where} signal '{sig_name}'", field, got_sig[field], want_sig[field]
                        )
                    )
        for sig_name in got_signals:
            if sig_name not in want_signals:
                problems.append(
                    f"{where}: signal '{sig_name}' is in the DBC but not in the contract"
                )
    for name, got in found.items():
        if name not in expected:
            problems.append(
                f"message {_label(name, got)}: is in the DBC but not in the contract (an extra "
                f"message is refused: every decoder would accept its identifier)"
            )
    return problems


def check_contract(protocol: Protocol, contract_path: str | Path | None = None) -> None:
    """Refuse ``protocol`` unless its DBC matches the contract, field by field.

    ``contract_path``: a contract file; ``None``: the shipped ``dbc/contract.json``. Raises
    :class:`ProtocolError` listing every difference, one per line, each naming the message, the
    field, the value found and the value expected.
    """
    source = Path(contract_path) if contract_path is not None else default_contract_path()
    problems = compare(contract_of(protocol), load_contract(source)["messages"])
    if problems:
        raise ProtocolError(
            f"DBC {protocol.source}: does not match the protocol contract {source} "
            f"({len(problems)} difference(s); for an intended wire-format change regenerate "
            f"it with `{GENERATOR}` and review the diff):\n  " + "\n  ".join(problems)
        )
