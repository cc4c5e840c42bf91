"""The names of the wire contract: the shipped DBC's path and the message names the code relies
on (the only protocol facts written in Python; everything else is in the DBC).

The bottom of :mod:`hil.protocol`: imported by the codec (:mod:`hil.protocol.codec`, which
re-exports every name) and by the contract check (:mod:`hil.protocol.contract_check`), so
neither needs the other's module to know a message's name.
"""

from __future__ import annotations

from pathlib import Path

DBC_NAME = "stewart_hil.dbc"

# Message names: the only protocol facts written in Python; everything else is in the DBC.
SYNC = "SYNC"
SYNC_FD = "SYNC_FD"
FEEDBACK = "FEEDBACK_{leg}"
FEEDBACK_FD = "FEEDBACK_FD_{leg}"
COMMAND = "COMMAND_{leg}"
EXCHANGE = "EXCHANGE_{leg}"
UNIT = "UNIT_{leg}"
HEARTBEAT = "HEARTBEAT_{leg}"
NMT = "NMT"
UNIT_HEARTBEAT = "UNIT_HEARTBEAT_{leg}"
EMCY = "EMCY_{leg}"


def default_dbc_path() -> Path:
    """``dbc/stewart_hil.dbc`` of the source tree this package belongs to."""
    return Path(__file__).resolve().parents[2] / "dbc" / DBC_NAME
