"""The DBC contract's generator and command: ``python -m hil.protocol.contract [--write]``.

What the contract is, its file format and the check run on every DBC load are
:mod:`hil.protocol.contract_check` (re-exported here); this module adds what needs the codec to
load a DBC: writing ``dbc/contract.json`` from it and checking a DBC from the command line.
Import order: names, layout -> contract_check -> codec -> contract (no cycle).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.errors import ProtocolError
from hil.protocol.codec import Protocol
from hil.protocol.contract_check import (
    CONTRACT_NAME,
    FORMAT_VERSION,
    GENERATOR,
    MESSAGE_FIELDS,
    REQUIRED_MESSAGES,
    SIGNAL_FIELDS,
    Contract,
    check_contract,
    compare,
    contract_of,
    default_contract_path,
    load_contract,
)
from hil.protocol.names import default_dbc_path

__all__ = [
    "CONTRACT_NAME",
    "FORMAT_VERSION",
    "GENERATOR",
    "MESSAGE_FIELDS",
    "REQUIRED_MESSAGES",
    "SIGNAL_FIELDS",
    "Contract",
    "check_contract",
    "compare",
    "contract_of",
    "default_contract_path",
    "generate",
    "load_contract",
    "main",
]


def generate(dbc_path: str | Path | None = None) -> str:
    """Text of ``contract.json`` for the DBC at ``dbc_path`` (default: the shipped one).

    Raises :class:`ProtocolError` if the DBC lacks a message the code relies on.
    """
    path = Path(dbc_path) if dbc_path is not None else default_dbc_path()
    protocol = Protocol.load(path, check_contract=False)
    messages = contract_of(protocol)
    missing = [name for name in REQUIRED_MESSAGES if name not in messages]
    if missing:
        raise ProtocolError(
            f"DBC '{path}': cannot write a contract, it lacks the message(s) the code relies "
            f"on: {', '.join(missing)}"
        )
    header = {
        "format": FORMAT_VERSION,
        "generated_by": GENERATOR,
        "dbc": path.name,
        "dbc_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "extra_messages": "refused",
    }
    return _render(header, messages)


def _render(header: Mapping[str, object], messages: Mapping[str, Mapping[str, Any]]) -> str:
    """JSON with one line per message header and per signal: a wire-format change shows up in
    the diff as the line of the message or signal it changes."""
    lines = ["{"]
    lines += [f"  {json.dumps(key)}: {json.dumps(value)}," for key, value in header.items()]
    lines.append('  "messages": {')
    for m_index, (name, entry) in enumerate(messages.items()):
        fields = ", ".join(f"{json.dumps(f)}: {json.dumps(entry[f])}" for f in MESSAGE_FIELDS)
        lines.append(f'    {json.dumps(name)}: {{{fields}, "signals": {{')
        signals = list(entry["signals"].items())
        for s_index, (sig_name, sig) in enumerate(signals):
            comma = "," if s_index < len(signals) - 1 else ""
            lines.append(f"      {json.dumps(sig_name)}: {json.dumps(sig)}{comma}")
        lines.append("    }}" + ("," if m_index < len(messages) - 1 else ""))
    lines += ["  }", "}"]
    return "\n".join(lines) + "\n"


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m hil.protocol.contract",
        description="Check a DBC against dbc/contract.json, or regenerate the contract.",
    )
    parser.add_argument("--dbc", metavar="PATH", help="DBC file (default: the shipped one)")
    parser.add_argument("--write", action="store_true", help="regenerate the contract from the DBC")
    parser.add_argument(
        "--output",
        metavar="PATH",
        help="contract file to write or check against (default: dbc/contract.json)",
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0: written, or the DBC matches; 1: it does not match or cannot be read."""
    args = _parse_args(argv)
    dbc = Path(args.dbc) if args.dbc else default_dbc_path()
    output = Path(args.output) if args.output else default_contract_path()
    try:
        if args.write:
            text = generate(dbc)
            output.write_text(text, encoding="utf-8")
            count = len(json.loads(text)["messages"])
            print(f"wrote {output}: {count} messages from {dbc}")
        else:
            check_contract(Protocol.load(dbc, check_contract=False), output)
            print(f"{dbc} matches {output}")
    except ProtocolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
