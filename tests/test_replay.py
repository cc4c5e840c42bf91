"""``hil replay``: against the controller (the firmware regression check), export/import to
python-can formats, damaged logs, DBC version check (issue 6, first slice)."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import can
import pytest
from mcap.reader import make_reader

from hil.cli import EXIT_OK, EXIT_PROBLEM, EXIT_USAGE, main
from hil.logs.record import McapRecorder
from hil.logs.replay import (
    DbcMismatchError,
    LogContents,
    check_dbc,
    drive_frame_ids,
    read_log,
    replay_against_controller,
)
from hil.node.controller_node import NMT_STOP
from hil.protocol.cia402 import CONTROLWORD, Command
from hil.protocol.codec import Protocol
from hil.runs.lockstep import LoopConfig, run_lockstep

DATA = Path(__file__).parent / "data"
COMMITTED_LOG = DATA / "demo-fafs-0.2s.mcap"  # hil demo --duration-s 0.2 (fafs, fd-1M-8M)
COMMITTED_LOG_MAX_BYTES = 700_000
"""Keeps the committed log small. Was 400 kB when a run was its trajectory only (201 cycles
for 0.2 s); a run now also holds the enable handshake and the safe stop at the end (409 SYNC
cycles for 0.2 s, ~620 kB), so the bound grew with it."""
K_R_0 = 50000.0  # fafs default K_r_hat(0)


def flip_bit(value: float, bit: int) -> float:
    (raw,) = struct.unpack("<Q", struct.pack("<d", value))
    (flipped,) = struct.unpack("<d", struct.pack("<Q", raw ^ (1 << bit)))
    return float(flipped)


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--duration-s", "0.3", "--no-plots"]) == EXIT_OK
    return out / "run.mcap"


def demo_stats(log: Path) -> dict[str, Any]:
    """The run's own statistics (hil demo's stats.json next to its run.mcap)."""
    stats: dict[str, Any] = json.loads((log.parent / "stats.json").read_text())
    return stats


def transitions(records: list[dict[str, object]]) -> list[tuple[object, object, object]]:
    return [(t["cycle"], t["from"], t["to"]) for t in records]


def frames_of(contents: LogContents, *names: str) -> list[can.Message]:
    protocol = Protocol.load()
    ids = {protocol.message(name).frame_id for name in names}
    return [m for _, m in contents.frames if m.arbitration_id in ids and not m.is_extended_id]


def frame_key(msg: can.Message) -> tuple[object, ...]:
    return (
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_fd,
        msg.bitrate_switch,
        msg.is_remote_frame,
        msg.is_error_frame,
        bytes(msg.data),
    )


# --- replay against the controller -----------------------------------------------------------
def test_replay_unchanged_controller_has_no_difference(
    demo_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stats = demo_stats(demo_log)
    assert main(["replay", str(demo_log), "--against-controller"]) == EXIT_OK
    out = capsys.readouterr().out
    # every SYNC cycle of the run: enable handshake, trajectory, safe stop (not only the steps)
    sync_cycles = stats["sync_cycles"]
    assert sync_cycles > stats["cycles"] + stats["active_cycle"]
    steps = (
        f"({stats['cycles']} trajectory steps from cycle {stats['active_cycle']}, ends inactive)"
    )
    assert f"replayed {sync_cycles} cycles {steps}" in out
    assert f"{6 * sync_cycles} command frames compared, 0 differences" in out
    assert f"cycle {stats['active_cycle']} inactive -> active" in out
    report = replay_against_controller(read_log(demo_log))
    assert report.cycles == sync_cycles and report.compared == 6 * sync_cycles
    assert report.logged_commands == report.compared
    assert report.steps == stats["cycles"]
    assert report.active_cycle == stats["active_cycle"]
    assert report.phase == stats["phase"] == "inactive"
    assert report.finished_cycle == sync_cycles - 1  # the master stops after that SYNC
    assert transitions(report.lifecycle) == transitions(stats["lifecycle"])
    assert report.problems == [] and report.differences == []


def test_replay_catches_one_bit_change_of_a_gain(
    demo_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # mantissa bit 32 of K_r_0: a relative change of 2**-20. (The last mantissa bit changes the
    # force by ~1e-12 N, far below the DBC's 0.01 N resolution: no frame on the bus changes.)
    changed = flip_bit(K_R_0, 32)
    status = main(["replay", str(demo_log), "--against-controller", "--set", f"K_r_0={changed!r}"])
    assert status == EXIT_PROBLEM
    out = capsys.readouterr().out
    # the handshake's commands (force 0) are the same; the first force differs at step 0
    active = demo_stats(demo_log)["active_cycle"]
    assert f"cycle {active} (step 0) leg 1 UNIT_1: force_n: logged " in out
    assert ", new " in out
    line = next(x for x in out.splitlines() if x.startswith("replayed"))
    assert "0 differences" not in line


def test_replay_report_names_cycle_leg_and_values(demo_log: Path) -> None:
    contents = read_log(demo_log)
    stats = demo_stats(demo_log)
    report = replay_against_controller(contents, {"K_r_0": flip_bit(K_R_0, 32)})
    assert report.compared == 6 * stats["sync_cycles"] and report.differences
    first = report.differences[0]
    assert (first.cycle, first.leg, first.message) == (stats["active_cycle"], 1, "UNIT_1")
    assert first.when == "step 0"
    assert first.logged is not None and first.new is not None
    assert first.logged["force_n"] != first.new["force_n"]
    assert abs(first.logged["force_n"] - first.new["force_n"]) < 1.0  # decoded, in N


def test_committed_log_replays_against_the_current_controller(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The CI regression check: a controller change that alters any command frame fails here
    (re-record tests/data/demo-fafs-0.2s.mcap with `hil demo --duration-s 0.2` if intended)."""
    assert COMMITTED_LOG.stat().st_size < COMMITTED_LOG_MAX_BYTES
    contents = read_log(COMMITTED_LOG)
    syncs = len(frames_of(contents, "SYNC_FD"))
    commands = frames_of(contents, *(f"UNIT_{leg}" for leg in range(1, 7)))
    assert len(commands) == 6 * syncs
    assert main(["replay", str(COMMITTED_LOG), "--against-controller"]) == EXIT_OK
    out = capsys.readouterr().out
    assert f"replayed {syncs} cycles" in out
    assert f"{len(commands)} command frames compared, 0 differences" in out
    # the log holds the whole lifecycle: handshake, law (enable operation), quick stop (the
    # drives brake and stay disabled under it until the NMT stop)
    controlwords = {
        int(Protocol.load().codec("UNIT_1").unpacker(bytearray(m.data))[0]["controlword"])
        for m in commands
    }
    assert controlwords == {
        CONTROLWORD[c]
        for c in (
            Command.SHUTDOWN,
            Command.SWITCH_ON,
            Command.ENABLE_OPERATION,
            Command.QUICK_STOP,
        )
    }


def test_replay_classical_profile(tmp_path: Path) -> None:
    path = tmp_path / "classical.mcap"
    result = run_lockstep(LoopConfig(profile="classical-1M", duration_s=0.1, record_path=path))
    assert result.stats["cycles"] == 26  # 250 Hz: 0.1 s of trajectory
    contents = read_log(path)
    report = replay_against_controller(contents)
    sync_cycles = result.stats["sync_cycles"]
    assert report.cycles == sync_cycles and report.compared == 6 * sync_cycles
    assert report.active_cycle == result.stats["active_cycle"] and report.steps == 26
    assert report.differences == [] and report.problems == [] and report.network_ready
    assert replay_against_controller(contents, {"K_eps": flip_bit(50000.0, 40)}).differences


def test_drive_frames_are_chosen_by_dbc_senders() -> None:
    protocol = Protocol.load()
    names = {protocol.by_id(fid).name for fid in drive_frame_ids(protocol)}  # type: ignore[union-attr]
    assert "FEEDBACK_FD_3" in names and "HEARTBEAT_6" in names and "FEEDBACK_1" in names
    assert not names & {"SYNC", "SYNC_FD", "NMT", "UNIT_1", "COMMAND_1", "UNIT_HEARTBEAT_1"}


def cycles_of(contents: LogContents) -> list[tuple[int, list[tuple[str, can.Message]]]]:
    """The log's frames cut at each SYNC: (cycle, frames from that SYNC to the next); the
    frames before the first SYNC are cycle -1."""
    sync_id = Protocol.load().message("SYNC_FD").frame_id
    out: list[tuple[int, list[tuple[str, can.Message]]]] = [(-1, [])]
    for bus, msg in contents.frames:
        if msg.arbitration_id == sync_id:
            out.append((out[-1][0] + 1, []))
        out[-1][1].append((bus, msg))
    return out


def rewrite_frames(
    contents: LogContents, path: Path, frames: list[tuple[str, can.Message]]
) -> Path:
    with McapRecorder(
        path, metadata=contents.run, dbc_text=contents.metadata["dbc"]["text"]
    ) as rec:
        for bus, msg in frames:
            rec.record_frame(bus, msg)
    return path


def test_replay_checks_the_enable_handshake_controlwords(tmp_path: Path) -> None:
    """A handshake command (force 0) whose controlword differs is a difference too: here the
    log's leg 2 got 'enable operation' at cycle 1, where the controller sends 'switch on'."""
    protocol = Protocol.load()
    contents = read_log(COMMITTED_LOG)
    unit_2 = protocol.message("UNIT_2").frame_id
    frames = []
    for cycle, part in cycles_of(contents):
        for bus, msg in part:
            if cycle == 1 and msg.arbitration_id == unit_2:
                values = protocol.codec("UNIT_2").unpacker(bytearray(msg.data))[0]
                assert values["controlword"] == CONTROLWORD[Command.SWITCH_ON]
                msg = protocol.encode_unit_frame(
                    2, force_n=0.0, controlword=CONTROLWORD[Command.ENABLE_OPERATION], mode=10,
                    c_dq=0.0, c_dq_rate=0.0, counter=1,
                )  # fmt: skip
                msg.timestamp = part[0][1].timestamp
            frames.append((bus, msg))
    report = replay_against_controller(
        read_log(rewrite_frames(contents, tmp_path / "hs.mcap", frames))
    )
    assert [(d.cycle, d.leg, d.when) for d in report.differences] == [(1, 2, "enable")]
    assert "controlword: logged 15.0, new 7.0" in str(report.differences[0])
    assert report.problems == []


def test_replay_checks_the_end_of_run_stop(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The run ends with the safe stop and the master's NMT stop: a log whose master stopped
    one cycle early (the last cycle's frames cut, the NMT stop kept) or that has no NMT stop
    is reported, exit status 1."""
    contents = read_log(COMMITTED_LOG)
    parts = cycles_of(contents)
    last, tail = parts[-1]
    nmt = Protocol.load().message("NMT").frame_id
    stop = [(b, m) for b, m in tail if m.arbitration_id == nmt]
    assert [bytes(m.data)[0] for _, m in stop] == [NMT_STOP]
    early = [f for _, part in parts[:-1] for f in part] + stop
    path = rewrite_frames(contents, tmp_path / "early.mcap", early)
    assert main(["replay", str(path), "--against-controller"]) == EXIT_PROBLEM
    out = capsys.readouterr().out
    assert f"run: the log's master sent NMT stop after cycle {last - 1}, where the controller " \
        "is not finished (phase stopping, stop phase quick_stop)" in out  # fmt: skip
    assert ", 0 differences, 1 problems" in out
    no_stop = [
        f for f in contents.frames if f[1].arbitration_id != nmt or bytes(f[1].data)[0] != NMT_STOP
    ]
    path = rewrite_frames(contents, tmp_path / "no-stop.mcap", no_stop)
    report = replay_against_controller(read_log(path))
    assert report.problems == [f"the log ends after cycle {last} without the master's NMT stop"]
    assert report.differences == []


def test_replay_feeds_the_drives_emcy(tmp_path: Path) -> None:
    """A drive fault in the log: the replayed controller stops on it like the logged one (same
    transitions, same commands). The EMCY frames are fed too: the trip's reason names the
    EMCY (the statusword trips, the EMCY is diagnosis); without them it does not."""
    path = tmp_path / "emcy.mcap"
    fault = {"kind": "drive_fault", "leg": 3, "cycle": 50, "code": "over_current"}
    result = run_lockstep(
        LoopConfig(duration_s=0.1, record_path=path, faults={"seed": 1, "fault": [fault]})
    )
    stats = result.stats
    assert stats["phase"] == "fault" and stats["emcy_sent"]
    contents = read_log(path)
    report = replay_against_controller(contents)
    assert report.differences == [] and report.problems == []
    assert report.compared == 6 * stats["sync_cycles"]
    assert report.lifecycle == stats["lifecycle"]  # reasons too: the EMCY's code is named
    assert "EMCY 0x2310" in str(report.lifecycle[1]["reason"])
    emcy = {Protocol.load().message(f"EMCY_{leg}").frame_id for leg in range(1, 7)}
    assert any(m.arbitration_id in emcy for _, m in contents.frames)
    without = [f for f in contents.frames if f[1].arbitration_id not in emcy]
    other = replay_against_controller(
        read_log(rewrite_frames(contents, tmp_path / "x.mcap", without))
    )
    assert other.lifecycle != report.lifecycle
    assert not any("EMCY" in str(t["reason"]) for t in other.lifecycle)


# --- DBC version -----------------------------------------------------------------------------
def rewrite(contents: LogContents, path: Path, run: dict[str, str]) -> Path:
    """The log's frames and metadata, with another ``run`` record."""
    with McapRecorder(path, metadata=run, dbc_text=contents.metadata["dbc"]["text"]) as rec:
        for bus, msg in contents.frames:
            rec.record_frame(bus, msg)
    return path


def test_log_of_another_dbc_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    contents = read_log(COMMITTED_LOG)
    current = contents.run["dbc_sha256"]
    other = "0" * 64
    path = rewrite(contents, tmp_path / "other-dbc.mcap", {**contents.run, "dbc_sha256": other})
    assert main(["replay", str(path), "--against-controller"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert other in err and current in err and "--accept-dbc-mismatch" in err
    status = main(["replay", str(path), "--against-controller", "--accept-dbc-mismatch"])
    assert status == EXIT_OK
    assert "warning" in capsys.readouterr().err
    with pytest.raises(DbcMismatchError):
        check_dbc(read_log(path), Protocol.load(), accept_mismatch=False)


def test_dbc_hash_falls_back_to_the_dbc_text(tmp_path: Path) -> None:
    contents = read_log(COMMITTED_LOG)
    run = {k: v for k, v in contents.run.items() if k != "dbc_sha256"}  # an older log
    path = rewrite(contents, tmp_path / "old.mcap", run)
    assert check_dbc(read_log(path), Protocol.load(), accept_mismatch=False) is None


# --- export / import -------------------------------------------------------------------------
TIME_RESOLUTION_S = {".log": 1e-6, ".asc": 1e-6, ".blf": 1e-9, ".csv": 1e-6, ".mf4": 1e-9,
                     ".trc": 1.2e-6}  # fmt: skip
"""blf: ns; mf4: float64 seconds from the first frame; trc: the start (in days, read back to the
microsecond) and each offset (ms with 3 decimals) rounded to 1 us: 0.5 + 0.5 us, and 0.16 us
of the start's float64 days."""


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".mf4", ".trc"])
def test_mcap_to_python_can_format_and_back_keeps_every_frame(
    tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    original = read_log(COMMITTED_LOG)
    exported = tmp_path / f"run{suffix}"
    back = tmp_path / "back.mcap"
    assert main(["replay", str(COMMITTED_LOG), "--export", str(exported)]) == EXIT_OK
    assert main(["replay", str(exported), "--import", str(back)]) == EXIT_OK
    assert f"imported {len(original.frames)} frames" in capsys.readouterr().out
    again = read_log(back)
    with open(COMMITTED_LOG, "rb") as f:  # the writer's own count, from the summary section
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    written = {ch.topic: summary.statistics.channel_message_counts[cid]
               for cid, ch in summary.channels.items()}  # fmt: skip
    assert again.error is None and len(again.frames) == len(original.frames)
    assert len(original.frames) == written["/can/virtual/frames"]
    for (_, a), (_, b) in zip(original.frames, again.frames, strict=True):
        assert frame_key(a) == frame_key(b)
        assert abs(a.timestamp - b.timestamp) <= TIME_RESOLUTION_S[suffix]
    # the imported log has the decoded channels too, and replays against the controller
    with open(back, "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}  # type: ignore[union-attr]
    assert any(t.endswith("/UNIT_1") for t in topics)
    assert any(t.endswith("/FEEDBACK_FD_6") for t in topics)


def test_csv_carries_no_fd_flags_and_import_takes_them_from_the_dbc(tmp_path: Path) -> None:
    """python-can's CSV has no FD/BRS columns: LogReader gives classical frames; our import
    restores the flags of every frame whose identifier and length match the DBC."""
    original = read_log(COMMITTED_LOG)
    path = tmp_path / "run.csv"
    assert main(["replay", str(COMMITTED_LOG), "--export", str(path)]) == EXIT_OK
    raw = list(can.LogReader(str(path)))
    assert any(m.is_fd for _, m in original.frames)
    assert not any(m.is_fd or m.bitrate_switch for m in raw)
    assert [bytes(m.data) for m in raw] == [bytes(m.data) for _, m in original.frames]


def test_candump_log_from_a_rig_imports(tmp_path: Path) -> None:
    """A `candump -L` line (an FD frame uses ##<flags>) imports and decodes."""
    protocol = Protocol.load()
    sync = protocol.encode_sync(3, fd=True)
    classic = protocol.encode_sync(3, fd=False)
    path = tmp_path / "rig.log"
    path.write_text(
        f"(1700000000.000100) can0 {sync.arbitration_id:03X}##1{bytes(sync.data).hex().upper()}\n"
        f"(1700000000.000200) can0 {classic.arbitration_id:03X}#{bytes(classic.data).hex()}\n"
    )
    out = tmp_path / "rig.mcap"
    assert main(["replay", str(path), "--import", str(out)]) == EXIT_OK
    got = read_log(out)
    assert [(b, m.arbitration_id, m.is_fd, m.bitrate_switch) for b, m in got.frames] == [
        ("can0", sync.arbitration_id, True, True),
        ("can0", classic.arbitration_id, False, False),
    ]
    assert got.frames[0][1].timestamp == pytest.approx(1700000000.0001, abs=1e-6)
    with open(out, "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}  # type: ignore[union-attr]
    assert {"/can/can0/SYNC_FD", "/can/can0/SYNC"} <= topics


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".mf4", ".trc"])
def test_wall_clock_timestamps_survive_export(tmp_path: Path, suffix: str) -> None:
    """A rig log (epoch timestamps) through each format: ASC's start is to the millisecond."""
    path = tmp_path / "rig.log"
    path.write_text("(1700000000.000100) can0 1A0##30300\n(1700000000.001234) can0 080#00000000\n")
    assert main(["replay", str(path), "--import", str(tmp_path / "a.mcap")]) == EXIT_OK
    out = tmp_path / f"rig{suffix}"
    assert main(["replay", str(tmp_path / "a.mcap"), "--export", str(out)]) == EXIT_OK
    assert main(["replay", str(out), "--import", str(tmp_path / "b.mcap")]) == EXIT_OK
    times = [m.timestamp for _, m in read_log(tmp_path / "b.mcap").frames]
    start_resolution = {".asc": 1e-3, ".trc": 1.2e-6}.get(suffix, 1e-6)
    assert times[0] == pytest.approx(1700000000.0001, abs=start_resolution)
    assert times[1] - times[0] == pytest.approx(0.001134, abs=1e-6)


# --- damaged logs ----------------------------------------------------------------------------
def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(start, length) of every chunk record of a complete log."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


@pytest.mark.parametrize("fraction", [0.0001, 0.1, 0.5, 0.75, 0.999])
def test_truncated_log_is_read_as_far_as_readable(tmp_path: Path, fraction: float) -> None:
    full = read_log(COMMITTED_LOG)
    data = COMMITTED_LOG.read_bytes()
    cut = tmp_path / "cut.mcap"
    size = int(len(data) * fraction)
    cut.write_bytes(data[:size])
    got = read_log(cut)
    assert got.error is not None
    assert got.error.size == size and got.error.offset <= size
    assert got.error.frames == len(got.frames)
    assert f"is damaged at byte {got.error.offset} of {size}" in str(got.error)
    assert "truncated" in str(got.error)
    # the frames read are exactly the log's first frames: every chunk completed before the cut
    assert [frame_key(m) for _, m in got.frames] == [
        frame_key(m) for _, m in full.frames[: len(got.frames)]
    ]
    complete = [start for start, length in chunk_offsets(COMMITTED_LOG) if start + length <= size]
    if complete:
        assert got.error.offset >= complete[-1]  # at most the cut chunk (and its index) lost
        assert len(got.frames) > 0
    else:
        assert got.frames == []  # cut in the header or the metadata (the DBC text is ~100 kB)
    if fraction > 0.99:
        assert len(got.frames) == len(full.frames)  # only the summary section is lost


def test_truncated_log_replay_and_export_stop_with_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = COMMITTED_LOG.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    got = read_log(cut)
    exported = tmp_path / "cut.log"
    assert main(["replay", str(cut), "--export", str(exported)]) == EXIT_PROBLEM
    err = capsys.readouterr().err
    assert f"of {len(data) // 2}" in err and f"{len(got.frames)} frames read" in err
    assert "is damaged at byte" in err and "truncated" in err and len(err.splitlines()) == 1
    assert len(list(can.LogReader(str(exported)))) == len(got.frames)
    # the complete cycles before the cut still match the controller
    assert main(["replay", str(cut), "--against-controller"]) == EXIT_PROBLEM
    captured = capsys.readouterr()
    assert ", 0 differences" in captured.out and "is damaged at byte" in captured.err


def test_corrupt_chunk_stops_the_reader(tmp_path: Path) -> None:
    data = bytearray(COMMITTED_LOG.read_bytes())
    chunks = chunk_offsets(COMMITTED_LOG)
    start, length = chunks[len(chunks) // 2]
    data[start + length - 40 : start + length - 24] = bytes(16)  # inside its compressed records
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    got = read_log(bad)
    assert got.error is not None and chunks[0][0] < got.error.offset <= start
    assert "CRC" in got.error.detail or "rror" in got.error.detail
    assert 0 < len(got.frames) < len(read_log(COMMITTED_LOG).frames)


def test_missing_log_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(tmp_path / "none.mcap")]) == EXIT_USAGE
    assert "cannot be read" in capsys.readouterr().err


# --- onto a bus ------------------------------------------------------------------------------
def _onto_bus(log: Path, *extra: str) -> list[can.Message]:
    import uuid

    channel = f"replay-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel, fd=True) as rx:
        status = main(
            ["replay", str(log), "--onto-bus", "--interface", "virtual", "--channel", channel,
             "--as-fast-as-possible", *extra]
        )  # fmt: skip
        assert status == EXIT_OK
        received = []
        while (msg := rx.recv(timeout=0)) is not None:
            received.append(msg)
    return received


def test_replay_onto_bus_sends_every_frame_in_order(
    demo_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logged = [m for _, m in read_log(demo_log).frames]
    received = _onto_bus(demo_log)
    assert [frame_key(m) for m in received] == [frame_key(m) for m in logged]
    assert f"sent {len(logged)} of {len(logged)} frames" in capsys.readouterr().out


def test_replay_onto_bus_only_some_senders_or_messages(demo_log: Path) -> None:
    protocol = Protocol.load()
    logged = [m for _, m in read_log(demo_log).frames]
    drives = ",".join(f"DRIVE_{i}" for i in range(1, 7))
    received = _onto_bus(demo_log, "--only-senders", drives)
    ids = drive_frame_ids(protocol)
    assert [frame_key(m) for m in received] == [
        frame_key(m) for m in logged if m.arbitration_id in ids
    ]
    assert received
    sync_fd = protocol.message("SYNC_FD").frame_id
    syncs = _onto_bus(demo_log, "--only-messages", "SYNC_FD,FEEDBACK_FD_1")
    fb1 = protocol.message("FEEDBACK_FD_1").frame_id
    assert [frame_key(m) for m in syncs] == [
        frame_key(m) for m in logged if m.arbitration_id in (sync_fd, fb1)
    ]
    both = _onto_bus(
        demo_log, "--only-senders", "DRIVE_1", "--only-messages", "SYNC_FD,FEEDBACK_FD_1"
    )
    assert {m.arbitration_id for m in both} == {fb1}


def test_replay_onto_bus_refuses_unknown_names_and_a_missing_channel(
    demo_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(demo_log), "--onto-bus", "--channel", "x",
                 "--only-senders", "DRIVE_9"]) == EXIT_USAGE  # fmt: skip
    assert "no DBC node DRIVE_9" in capsys.readouterr().err
    assert main(["replay", str(demo_log), "--onto-bus"]) == EXIT_USAGE
    assert "--channel" in capsys.readouterr().err


def test_replay_onto_a_real_interface_needs_arm(capsys: pytest.CaptureFixture[str]) -> None:
    """The log's command frames would command real drives: a real interface (pcan) is refused
    without --arm, before any bus is opened; a SocketCAN channel that does not exist (can0
    here) is refused as missing, without advising --arm."""
    args = ["replay", str(COMMITTED_LOG), "--onto-bus", "--interface", "pcan",
            "--channel", "PCAN_USBBUS1", "--as-fast-as-possible"]  # fmt: skip
    assert main(args) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "interface 'pcan' channel 'PCAN_USBBUS1' is a real interface" in err
    assert "pass --arm" in err
    args = ["replay", str(COMMITTED_LOG), "--onto-bus", "--interface", "socketcan",
            "--channel", "can0", "--as-fast-as-possible"]  # fmt: skip
    assert main(args) == EXIT_USAGE
    out, err = capsys.readouterr()
    assert "interface 'socketcan' channel 'can0': there is no network device 'can0'" in err
    assert "--arm" not in err and "sent " not in out


def test_replay_onto_bus_keeps_the_logged_timing_scaled() -> None:
    """The schedule, with a fake clock (no wall time): frame i waits until (t_i - t_0)/speed."""
    from hil.logs.replay import replay_onto_bus

    frames = [("b", can.Message(timestamp=10.0 + 0.5 * i, arbitration_id=i)) for i in range(4)]
    now = [0.0]
    sent_at: list[float] = []

    class Bus:
        def send(self, msg: can.Message) -> None:
            sent_at.append(now[0])

    def sleep(dt: float) -> None:
        now[0] += dt

    n = replay_onto_bus(frames, Bus(), speed=2.0, clock=lambda: now[0], sleep=sleep)  # type: ignore[arg-type]
    assert n == 4 and sent_at == [0.0, 0.25, 0.5, 0.75]
    sent_at.clear()
    replay_onto_bus(frames, Bus(), speed=None, clock=lambda: now[0], sleep=sleep)  # type: ignore[arg-type]
    assert sent_at == [now[0]] * 4
