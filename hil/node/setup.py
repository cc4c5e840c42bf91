"""What every part of a controller node shares: the wire contract, the decoder, the profile's
kind and period, and the node's role."""

from __future__ import annotations

from dataclasses import dataclass

from hil.protocol.codec import Decoder, Protocol


@dataclass(frozen=True)
class NodeSetup:
    protocol: Protocol
    decoder: Decoder  # the node's one decoder (alive counters, rejections)
    fd: bool  # the fd profile: one UNIT frame per leg; else EXCHANGE then COMMAND
    period_s: float
    sync_master: bool  # this node sends the SYNC (and NMT, and ends the run)
    leg_count: int = 6
