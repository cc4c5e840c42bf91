"""The loop closed over the bus in lock-step: determinism, convergence, isolation, bad frames."""

from __future__ import annotations

import gc
import types

import can
import numpy as np
import pytest

from hil.controllers.base import make_leg_units
from hil.node.controller_node import ControllerNode, LegPort, neighbours
from hil.node.trajectory import HoldTrajectory, paper_trajectory
from hil.protocol.codec import Protocol
from hil.runs.lockstep import LoopConfig, RunResult, run_lockstep

SHORT = 0.3


def _run(**kw: object) -> RunResult:
    return run_lockstep(LoopConfig(**kw))  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def fd_run() -> RunResult:
    return _run(duration_s=SHORT)


def test_lockstep_frames_are_bit_identical_between_runs(fd_run: RunResult) -> None:
    again = _run(duration_s=SHORT)  # a fresh virtual channel, new buses, new plant
    assert again.frames == fd_run.frames
    assert again.digest() == fd_run.digest()


def test_lockstep_classical_profile_is_deterministic_and_uses_its_frames() -> None:
    a = _run(duration_s=SHORT, profile="classical-1M")
    b = _run(duration_s=SHORT, profile="classical-1M")
    assert a.frames == b.frames
    proto = Protocol.load()
    names = {proto.by_id(fid).name for fid in a.frames}  # type: ignore[union-attr]
    legs = range(1, 7)
    per_leg = ("FEEDBACK", "EXCHANGE", "COMMAND", "HEARTBEAT", "UNIT_HEARTBEAT")
    assert names == {"NMT", "SYNC"} | {f"{m}_{i}" for m in per_leg for i in legs}
    n = a.stats["sync_cycles"]  # handshake + trajectory + stop
    by_name = {proto.by_id(f).name: p for f, p in a.frames.items()}  # type: ignore[union-attr]
    # every SYNC cycle: SYNC, six FEEDBACK, six COMMAND (handshake and stop ones included)
    every = {k: p for k, p in by_name.items() if k == "SYNC" or k.split("_")[0] in per_leg[::2]}
    assert len(every) == 13 and all(len(p) == n for p in every.values())
    # EXCHANGE only while the law runs: from activation to the quick stop of the final stop
    quick_stop = dict((phase, c) for c, phase in a.stats["stop_phases"])["quick_stop"]
    law = quick_stop - a.stats["active_cycle"]
    assert a.stats["active_cycle"] == 3 and law > a.stats["cycles"]
    assert all(len(by_name[f"EXCHANGE_{i}"]) == law for i in legs)
    # NMT start and NMT stop; each node answers the start once, the drives also the stop
    # (state 0x04); drive heartbeats at 10 Hz per drive, every 25th cycle at 250 Hz
    assert len(by_name["NMT"]) == 2
    assert all(len(by_name[f"UNIT_HEARTBEAT_{i}"]) == 1 for i in legs)
    beats = [len(by_name[f"HEARTBEAT_{i}"]) - 2 for i in legs]
    assert all(n // 25 <= b <= n // 25 + 1 for b in beats)
    assert a.stats["frames_on_bus"] == 13 * n + 6 * law + sum(beats) + 2 + 6 + 12


def test_every_cycle_carries_the_fd_schedule(fd_run: RunResult) -> None:
    proto = Protocol.load()
    names = {proto.by_id(fid).name for fid in fd_run.frames}  # type: ignore[union-attr]
    per_leg = ("FEEDBACK_FD", "UNIT", "HEARTBEAT", "UNIT_HEARTBEAT")
    assert names == {"NMT", "SYNC_FD"} | {f"{m}_{i}" for m in per_leg for i in range(1, 7)}
    assert fd_run.stats["emulator_missing_commands"] == {}
    for port in fd_run.stats["ports"].values():
        assert port == {
            "feedback_missing": 0,
            "cycles_missed": 0,
            "neighbour_stale": 0,
            "force_saturated": 0,
            "exchange_saturated": 0,
            "force_withheld": 0,
            "feedback_late": 0,
            "cycles_held": 0,
        }


def test_closed_loop_converges_when_gravity_is_compensated() -> None:
    """With condition (20) met from the start (D^G >= |K^G - G_i|: the legs' gravity shares at
    this pose are 3250 .. 3940 N), the loop drives the leg errors to the chatter floor of
    sign() over the bus; with Table 1's gains (K^G + D^G = 500 N) it settles with a sag."""
    start = paper_trajectory().sample(0.0)[0]
    target = HoldTrajectory(start + np.array([0.0, 0.0, 0.005, 0.0, 0.0, 0.0]))
    run = _run(
        duration_s=2.0,
        trajectory=target,
        initial_pose=start,
        controller_config={"K_G": 3600.0, "D_G_0": 1000.0},
    )
    dq = np.abs(run.log.dq)
    t = run.log.t_s
    assert dq[t < 0.01].min() > 3e-3  # the legs start about 5 mm short of the target
    assert dq[t > 1.8].max() < 1e-4
    table1 = _run(duration_s=2.0, trajectory=target, initial_pose=start)
    sag = table1.log.dq[table1.log.t_s > 1.8]
    assert 2e-3 < sag.mean() < 1e-2  # the steady error predicted by r = (G - K^G - D^G) / K_r
    assert np.ptp(sag[-1]) < 2e-4  # ... but synchronized


def test_paper_trajectory_short_run_tracks(fd_run: RunResult) -> None:
    long = _run(duration_s=1.5)
    table = long.log.table2()
    assert max(table[f"dq{i}"] for i in range(1, 7)) < 0.01
    assert max(table[f"eps{i}"] for i in range(1, 7)) < 0.005
    assert table["Z"] < 0.01


def test_classical_and_fd_schedules_agree_closely() -> None:
    """The FD schedule feeds the neighbours' terms one period late; the effect is small."""
    fd = _run(duration_s=1.2, profile="fd-1M-8M", rate_hz=250.0)
    classical = _run(duration_s=1.2, profile="classical-1M", rate_hz=250.0)
    a, b = fd.log.table2(), classical.log.table2()
    for row in ("X", "Y", "Z", "dq1", "dq4"):
        assert a[row] == pytest.approx(b[row], rel=0.1)


def _reachable(root: object, limit: int = 5000) -> set[int]:
    """Ids of the mutable objects reachable from ``root`` (modules, classes, functions aside)."""
    seen: set[int] = set()
    stack = [root]
    skip = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType)
    while stack and len(seen) < limit:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, skip):
            continue
        seen.add(id(obj))
        stack.extend(gc.get_referents(obj))
    return seen


def test_no_leg_unit_can_reach_another_in_memory() -> None:
    proto = Protocol.load()
    units = make_leg_units("fafs")
    desired = paper_trajectory()
    from hil.node.joint_trajectory import JointTrajectory
    from hil.platform.kinematics import Kinematics
    from hil.platform.params import load_params

    p = load_params()
    table = JointTrajectory(desired, Kinematics(p.base_joints_m, p.top_joints_m)).tabulate(
        1e-3, 0.01
    )
    with can.Bus(interface="virtual", channel="isolation-test") as bus:
        node = ControllerNode(
            dict(enumerate(units, start=1)),
            [table.desired(k) for k in range(len(table))],
            bus,
            proto,
            fd=True,
            period_s=1e-3,
            force_limit_n=5e4,
        )
        ports: list[LegPort] = list(node.ports.values())
        reach = {p.leg: _reachable(p) for p in ports}
        for a in ports:
            for b in ports:
                if a is b:
                    continue
                # nothing of b's (its unit, its buffers) is reachable from a
                for obj in (b, b.unit, b.received, b.held, b.stats):
                    assert id(obj) not in reach[a.leg], (a.leg, b.leg, type(obj))
        # each port listens only to its two neighbours' exchange frames
        for fid, (leg, listeners) in node._exchange.items():
            assert all(leg in neighbours(port.leg) for port in listeners), fid


def _bad_frames(proto: Protocol, cycle: int) -> list[can.Message]:
    """One of each kind of bad frame, on identifiers the controller and emulator listen to."""
    if cycle % 10 != 5:
        return []
    good = proto.encode_feedback(
        1, position_m=3.5, velocity_m_s=0.0, status=0x27, counter=cycle % 16, fd=True
    )
    bad_crc = can.Message(
        arbitration_id=good.arbitration_id,
        data=bytes([good.data[0] ^ 0x01]) + bytes(good.data[1:]),
        is_fd=True,
        bitrate_switch=True,
        is_extended_id=False,
    )
    wrong_len = can.Message(
        arbitration_id=good.arbitration_id,
        data=bytes(good.data[:6]),
        is_fd=True,
        is_extended_id=False,
    )
    classical = can.Message(
        arbitration_id=good.arbitration_id, data=bytes(good.data), is_fd=False, is_extended_id=False
    )
    unknown = can.Message(arbitration_id=0x555, data=b"\x00" * 8, is_extended_id=False)
    # a unit frame copied onto another leg's identifier: its data id no longer matches
    unit = proto.encode_unit_frame(
        2, force_n=1.0, controlword=0x0F, mode=10, c_dq=0.0, c_dq_rate=0.0, counter=cycle % 16
    )
    copied = can.Message(
        arbitration_id=unit.arbitration_id + 1,
        data=bytes(unit.data),
        is_fd=True,
        bitrate_switch=True,
        is_extended_id=False,
    )
    return [bad_crc, wrong_len, classical, unknown, copied]


def test_bad_frames_are_rejected_counted_and_never_used(fd_run: RunResult) -> None:
    proto = Protocol.load()
    # the monitor would (rightly) stop a bus with this many CRC failures; here the subject is
    # that they are rejected and never used, so its window checks only warn
    quiet = {name: {"reaction": "warn"} for name in ("crc_failure", "counter_jump", "stale")}
    attacked = run_lockstep(
        LoopConfig(duration_s=SHORT, monitor=quiet), injector=lambda k: _bad_frames(proto, k)
    )
    assert attacked.stats["phase"] == "inactive"  # the whole run, then the normal stop
    assert attacked.stats["monitor_counts"].get("crc_failure", 0) > 0  # seen, and warned
    cycles = fd_run.stats["sync_cycles"]
    injected: dict[int, list[bytes]] = {}
    for k in range(cycles):
        for m in _bad_frames(proto, k):
            injected.setdefault(m.arbitration_id, []).append(bytes(m.data))
    n_attacks = len([k for k in range(cycles) if k % 10 == 5])
    assert n_attacks > 0 and 0x555 in attacked.frames  # the bad frames really were on the bus
    # the legitimate senders' frames are not changed by a single bit
    for fid, payloads in fd_run.frames.items():
        got = [p for p in attacked.frames[fid] if p not in injected.get(fid, [])]
        assert got == payloads, hex(fid)
    assert np.array_equal(attacked.log.pose, fd_run.log.pose)
    assert np.array_equal(attacked.log.force, fd_run.log.force)
    rej = attacked.stats["controller_rejections"]
    # the corrupted feedback, and the unit frame copied onto UNIT_3 (leg 3's neighbours and the
    # SYNC master listen to it): both fail the CRC with its data id
    assert rej.get("bad_crc") == 2 * n_attacks
    assert rej.get("wrong_length") == n_attacks
    assert rej.get("wrong_format") == n_attacks
    emu = attacked.stats["emulator_rejection_reasons"]
    assert emu.get("bad_crc") == n_attacks  # the drive of leg 3 refuses the copied command
