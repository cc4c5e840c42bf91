"""The participants as separate loops (threads here, on one virtual channel; the same code runs
as processes over SocketCAN in tests/socketcan): identical payloads per identifier."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable
from typing import Any

import can
import pytest

from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
from hil.node.trajectory import HoldTrajectory, paper_trajectory
from hil.protocol.codec import Protocol
from hil.protocol.sync import SYNC_COUNTER_OVERFLOW
from hil.runs.lockstep import BusConfig, LoopConfig, run_lockstep
from hil.runs.processes import LockstepTimeoutError, ProcessStats, run_controller, serve_emulator

DURATION_S = 0.25
NMT_ID = Protocol.load().message("NMT").frame_id

MONITOR_CHECKS = frozenset(MONITOR_SCHEMA)


def _frames_of(bus: can.BusABC) -> dict[int, list[bytes]]:
    frames: dict[int, list[bytes]] = {}
    while (msg := bus.recv(timeout=0)) is not None:
        frames.setdefault(msg.arbitration_id, []).append(bytes(msg.data))
    return frames


def _from_first_sync(frames: dict[int, list[bytes]]) -> dict[int, list[bytes]]:
    """The NMT start is repeated until every process answered: its count depends on start-up
    timing and is left out; every other identifier must match exactly."""
    return {fid: p for fid, p in frames.items() if fid != NMT_ID}


def _threaded(
    profile: str, splits: list[tuple[tuple[int, ...], bool]], **extra: Any
) -> tuple[dict[int, list[bytes]], list[ProcessStats]]:
    channel = f"mp-{uuid.uuid4().hex}"
    cfg = LoopConfig(
        duration_s=DURATION_S, profile=profile, bus=BusConfig("virtual", channel), **extra
    )
    results: list[Any] = []
    errors: list[BaseException] = []

    def run(fn: Callable[[], ProcessStats]) -> None:
        try:
            results.append(fn())
        except BaseException as exc:
            errors.append(exc)

    with can.Bus(interface="virtual", channel=channel) as tap:
        threads = [threading.Thread(target=run, args=(lambda: serve_emulator(cfg, timeout_s=20),))]
        for legs, master in splits:
            if not master:
                threads.append(
                    threading.Thread(
                        target=run,
                        args=(
                            lambda legs=legs: run_controller(
                                cfg, legs=legs, sync_master=False, timeout_s=20
                            ),
                        ),
                    )
                )
        for t in threads:
            t.start()
        master_legs = next(legs for legs, master in splits if master)
        run(lambda: run_controller(cfg, legs=master_legs, sync_master=True, timeout_s=20))
        for t in threads:
            t.join(60)
        assert not errors, errors
        return _frames_of(tap), results


@pytest.mark.parametrize("profile", ["fd-1M-8M", "classical-1M"])
def test_separate_loops_give_the_in_process_payloads(profile: str) -> None:
    reference = run_lockstep(LoopConfig(duration_s=DURATION_S, profile=profile)).frames
    frames, stats = _threaded(profile, [((1, 2, 3, 4, 5, 6), True)])
    assert _from_first_sync(frames) == _from_first_sync(reference)
    assert all(s.deadline_cycles == 0 for s in stats)


@pytest.mark.parametrize("profile", ["fd-1M-8M", "classical-1M"])
def test_controller_split_over_two_loops_gives_the_same_payloads(profile: str) -> None:
    run = run_lockstep(LoopConfig(duration_s=DURATION_S, profile=profile))
    reference = run.frames
    frames, stats = _threaded(profile, [((1, 2, 3), True), ((4, 5, 6), False)])
    assert _from_first_sync(frames) == _from_first_sync(reference)
    assert all(s.cycles == run.stats["sync_cycles"] for s in stats), [s.cycles for s in stats]
    if profile == "fd-1M-8M":  # at 1 kHz the run crosses the SYNC counter's wrap (1..240):
        assert run.stats["sync_cycles"] > SYNC_COUNTER_OVERFLOW  # the non-master counted it
    emu = next(s for s in stats if s.role == "emulator")
    assert emu.extra["missing_commands"] == {}


def test_a_drive_fault_under_one_controller_process_stops_the_other_too() -> None:
    """Legs 4-6 in another process than the SYNC master: drive 5 faults; the process hosting
    it stops on its statusword, and the master, watching every drive's state, stops too."""
    faults = {
        "seed": 1,
        "fault": [{"kind": "drive_fault", "leg": 5, "cycle": 100, "code": "over_current"}],
    }
    _, stats = _threaded("fd-1M-8M", [((1, 2, 3), True), ((4, 5, 6), False)], faults=faults)
    nodes = {s.role: s.extra["lifecycle"] for s in stats if s.role != "emulator"}
    assert set(nodes) == {"controller (SYNC master)", "controller"}
    for life in nodes.values():
        stop = next(step for step in life if step["to"] == "stopping")
        assert stop["cycle"] == 100 and "leg 5" in stop["reason"], stop
        assert life[-1]["to"] == "fault"
    assert "of another node" in nodes["controller (SYNC master)"][1]["reason"]
    emu = next(s for s in stats if s.role == "emulator")
    assert set(emu.extra["drive_states"]) <= {"SWITCH_ON_DISABLED", "FAULT"}


def test_a_participant_alone_stops_with_a_clear_error() -> None:
    cfg = LoopConfig(duration_s=0.01, bus=BusConfig("virtual", f"alone-{uuid.uuid4().hex}"))
    with pytest.raises(LockstepTimeoutError, match=r"no frame for 0\.2 s"):
        serve_emulator(cfg, timeout_s=0.2)


def test_realtime_master_statistics_are_consistent() -> None:
    """A short fixed-rate run (threads, virtual bus): whatever the machine's load, every cycle
    is either run or skipped by the overrun policy, and lateness stays under a period."""
    channel = f"rt-{uuid.uuid4().hex}"
    rate = 100.0
    cycles = 30
    # gentle PID gains holding the start pose: stable with a 10 ms zero-order hold
    cfg = LoopConfig(
        duration_s=(cycles - 1) / rate,
        rate_hz=rate,
        bus=BusConfig("virtual", channel),
        controller="pid",
        controller_config={"Kp": 2e4, "Ki": 1e3, "Kd": 2e3},
        trajectory=HoldTrajectory(paper_trajectory().sample(0.0)[0]),
        # these gentle gains sag a few cm before the integral builds up: not this test's subject
        monitor={"tracking": {"limit_m": 0.2}},
    )
    errors: list[BaseException] = []

    def emulate() -> None:
        try:
            serve_emulator(cfg, timeout_s=20)
        except BaseException as exc:  # reported by the test
            errors.append(exc)

    t = threading.Thread(target=emulate)
    t.start()
    stats = run_controller(cfg, realtime=True, timeout_s=20)
    t.join(30)
    assert not errors, errors
    rt = stats.extra["realtime"]
    # every SYNC of the run (handshake, trajectory, stop) is a cycle run; an overrun skips
    # periods (time), never SYNC counter values (CiA 301: the counter counts SYNCs sent)
    assert rt["cycles_run"] == stats.cycles
    assert rt["cycles_skipped"] >= rt["overruns"] >= 0
    assert (rt["overruns"] == 0) == (rt["cycles_skipped"] == 0)
    life = stats.extra["lifecycle"]
    assert life[-1]["to"] in ("inactive", "fault")
    if life[-1]["to"] == "inactive":  # the whole trajectory, then the normal stop
        assert life[0]["to"] == "active" and life[-2]["reason"] == "end of run"
        assert stats.cycles > cycles
    else:  # overruns on a loaded machine: skipped SYNCs trip a check (counter jumps, missing
        # feedback, overruns) or the drives' SYNC watchdog: stopped with the reason logged
        # (or during the end-of-run stop: then the trip follows "; then")
        stop = next(t for t in life if t["to"] == "stopping")
        trip = stop["reason"]
        if trip == "end of run":
            trip = life[-1]["reason"].split("; then ", 1)[1]
        assert trip.split(":")[0] in MONITOR_CHECKS, life
    assert rt["policy"].startswith("skip")
    assert set(rt["legs"]) == {1, 2, 3, 4, 5, 6}
    assert stats.extra["transmit"]["policy"] == "drop"
    assert 0 <= rt["sync_lateness_us"]["p50"] <= rt["sync_lateness_us"]["max"]
    # after an overrun the time base slips to the current period: every SYNC goes out less
    # than a period after its (slipped) deadline
    assert rt["sync_lateness_us"]["max"] < 1e6 / rate
    if rt["overruns"]:
        return
    # absolute deadlines: lateness below a period bounds the drift over the run
    assert abs(rt["period_error_ppm"]) <= 2e6 / (cycles - 1)


def test_realtime_drives_fault_on_their_own_clock_when_the_master_dies() -> None:
    """The master stops sending at cycle 40 (as a killed process would: no NMT stop). The
    realtime emulator's drives count the missing SYNCs on their own clock and fault with an
    EMCY 0x8100 within drive.sync_timeout_periods (2) of the last SYNC, braking the legs."""
    from hil.protocol.cia402 import EmcyCode
    from hil.protocol.sync import CycleUnwrapper

    channel = f"rt-kill-{uuid.uuid4().hex}"
    rate = 50.0
    cfg = LoopConfig(
        duration_s=1.0,
        rate_hz=rate,
        bus=BusConfig("virtual", channel),
        controller="pid",
        controller_config={"Kp": 2e4, "Ki": 1e3, "Kd": 2e3},
        trajectory=HoldTrajectory(paper_trajectory().sample(0.0)[0]),
        monitor={"tracking": {"limit_m": 0.2}},
        kill_controller_at_cycle=40,
    )
    proto = Protocol.load()
    emcy_ids = {proto.message(f"EMCY_{leg}").frame_id: leg for leg in range(1, 7)}
    sync_id = proto.message("SYNC_FD").frame_id
    errors: list[BaseException] = []

    def emulate() -> None:
        try:
            serve_emulator(cfg, timeout_s=1.0, realtime=True)
        except BaseException as exc:  # the emulator gives up 1 s after the last frame
            errors.append(exc)

    with can.Bus(interface="virtual", channel=channel, fd=True) as tap:
        t = threading.Thread(target=emulate)
        t.start()
        master = run_controller(cfg, realtime=True, timeout_s=20)
        t.join(30)
        frames = []
        while (msg := tap.recv(timeout=0)) is not None:
            frames.append(msg)
    assert len(errors) == 1 and isinstance(errors[0], LockstepTimeoutError)
    syncs = [m for m in frames if m.arbitration_id == sync_id]
    assert len(syncs) <= 40  # nothing after the "kill"
    decoder = proto.decoder()
    last_sync = syncs[-1].timestamp
    unwrapper = CycleUnwrapper()
    for m in syncs:  # the SYNC counter (1..240) unwrapped: the last SYNC's cycle
        last_cycle = unwrapper.update(int(m.data[2])).cycle
    emcy = [(emcy_ids[m.arbitration_id], m) for m in frames if m.arbitration_id in emcy_ids]
    life = master.extra["lifecycle"]
    if any(step["to"] == "stopping" for step in life):
        # a loaded machine made the master overrun and stop before the "kill": the drives
        # are already braked (not operation enabled, so no watchdog to trip); nothing to see
        assert master.extra["realtime"]["overruns"] > 0, life
        return
    assert sorted(leg for leg, _ in emcy) == [1, 2, 3, 4, 5, 6]
    overran = master.extra["realtime"]["overruns"] > 0
    for _, m in emcy:
        decoded = decoder.decode(m)
        assert decoded.ok and decoded.values["error_code"] == EmcyCode.COMMUNICATION  # type: ignore[union-attr]
        # within sync_timeout_periods (2) + 1 periods of the last SYNC, counted on the drives'
        # own clock (the EMCY's cycle field: the period the drive was in, mod 256) -- periods,
        # not wall time, so a loaded machine cannot make this fail; earlier only if a loaded
        # machine made the master skip SYNCs (overruns), which trips the same watchdog
        periods = (int(decoded.values["cycle_counter"]) - last_cycle) % 256  # type: ignore[union-attr]
        assert periods <= 3 or overran, (periods, last_cycle)
        assert m.timestamp > last_sync or overran
