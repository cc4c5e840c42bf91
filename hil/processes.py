"""Participants as separate processes (or threads): the emulator, and controller processes.

Lock-step across processes: the SYNC master sends SYNC k, waits until it has seen the force
command of every leg for cycle k on the bus (its own come back by loopback), then sends SYNC
k+1. A CAN bus delivers frames in one order to everybody, so every drive has its command of
cycle k before SYNC k+1, and every leg unit its neighbours' exchange: nothing depends on wall
time, and each identifier carries the same payloads as in the in-process run. Wall time only
bounds waiting (``timeout_s``): a participant that hears nothing for that long stops with an
error instead of hanging.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from hil.controller_node import ControllerNode
from hil.errors import HilError
from hil.lockstep import LoopConfig, make_controller, make_driven_plant, make_emulator, prepare


class LockstepTimeoutError(HilError, TimeoutError):
    """A lock-step participant heard nothing for its timeout."""


@dataclass
class ProcessStats:
    role: str
    cycles: int = 0
    frames_handled: int = 0
    deadline_cycles: int = 0  # master: cycles closed by the timeout, not by all commands
    send_retries: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def _recv(bus: can.BusABC, timeout_s: float, what: str) -> can.Message:
    msg = bus.recv(timeout=timeout_s)
    if msg is None:
        raise LockstepTimeoutError(f"{what}: no frame for {timeout_s:g} s")
    return msg


def serve_emulator(cfg: LoopConfig, *, timeout_s: float = 10.0) -> ProcessStats:
    """The six drives: answer every SYNC until the run's last cycle has been answered."""
    setup = prepare(cfg)
    driven = make_driven_plant(setup, cfg)
    node = make_emulator(setup, driven)
    stats = ProcessStats("emulator")
    with cfg.bus.open(fd=setup.profile.fd, can_filters=node.can_filters()) as bus:
        node.bus = bus
        while node.cycle < setup.cycles - 1:
            node.handle(_recv(bus, timeout_s, "emulator waiting for SYNC or commands"))
            stats.frames_handled += 1
    stats.cycles = node.cycle + 1
    stats.extra = {
        "missing_commands": dict(node.missing_commands),
        "rejected": len(node.rejected),
        "rejections": {r.value: c for r, c in node.decoder.rejections.items()},
        "encode_errors": len(node.encode_errors),
        "final_pose": driven.plant.pose.tolist(),
    }
    return stats


NMT_REPEAT_S = 0.1
"""The master repeats the NMT start this often until every node has answered."""


def _start_network(node: ControllerNode, bus: can.BusABC, timeout_s: float) -> None:
    give_up = time.monotonic() + timeout_s
    while not node.network_ready():
        if time.monotonic() > give_up:
            raise LockstepTimeoutError(
                f"start-up: no heartbeat from {node.missing_nodes()} within {timeout_s:g} s "
                "of NMT start (is every process running, on the same channel?)"
            )
        node.start_network()
        repeat = time.monotonic() + NMT_REPEAT_S
        while not node.network_ready() and (left := repeat - time.monotonic()) > 0:
            msg = bus.recv(timeout=left)
            if msg is not None:
                node.handle(msg)


def run_controller(
    cfg: LoopConfig,
    *,
    legs: Sequence[int] = (1, 2, 3, 4, 5, 6),
    sync_master: bool = True,
    timeout_s: float = 10.0,
) -> ProcessStats:
    """Leg units ``legs`` on their own bus; with ``sync_master`` also the cycle's SYNC."""
    setup = prepare(cfg)
    node = make_controller(setup, cfg, legs=legs, sync_master=sync_master)
    stats = ProcessStats("controller" + (" (SYNC master)" if sync_master else ""))
    n = setup.cycles
    with cfg.bus.open(
        fd=setup.profile.fd, can_filters=node.can_filters(), receive_own_messages=True
    ) as bus:
        node.bus = bus
        if sync_master:
            _start_network(node, bus, timeout_s)
            for k in range(n):
                node.send_sync(k)
                deadline = time.monotonic() + timeout_s
                while not node.cycle_complete(k):
                    remaining = deadline - time.monotonic()
                    msg = bus.recv(timeout=max(remaining, 0.0))
                    if msg is None:
                        node.on_deadline()  # close the cycle with what arrived, counted
                        stats.deadline_cycles += 1
                        break
                    node.handle(msg)
                    stats.frames_handled += 1
        else:
            last = n - 1
            while not all(p.done_cycle == last for p in node.ports.values()):
                node.handle(_recv(bus, timeout_s, f"controller legs {list(legs)} waiting"))
                stats.frames_handled += 1
    stats.cycles = node.cycle + 1
    stats.extra = {
        "rejections": dict(node.rejections),
        "ports": {leg: vars(p.stats) for leg, p in node.ports.items()},
    }
    return stats
