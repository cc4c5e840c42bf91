"""Loop benchmark: controller and emulator compute per cycle, one lock-step case's wall time,
demo wall time.

Run: ``make bench-loop`` (``python -m benchmarks.loop_bench``). Prints figures, asserts nothing.
The controller's time is measured around its frame handlers in a lock-step run, minus the time
spent inside the bus's ``send`` (python-can's virtual bus copies each frame once per receiver:
that is the bus's cost, not the controller's). The emulator's the same way: its SYNC handling
(six drives, watchdogs, brakes / ramps, feedback, heartbeats, the plant's period) plus its six
command frames, split by the drives' state (all in operation enabled with the brakes released,
or all braked: the enable handshake and the end after the safe stop).

One lock-step case, as a sweep worker runs it: the 6 s demo trajectory at 1 kHz (fd-1M-8M,
fafs), recording and figures off, set-up included, in a warm process (imports and numba's
cache paid once per worker); on the in-process lock-step bus (``BusConfig("lockstep")``) and,
for comparison, on python-can's virtual bus (the default). ``--case`` prints that figure only.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

import hil.runs.lockstep as lockstep
from hil.node.controller_node import ControllerNode
from hil.protocol.cia402 import State
from hil.protocol.codec import Decoded
from hil.runs.demo import run_demo
from hil.runs.lockstep import BusConfig, LoopConfig
from plant_emulator.brake import LegMode
from plant_emulator.node import EmulatorNode


def controller_cycle_us(
    profile: str, controller: str = "fafs", duration_s: float = 3.0
) -> np.ndarray:
    per_cycle: dict[int, float] = {}
    in_send = [0.0]
    orig_handle, orig_deadline = ControllerNode.handle, ControllerNode.on_deadline

    def timed(fn):  # type: ignore[no-untyped-def]
        def wrapper(self, *args):  # type: ignore[no-untyped-def]
            bus = self.bus
            if not getattr(bus, "_bench_wrapped", False):
                send = bus.send

                def timed_send(msg, timeout=None):  # type: ignore[no-untyped-def]
                    t = time.perf_counter()
                    send(msg, timeout)
                    in_send[0] += time.perf_counter() - t

                bus.send = timed_send
                bus._bench_wrapped = True
            s0 = in_send[0]
            t0 = time.perf_counter()
            fn(self, *args)
            spent = time.perf_counter() - t0 - (in_send[0] - s0)
            per_cycle[self.cycle] = per_cycle.get(self.cycle, 0.0) + spent

        return wrapper

    ControllerNode.handle = timed(orig_handle)  # type: ignore[method-assign]
    ControllerNode.on_deadline = timed(orig_deadline)  # type: ignore[method-assign]
    try:
        lockstep.run_lockstep(
            LoopConfig(duration_s=duration_s, profile=profile, controller=controller)
        )
    finally:
        ControllerNode.handle = orig_handle  # type: ignore[method-assign]
        ControllerNode.on_deadline = orig_deadline  # type: ignore[method-assign]
    values = np.array([v for k, v in sorted(per_cycle.items()) if k >= 10]) * 1e6
    return values


class _NullBus:
    """Stands in for the bus when replaying: sending costs nothing, so only the node is timed."""

    def send(self, msg, timeout=None):  # type: ignore[no-untyped-def]
        pass


def controller_replay_us(
    profile: str, controller: str = "fafs", duration_s: float = 2.0
) -> np.ndarray:
    """Replay the frames a controller received in a lock-step run into a fresh controller node
    on a null bus; per cycle: the SYNC it sends, every frame it handles, its deadline hook."""
    received: list[tuple[int, object]] = []
    orig = ControllerNode.handle

    def capture(self, msg):  # type: ignore[no-untyped-def]
        received.append((self.cycle, msg))
        orig(self, msg)

    nodes: list[ControllerNode] = []
    orig_init = ControllerNode.__init__

    def init(self, *a, **kw):  # type: ignore[no-untyped-def]
        orig_init(self, *a, **kw)
        nodes.append(self)

    ControllerNode.handle = capture  # type: ignore[method-assign]
    ControllerNode.__init__ = init  # type: ignore[method-assign]
    try:
        result = lockstep.run_lockstep(
            LoopConfig(duration_s=duration_s, profile=profile, controller=controller)
        )
    finally:
        ControllerNode.handle = orig  # type: ignore[method-assign]
        ControllerNode.__init__ = orig_init  # type: ignore[method-assign]
    template = nodes[0]
    from hil.controllers.base import make_leg_units

    units = make_leg_units(controller, {}, period_s=result.profile.period_s)
    desired = [
        tuple(p.desired[k] for p in template.ports.values())
        for k in range(len(template.ports[1].desired))
    ]
    node = ControllerNode(
        dict(enumerate(units, start=1)),
        desired,
        _NullBus(),  # type: ignore[arg-type]
        template.protocol,
        fd=template.fd,
        period_s=template.period_s,
        force_limit_n=template.force_limit_n,
    )
    by_cycle: dict[int, list[object]] = {}
    for cycle, msg in received:
        by_cycle.setdefault(cycle, []).append(msg)
    times = []
    for k in range(len(desired)):
        frames = by_cycle.get(k, [])
        t0 = time.perf_counter()
        node.send_sync(k)
        for msg in frames:
            node.handle(msg)  # type: ignore[arg-type]
        node.on_deadline()
        times.append(time.perf_counter() - t0)
    return np.array(times[10:]) * 1e6


EMULATOR_STATES = ("enabled", "braked")
"""Cycles reported: all six drives in operation enabled with every brake released ("enabled"),
or every leg braked ("braked"); cycles in between (brake release, ramps) are not reported."""


def _emulator_state(node: EmulatorNode) -> str:
    """What the period just set up does: its plant advance follows these modes."""
    modes = node.driven.constraints.modes()
    if all(m is LegMode.BRAKED for m in modes):
        return "braked"
    if all(m is LegMode.FREE for m in modes) and all(
        s is State.OPERATION_ENABLED for s in node.drive_states()
    ):
        return "enabled"
    return "other"


def _timed_send(node: EmulatorNode, in_send: list[float]) -> None:
    """Wrap the node's bus ``send`` once so that the time inside it can be subtracted."""
    bus = node.bus
    if getattr(bus, "_bench_wrapped", False):
        return
    send = bus.send

    def timed_send(msg, timeout=None):  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        send(msg, timeout)
        in_send[0] += time.perf_counter() - t

    bus.send = timed_send  # type: ignore[method-assign]
    bus._bench_wrapped = True  # type: ignore[attr-defined]


def emulator_cycle_us(
    profile: str = "fd-1M-8M", controller: str = "fafs", duration_s: float = 3.0
) -> dict[str, np.ndarray]:
    """Per cycle k: the emulator's handling of SYNC k (plant advance included) and of the
    command frames that follow it, minus the time in ``bus.send``; by drive state."""
    per_cycle: dict[int, float] = {}
    state: dict[int, str] = {}
    in_send = [0.0]
    orig_handle = EmulatorNode.handle

    def timed(self: EmulatorNode, msg) -> None:  # type: ignore[no-untyped-def]
        _timed_send(self, in_send)
        s0 = in_send[0]
        t0 = time.perf_counter()
        orig_handle(self, msg)
        spent = time.perf_counter() - t0 - (in_send[0] - s0)
        if self.cycle < 0:  # NMT start before the first SYNC
            return
        per_cycle[self.cycle] = per_cycle.get(self.cycle, 0.0) + spent
        if msg.arbitration_id == self._sync_id:
            state[self.cycle] = _emulator_state(self)

    EmulatorNode.handle = timed  # type: ignore[method-assign]
    try:
        lockstep.run_lockstep(
            LoopConfig(duration_s=duration_s, profile=profile, controller=controller)
        )
    finally:
        EmulatorNode.handle = orig_handle  # type: ignore[method-assign]
    return {
        name: np.array([v for k, v in sorted(per_cycle.items()) if state.get(k) == name]) * 1e6
        for name in EMULATOR_STATES
    }


def _emulator_row(state: str, us: np.ndarray) -> str:
    if us.size == 0:
        return f"{state:10} {0:7d}"
    return (
        f"{state:10} {us.size:7d} {np.percentile(us, 50):7.1f} {np.percentile(us, 99):7.1f} "
        f"{us.max():8.1f}"
    )


HOLD_CYCLES = 500
"""Braked cycles appended to the replay: SYNC and commands go on after the safe stop, as in a
realtime run whose master keeps its clock running (a lock-step run ends as soon as all six
drives are braked, so it has only a handful of braked cycles)."""


def _hold_frames(
    node: EmulatorNode, last_commands: dict[int, can.Message], cycle: int, n: int
) -> list[can.Message]:
    """SYNC ``cycle`` and each leg's last command again, its alive counter ``n`` steps on."""
    protocol = node.protocol
    frames = [protocol.encode_sync(cycle, fd=node.fd)]
    decoder = protocol.decoder()
    for leg, msg in sorted(last_commands.items()):
        decoded = decoder.decode(msg)
        if not isinstance(decoded, Decoded):  # the run's own frame: cannot happen
            raise RuntimeError(f"hold frames: {decoded}")
        values = decoded.values
        frames.append(
            protocol.encode_unit_frame(
                leg,
                force_n=float(values["force_n"]),
                controlword=int(values["controlword"]),
                mode=int(values["mode"]),
                c_dq=float(values["c_dq"]),
                c_dq_rate=float(values["c_dq_rate"]),
                counter=((decoded.counter or 0) + n) % 16,
            )
        )
    return frames


def emulator_replay_us(
    profile: str = "fd-1M-8M", controller: str = "fafs", duration_s: float = 2.0
) -> dict[str, np.ndarray]:
    """Replay the frames the emulator received in a lock-step run into a fresh emulator (fresh
    plant, same setup) on a null bus, with ``HOLD_CYCLES`` braked cycles before the NMT stop;
    per cycle: every frame of that cycle through ``handle``, by drive state."""
    received: list[tuple[int, can.Message]] = []
    orig = EmulatorNode.handle

    def capture(self: EmulatorNode, msg: can.Message) -> None:
        received.append((self.cycle, msg))
        orig(self, msg)

    cfg = LoopConfig(duration_s=duration_s, profile=profile, controller=controller)
    EmulatorNode.handle = capture  # type: ignore[method-assign]
    try:
        lockstep.run_lockstep(cfg)
    finally:
        EmulatorNode.handle = orig  # type: ignore[method-assign]
    setup = lockstep.prepare(cfg)
    node = lockstep.make_emulator(setup, lockstep.make_driven_plant(setup, cfg))
    node.bus = _NullBus()  # type: ignore[assignment]
    sync_id = node._sync_id
    # a frame handled at emulator cycle c - 1 whose id is the SYNC starts cycle c
    cycles: list[list[can.Message]] = [[]]
    last_commands: dict[int, can.Message] = {}
    nmt_id = node._nmt_id
    for _, msg in received:
        if msg.arbitration_id == nmt_id and len(cycles) > 1:
            continue  # the NMT stop: the hold cycles come first
        if msg.arbitration_id == sync_id:
            cycles.append([])
        elif msg.arbitration_id in node._cmd_ids:
            last_commands[node._cmd_ids[msg.arbitration_id]] = msg
        cycles[-1].append(msg)
    for msg in cycles.pop(0):  # NMT start
        node.handle(msg)
    first_hold = len(cycles)
    cycles += [_hold_frames(node, last_commands, first_hold + n, n) for n in range(1, HOLD_CYCLES)]
    times: dict[str, list[float]] = {name: [] for name in EMULATOR_STATES}
    for frames in cycles:
        t0 = time.perf_counter()
        for msg in frames:
            node.handle(msg)
        spent = time.perf_counter() - t0
        state = _emulator_state(node)
        if state in times:
            times[state].append(spent)
    return {name: np.array(v) * 1e6 for name, v in times.items()}


def print_emulator() -> None:
    head = f"{'state':10} {'cycles':>7} {'p50':>7} {'p99':>7} {'max':>8}"
    print("Emulator per cycle, six drives: SYNC (state machines, watchdogs, brakes, feedback,")
    print("heartbeats, plant advance) + six command frames (us; fd-1M-8M, fafs, 2 substeps)")
    lockstep.run_lockstep(LoopConfig(duration_s=0.05))  # warm-up: numba's cache, imports
    print(f"(a) replaying the frames it received on a null bus, plus {HOLD_CYCLES} braked cycles:")
    print(head)
    by_state = emulator_replay_us()
    for name in EMULATOR_STATES:
        print(_emulator_row(name, by_state[name]))
    print("(b) inside a lock-step run on python-can's virtual bus, time in bus.send subtracted:")
    print(head)
    by_state = emulator_cycle_us()
    for name in EMULATOR_STATES:
        print(_emulator_row(name, by_state[name]))
    print("target: p50 <= 150 us per cycle, in both states")


CASE_RUNS = 3
CASE_TARGET_S = 3.0  # >= 2x real time for the 6 s trajectory


def lockstep_case_s(interface: str, runs: int = CASE_RUNS) -> list[tuple[float, float]]:
    """Wall and CPU time of ``runs`` lock-step runs of the default case on ``interface``, s
    (the CPU time of this process: what the run costs when other jobs share the cores)."""
    times = []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        lockstep.run_lockstep(LoopConfig(bus=BusConfig(interface)))
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    return times


def print_case() -> None:
    cfg = LoopConfig()
    print(
        f"One lock-step case: {cfg.duration_s:g} s demo trajectory, {cfg.profile} (1 kHz), "
        f"{cfg.controller}, recording and figures off, set-up included ({CASE_RUNS} runs, s)"
    )
    lockstep.run_lockstep(LoopConfig(duration_s=0.05))  # warm-up: numba's cache, imports
    for interface, note in (
        ("lockstep", "the in-process lock-step bus, as the sweep workers run it"),
        ("virtual", "python-can's virtual bus, the default"),
    ):
        times = lockstep_case_s(interface)
        wall = [w for w, _ in times]
        cpu = [c for _, c in times]
        print(
            f"{interface:9} wall {' / '.join(f'{t:.2f}' for t in wall)}, "
            f"cpu {' / '.join(f'{t:.2f}' for t in cpu)}; real-time factor (wall) "
            f"{cfg.duration_s / max(wall):.1f}x-{cfg.duration_s / min(wall):.1f}x ({note})"
        )
    print(f"target: wall <= {CASE_TARGET_S:g} s (>= 2x real time) on the lock-step bus")


def _row(profile: str, controller: str, us: np.ndarray) -> str:
    return (
        f"{profile:14} {controller:10} {us.mean():7.1f} {np.percentile(us, 50):7.1f} "
        f"{np.percentile(us, 99):7.1f} {us.max():8.1f}"
    )


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if args == ["--emulator"]:  # the emulator's figures only (quick, while optimizing)
        print_emulator()
        return
    if args == ["--case"]:  # one lock-step case's wall time only
        print_case()
        return
    head = f"{'profile':14} {'controller':10} {'mean':>7} {'p50':>7} {'p99':>7} {'max':>8}"
    cases = (
        ("fd-1M-8M", "fafs"),
        ("classical-1M", "fafs"),
        ("fd-1M-8M", "pid"),
        ("fd-1M-8M", "ccc"),
    )
    print("Controller compute per cycle, six leg units, decode + law + encode (us)")
    print("(a) the controller node alone, replaying the frames it received, on a null bus:")
    print(head)
    for profile, controller in cases:
        print(_row(profile, controller, controller_replay_us(profile, controller)))
    print("(b) inside a lock-step run on python-can's virtual bus, time in bus.send subtracted:")
    print(head)
    for profile, controller in cases[:1]:
        print(_row(profile, controller, controller_cycle_us(profile, controller)))
    print("target: <= 100 us per cycle")
    print_emulator()
    print_case()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_demo(LoopConfig(), Path(tmp))
        wall = time.perf_counter() - t0
    print(f"demo wall time (6 s at 1 kHz, MCAP log and figures): {wall:.1f} s (target <= 30 s)")


if __name__ == "__main__":
    main()
