"""Loop benchmark: controller compute per cycle (six legs, decode + law + encode), demo wall time.

Run: ``make bench-loop`` (``python -m benchmarks.loop_bench``). Prints figures, asserts nothing.
The controller's time is measured around its frame handlers in a lock-step run, minus the time
spent inside the bus's ``send`` (python-can's virtual bus copies each frame once per receiver:
that is the bus's cost, not the controller's).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

import hil.lockstep as lockstep
from hil.controller_node import ControllerNode
from hil.demo import run_demo
from hil.lockstep import LoopConfig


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


def _row(profile: str, controller: str, us: np.ndarray) -> str:
    return (
        f"{profile:14} {controller:10} {us.mean():7.1f} {np.percentile(us, 50):7.1f} "
        f"{np.percentile(us, 99):7.1f} {us.max():8.1f}"
    )


def main() -> None:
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
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_demo(LoopConfig(), Path(tmp))
        wall = time.perf_counter() - t0
    print(f"demo wall time (6 s at 1 kHz, MCAP log and figures): {wall:.1f} s (target <= 30 s)")


if __name__ == "__main__":
    main()
