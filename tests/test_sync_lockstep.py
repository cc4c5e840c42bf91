"""Lock-step runs across many wraps of the SYNC counter (1..240, hil/protocol/sync.py): the
drives and the controller count the wraps, so a run is what it was with the 16-bit counter,
and a missing SYNC across a wrap is still a missing SYNC."""

from __future__ import annotations

import hashlib
from typing import Any

import pytest

from hil.protocol.cia402 import EmcyCode
from hil.protocol.codec import Protocol
from hil.protocol.sync import SYNC_COUNTER_OVERFLOW
from hil.runs.lockstep import LoopConfig, RunResult, run_lockstep

PROTOCOL = Protocol.load()
SYNC_IDS = {PROTOCOL.message(name).frame_id for name in ("SYNC", "SYNC_FD")}

# sha256 over "<id>:<sha256 of the id's payloads>" lines of every identifier but the SYNC, as
# the runs gave them with the 16-bit counter (commit 760e0a2, before the change). The SYNC is
# the only frame whose bytes changed; every other frame of these runs, across 2..4 wraps of
# the new counter, must be bit-identical. Re-record only for an intended change of the loop
# (the committed log tests/data/demo-fafs-0.2s.mcap changes with it).
BEFORE = {
    "fd-1M-8M": (1.0, 1160, "c8a7d9d2bbc256a05d13a9f49218b3c6acca41a0573044b0c58f1db171b6450d"),
    "classical-1M": (
        2.0,
        536,
        "4b3db01fa30536f8e0648f109fa4357fbde737cea646c3014923cbe67c724f84",
    ),
}


def _non_sync_digest(run: RunResult) -> str:
    lines = "".join(f"{fid:03x}:{d}\n" for fid, d in run.digest().items() if fid not in SYNC_IDS)
    return hashlib.sha256(lines.encode()).hexdigest()


@pytest.mark.parametrize("profile", sorted(BEFORE))
def test_a_run_across_several_wraps_keeps_every_frame_of_the_16_bit_counter(profile: str) -> None:
    duration_s, cycles, digest = BEFORE[profile]
    run = run_lockstep(LoopConfig(profile=profile, duration_s=duration_s))
    assert run.stats["sync_cycles"] == cycles > 2 * SYNC_COUNTER_OVERFLOW
    fd = profile.startswith("fd")
    syncs = run.frames[PROTOCOL.message("SYNC_FD" if fd else "SYNC").frame_id]
    assert syncs == [bytes(PROTOCOL.encode_sync(k, fd=fd).data) for k in range(cycles)]
    assert syncs[:SYNC_COUNTER_OVERFLOW] == syncs[SYNC_COUNTER_OVERFLOW : 2 * SYNC_COUNTER_OVERFLOW]
    # the drives saw every SYNC as the next cycle: no missing period, no command missed
    assert run.stats["emcy_sent"] == [] and run.stats["emulator_missing_commands"] == {}
    assert run.stats["emulator_rejections"] == 0
    assert run.stats["phase"] == "inactive"  # the normal end, after the safe stop
    assert _non_sync_digest(run) == digest


def _drop_syncs(first: int, last: int) -> dict[str, Any]:
    return {
        "seed": 3,
        "fault": [
            {
                "kind": "drop",
                "messages": ["SYNC_FD"],
                "direction": "rx",  # the emulator does not receive them
                "from_cycle": first,
                "to_cycle": last,
            }
        ],
    }


def test_two_syncs_lost_across_the_wrap_trip_every_drive_sync_watchdog() -> None:
    """SYNCs 479 (counter 240) and 480 (counter 1) never reach the drives; the next one,
    counter 2, is two periods late: drive.sync_timeout_periods = 2 trips at period 480."""
    run = run_lockstep(LoopConfig(duration_s=0.5, faults=_drop_syncs(479, 480)))
    assert run.stats["emcy_sent"] == [[480, leg, EmcyCode.COMMUNICATION] for leg in range(1, 7)]
    assert run.stats["drive_states"] == ["FAULT"] * 6
    stop = run.stats["lifecycle"][1]
    assert stop["cycle"] == 481 and "EMCY 0x8100" in stop["reason"], stop


def test_one_sync_lost_at_the_wrap_is_one_missing_period() -> None:
    """SYNC 480 (counter 1) lost: the drives integrate one period without SYNC (tolerated) and
    go on in step; no drive faults."""
    run = run_lockstep(LoopConfig(duration_s=0.5, faults=_drop_syncs(480, 480)))
    assert [e for e in run.stats["emcy_sent"] if e[2] == EmcyCode.COMMUNICATION] == []
    assert run.stats["emulator_missing_commands"] == {}
    assert run.stats["emulator_rejections"] == 0
