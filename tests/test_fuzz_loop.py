"""100 000 random frames thrown at the controller and the emulator during a lock-step run:
nothing raises, every one is counted with a reason, the legitimate traffic is unchanged."""

from __future__ import annotations

from collections import Counter

import can
import numpy as np
import pytest

from hil.protocol.codec import Decoded, Protocol
from hil.protocol.fuzz import Category, random_frames
from hil.runs.lockstep import LoopConfig, RunResult, run_lockstep

N_FRAMES = 100_000
DURATION_S = 0.3
# random identifiers, lengths, payloads, error and remote frames, FD and classical, and genuine
# frames of the fuzzer's own senders with one bit flipped (the near misses that a forged
# random payload would pass 1 time in ~1365 are measured in test_fuzz_decoder.py instead)
WEIGHTS = {
    Category.UNIFORM_STANDARD: 0.45,
    Category.UNIFORM_EXTENDED: 0.15,
    Category.AIMED_ID: 0.20,
    Category.ERROR_FRAME: 0.05,
    Category.REMOTE_FRAME: 0.05,
    Category.NEAR_BIT_FLIP: 0.10,
}
# a bus full of rejected frames would (rightly) stop the run; here the subject is that each
# is rejected and counted, so the window checks only warn
QUIET = {name: {"reaction": "warn"} for name in ("crc_failure", "counter_jump", "stale")}


@pytest.fixture(scope="module")
def runs() -> tuple[RunResult, RunResult, list[can.Message]]:
    protocol = Protocol.load()
    clean = run_lockstep(LoopConfig(duration_s=DURATION_S, monitor=QUIET))
    cycles = clean.stats["sync_cycles"]
    frames = [
        f.msg
        for f in random_frames(N_FRAMES + 200, 2026, protocol=protocol, weights=WEIGHTS)
        if f.category is not Category.GENUINE  # the corpus' warm-up frames are real ones
    ][:N_FRAMES]
    assert len(frames) == N_FRAMES
    per_cycle = -(-N_FRAMES // (cycles - 1))
    batches = [frames[i : i + per_cycle] for i in range(0, N_FRAMES, per_cycle)]

    def inject(k: int) -> list[can.Message]:
        batch = batches[k] if k < len(batches) else []
        for msg in batch:
            msg.timestamp = k * clean.profile.period_s
        return batch

    fuzzed = run_lockstep(LoopConfig(duration_s=DURATION_S, monitor=QUIET), injector=inject)
    return clean, fuzzed, frames


def test_nothing_escapes_and_the_run_ends_normally(runs: tuple[RunResult, ...]) -> None:
    clean, fuzzed, _ = runs
    assert fuzzed.stats["phase"] == clean.stats["phase"] == "inactive"
    assert fuzzed.stats["sync_cycles"] == clean.stats["sync_cycles"]


def _accepted_by_model(frames: list[can.Message], listened: set[str]) -> int:
    """How many fuzzed frames a receiver must accept on the non-cyclic messages it listens to,
    modelled with one fresh decoder fed only those frames in order: the CANopen NMT and
    heartbeats carry no CRC or counter (an in-range frame of the right length is valid), and
    an EMCY is an event (no counter history before the first one; its CRC passes 1 in 256).
    On the cyclic messages the legitimate senders' counters make every forgery fail here."""
    protocol = Protocol.load()
    decoder = protocol.decoder()
    n = 0
    for m in frames:
        layout = protocol.by_id(m.arbitration_id)
        if layout is None or m.is_extended_id or m.is_error_frame or layout.name not in listened:
            continue
        if isinstance(decoder.decode(m), Decoded):
            n += 1
    return n


def test_every_fuzzed_frame_is_rejected_and_counted_with_a_reason(runs: tuple) -> None:  # type: ignore[type-arg]
    clean, fuzzed, frames = runs
    assert clean.stats["controller_rejections"] == {}
    assert clean.stats["emulator_rejection_reasons"] == {}
    ctrl = Counter(fuzzed.stats["controller_rejections"])
    emu = Counter(fuzzed.stats["emulator_rejection_reasons"])
    emu.update(fuzzed.stats["emulator_rejections_other"])
    # the clean run's own: legitimate frames for other nodes (a virtual bus has no kernel
    # filter) and those after the NMT stop, which a stopped emulator ignores
    emu.subtract(clean.stats["emulator_rejections_other"])
    # accepted: only frames on the non-cyclic messages each node listens to (an accepted
    # forged EMCY is recorded as diagnosis and never acted on: the statusword is the trigger)
    legs = range(1, 7)
    master = {"NMT"} | {f"HEARTBEAT_{i}" for i in legs} | {f"EMCY_{i}" for i in legs}
    ctrl_acc = fuzzed.stats["controller_accepted"] - clean.stats["controller_accepted"]
    emu_acc = fuzzed.stats["emulator_accepted"] - clean.stats["emulator_accepted"]
    assert ctrl_acc == _accepted_by_model(frames, master) > 0
    assert emu_acc == _accepted_by_model(frames, {"NMT"})
    assert sum(ctrl.values()) + ctrl_acc == N_FRAMES  # each frame reached the controller once
    assert sum(emu.values()) + emu_acc == N_FRAMES  # and the emulator once
    for counts in (ctrl, emu):
        assert set(counts) <= {
            "not_subscribed",
            "unknown_id",
            "wrong_length",
            "wrong_format",
            "bad_crc",
            "stale",
            "counter_jump",
            "out_of_range",
        }
        assert counts["not_subscribed"] > 0.5 * N_FRAMES
        assert counts["bad_crc"] > 0 and counts["wrong_length"] > 0
    kinds = Counter(
        "error"
        if m.is_error_frame
        else "remote"
        if m.is_remote_frame
        else ("fd" if m.is_fd else "classical") + ("-ext" if m.is_extended_id else "")
        for m in frames
    )
    assert min(kinds.values()) > 1000 and len(kinds) == 6  # every kind was thrown


def test_the_legitimate_traffic_is_unchanged(runs: tuple) -> None:  # type: ignore[type-arg]
    clean, fuzzed, frames = runs
    injected: dict[int, Counter[bytes]] = {}
    for m in frames:
        injected.setdefault(m.arbitration_id, Counter())[bytes(m.data)] += 1
    for fid, payloads in clean.frames.items():
        extra = injected.get(fid, Counter())
        seen = fuzzed.frames[fid]
        # exactly the fuzzed frames were added on this identifier, nothing else changed
        assert Counter(seen) == Counter(payloads) + extra, hex(fid)
        if not extra:
            assert seen == payloads, hex(fid)
    assert np.array_equal(fuzzed.log.pose, clean.log.pose)
    assert np.array_equal(fuzzed.log.force, clean.log.force)


def test_with_the_default_monitor_the_polluted_bus_is_stopped() -> None:
    """The same kind of traffic with the default thresholds: three CRC failures in 1000
    cycles trip the safe stop, and the run ends in fault with every brake engaged."""
    protocol = Protocol.load()
    frames = [
        f.msg
        for f in random_frames(5000, 7, protocol=protocol, weights=WEIGHTS)
        if f.category is not Category.GENUINE
    ]
    batches = [frames[i : i + 50] for i in range(0, len(frames), 50)]

    def inject(k: int) -> list[can.Message]:
        return batches[k] if 10 <= k < len(batches) else []

    run = run_lockstep(LoopConfig(duration_s=DURATION_S), injector=inject)
    life = run.stats["lifecycle"]
    assert life[1]["to"] == "stopping" and life[1]["reason"].startswith("crc_failure"), life
    assert life[-1]["to"] == "fault"
    assert set(run.stats["drive_states"]) <= {"SWITCH_ON_DISABLED", "FAULT"}
