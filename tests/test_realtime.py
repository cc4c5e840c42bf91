"""The realtime building blocks (hil.runs.realtime, hil.runs.rt_stats, the log's writer process, the
emulator's integration in slack) and ``hil demo --realtime``.

Nothing here checks that this machine holds a rate: wall-clock tests check that the
statistics are consistent and that a trip is reported with its reason (README "Realtime")."""

from __future__ import annotations

import gc
import json
import math
import os
import random
import re
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

import hil.runs.lockstep as lockstep
from hil.errors import ConfigError
from hil.logs.record import FrameRecorder, McapRecorder
from hil.logs.record_process import ProcessFrameRecorder, RecordingProcess
from hil.logs.replay import read_log
from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
from hil.protocol.codec import Protocol
from hil.runs.lockstep import BusConfig, LoopConfig, run_lockstep
from hil.runs.realtime import (
    GcControl,
    MinuteWindows,
    RealtimeOptions,
    parse_cpu_list,
    prepare_process,
)
from hil.runs.rt_stats import Histogram, LatencyProbe, latency_histograms

ROOT = Path(__file__).resolve().parents[1]
MONITOR_CHECKS = set(MONITOR_SCHEMA)


# --- Histogram -------------------------------------------------------------------------------
def test_minute_windows_keep_the_first_and_the_last_minute_in_fixed_size() -> None:
    """100 Hz for 5 minutes, the value the minute it was added: the first minute holds the
    first 6000 values, the last minute the last 5-6 slices of 1000 (the current one partly
    filled); the change of p50 between them is what a soak run reports."""
    windows = MinuteWindows(period_s=0.01)
    assert windows.part_cycles == 1000 and windows.first_cycles == 6000
    for k in range(30_500):
        windows.add(10.0 + 10.0 * (k // 6000))  # 10 us in minute 0, 20 in minute 1, ...
    first, last = windows.first, windows.last()
    assert first.count == 6000 and first.max == first.min == 10.0
    assert last.count == 5000 + 500  # slices 25..29 and 500 of slice 30
    assert last.min == 50.0 and last.max == 60.0  # minutes 4 (cycles 24000..) and 5
    summary = windows.summary()
    assert summary["first_minute"]["p50"] == 10.0 and summary["last_minute"]["p50"] == 55.0
    assert summary["change"]["p50"] == pytest.approx(4.5)
    empty = MinuteWindows(0.001).summary()
    assert empty["first_minute"]["n"] == 0 and math.isnan(empty["change"]["p99"])


def test_histogram_quantiles_agree_with_sorting_to_one_bin() -> None:
    rng = random.Random(7)
    values = [rng.expovariate(1 / 300.0) for _ in range(20_000)]
    hist = Histogram(bin_us=5.0, max_us=50_000.0)
    for v in values:
        hist.add(v)
    ordered = sorted(values)
    for q in (0.5, 0.9, 0.99):
        exact = ordered[math.ceil(q * len(ordered)) - 1]
        assert exact <= hist.quantile(q) <= exact + 5.0
    s = hist.summary()
    assert s["n"] == len(values)
    assert s["max"] == max(values) and hist.min == min(values)
    assert s["mean"] == pytest.approx(sum(values) / len(values))


def test_histogram_overflow_reports_the_exact_maximum() -> None:
    hist = Histogram(bin_us=10.0, max_us=100.0)
    for v in (1.0, 2.0, 3.0, 5000.0):
        hist.add(v)
    assert hist.quantile(0.5) == 10.0
    assert hist.quantile(1.0) == 5000.0  # in the overflow bin: the exact max
    assert hist.bins()[1][-1] == 1


def test_histogram_round_trips_through_json_and_merges() -> None:
    a, b = Histogram(), Histogram()
    for v in range(0, 2000, 7):
        a.add(float(v))
    for v in range(3, 900, 11):
        b.add(float(v))
    back = Histogram.from_dict(json.loads(json.dumps(a.to_dict())))
    assert back.summary() == pytest.approx(a.summary())
    assert back.bins() == a.bins()
    a.merge(b)
    assert a.count == back.count + b.count and a.max == 1995.0
    with pytest.raises(ValueError, match="different bins"):
        a.merge(Histogram(bin_us=1.0))
    empty = Histogram().summary()
    assert empty["n"] == 0 and math.isnan(empty["p50"])


# --- LatencyProbe ----------------------------------------------------------------------------
def _msg(fid: int, t: float, *, rx: bool = True, counter: int = 0) -> can.Message:
    return can.Message(arbitration_id=fid, timestamp=t, is_rx=rx, data=bytes([0, counter]) * 4)


def test_latency_probe_measures_from_the_bus_time_stamps() -> None:
    proto = Protocol.load()
    probe = LatencyProbe(proto, fd=True, own_legs=(1, 2, 3, 4, 5))
    fb = [proto.message(f"FEEDBACK_FD_{leg}").frame_id for leg in range(1, 7)]
    cmd = [proto.message(f"UNIT_{leg}").frame_id for leg in range(1, 7)]
    sync = 1000.0
    probe.begin(17, sync)  # alive counter 1
    probe(_msg(fb[0], sync - 900e-6, counter=0), "rx")  # cycle 16's, late: not this cycle's
    for i in range(6):
        probe(_msg(fb[i], sync + 100e-6 + i * 10e-6, counter=1), "rx")
    for i in range(5):  # legs 1-5 hosted here (tx); leg 6 by another process (rx)
        probe(_msg(cmd[i], 0.0, rx=False, counter=1), "rx")  # our own echo: ignored
    probe._cmd_at[:5] = [sync + 300e-6 + i * 10e-6 for i in range(5)]  # as if sent then
    probe(_msg(cmd[5], sync + 450e-6, counter=1), "rx")
    probe.begin(18, sync + 1e-3)  # the next cycle closes this one
    probe.close()
    s = probe.summary()
    assert s["frames_of_other_cycles"] == 1
    assert s["cycles"] == 2 and s["cycles_without_command"] == 1  # the second had none
    assert s["sync_to_feedback_us"]["n"] == 6
    assert s["sync_to_feedback_us"]["max"] == pytest.approx(150.0)
    assert s["feedback_to_command_us"]["n"] == 6
    assert s["feedback_to_command_us"]["max"] == pytest.approx(450.0 - 150.0)
    assert s["sync_to_last_command_us"]["max"] == pytest.approx(450.0)
    hists = latency_histograms(json.loads(json.dumps(s)))
    assert [h.count for h in hists.values()] == [6, 6, 1]


def test_latency_probe_stamps_sent_frames_when_they_go_out() -> None:
    proto = Protocol.load()
    probe = LatencyProbe(proto, fd=False)
    import time

    before = time.time()
    probe.begin(3, before)
    probe(_msg(proto.message("COMMAND_1").frame_id, 0.0, rx=False, counter=3), "tx")
    probe.close()
    lat = probe.summary()["sync_to_last_command_us"]
    assert lat["n"] == 1 and 0.0 <= lat["max"] < 1e6


# --- the writer process of a realtime log ----------------------------------------------------
def _frames(proto: Protocol, n: int) -> list[tuple[can.Message, str]]:
    out = []
    for k in range(n):
        fb = proto.encode_feedback(
            1 + k % 6,
            position_m=3.2,
            velocity_m_s=0.001 * (k % 1000),
            status=0x37,
            counter=k % 16,
            fd=True,
        )
        fb.timestamp = 10.0 + k * 1e-4
        out.append((fb, "rx"))
        out.append((proto.encode_sync(k, fd=True), "tx"))
    return out


def _writer(path: Path) -> RecordingProcess:
    return RecordingProcess(
        path, metadata={"run": "x"}, dbc_text="", dbc_path=None, bus_name="virtual"
    )


def test_the_writer_process_writes_what_the_inline_recorder_writes(tmp_path: Path) -> None:
    proto = Protocol.load()
    recorder = McapRecorder(tmp_path / "inline.mcap", metadata={"run": "x"}, dbc_text="")
    inline = FrameRecorder(recorder, proto, "virtual")
    for msg, direction in _frames(proto, 300):
        inline.write(msg, direction, msg.timestamp if direction == "rx" else 1.0)
    recorder.close()
    writer = _writer(tmp_path / "child.mcap")
    tap = ProcessFrameRecorder(writer)
    for i, (msg, direction) in enumerate(_frames(proto, 300)):
        tap(msg, direction)
        if direction == "tx":  # a sender that reuses its message object must not matter
            msg.data[1] ^= 0xFF
        if i % 26 == 25:
            tap.drain(math.inf)  # a cycle's frames to the writer
    assert tap.backlog <= 26
    tap.flush()
    writer.close()
    stats = tap.stats()
    assert stats["frames_recorded"] == 600 == stats["frames_received"] + stats["frames_sent"]
    a = read_log(tmp_path / "inline.mcap").frames
    b = read_log(tmp_path / "child.mcap").frames
    assert len(b) == 600
    # the payload as it was when sent, not as the sender changed it afterwards
    assert bytes(b[1][1].data) == bytes(proto.encode_sync(0, fd=True).data)
    same = [(f.arbitration_id, bytes(f.data), f.timestamp, f.is_fd) for _, f in a[::2]]
    assert same == [(f.arbitration_id, bytes(f.data), f.timestamp, f.is_fd) for _, f in b[::2]]
    assert all(f.is_fd and f.bitrate_switch for _, f in b)


def test_a_log_that_cannot_be_written_is_a_usage_error_in_either_writer(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A file the OS refuses (``/proc`` takes no new file, even for root, whom ``os.access``
    lets through): one line and exit 2, from the in-process recorder and from the writer
    process alike (which used to die with a traceback and leave the parent an EOFError)."""
    from hil.cli import main

    bad = Path("/proc/stewart-hil-test.mcap")
    with pytest.raises(ConfigError, match="cannot write it"):
        McapRecorder(bad)
    with pytest.raises(ConfigError, match="cannot write it"):
        _writer(bad)
    for extra in ([], ["--realtime"]):
        assert main(["run", *extra, "--record", str(bad), "--timeout-s", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(bad) in err[0], err


def test_a_full_pipe_delays_frames_and_loses_none(tmp_path: Path) -> None:
    """Far more than the pipe holds, handed over without waiting: what the pipe cannot take
    stays in the parent's buffer; a backlog beyond the limit is written with a blocking write
    (counted); at the end every frame is in the log."""
    proto = Protocol.load()
    writer = _writer(tmp_path / "x.mcap")
    tap = ProcessFrameRecorder(writer, max_backlog=5000)
    frames = _frames(proto, 15_000)
    for i, (msg, direction) in enumerate(frames):
        tap(msg, direction)
        if i % 20 == 19:
            tap.drain(math.inf)
    tap.flush()
    writer.close()
    assert tap.stats()["frames_recorded"] == len(frames)
    assert len(read_log(tmp_path / "x.mcap").frames) == len(frames)


def test_a_killed_recording_process_leaves_a_readable_log(tmp_path: Path) -> None:
    """SIGKILL of the process that records: its writer sees the pipe end, writes what it had
    been handed and closes the file."""
    path = tmp_path / "killed.mcap"
    code = f"""
import os, signal
from pathlib import Path
from hil.protocol.codec import Protocol
from hil.logs.record_process import ProcessFrameRecorder, RecordingProcess
from tests.test_realtime import _frames
w = RecordingProcess(Path({str(path)!r}), metadata={{"run": "x"}}, dbc_text="", dbc_path=None,
                     bus_name="virtual")
tap = ProcessFrameRecorder(w)
for msg, d in _frames(Protocol.load(), 500):
    tap(msg, d)
tap.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=120, check=False)
    assert done.returncode == -9
    for _ in range(100):  # the writer finishes on its own, after its parent died
        log = read_log(path) if path.exists() else None
        if log is not None and log.error is None and len(log.frames) == 1000:
            break
        import time

        time.sleep(0.1)
    assert log is not None and log.error is None, log and log.error
    assert len(log.frames) == 1000


# --- the emulator's integration in the period's slack -----------------------------------------
def test_integrating_in_slack_changes_no_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    """A deferred integration (done at the next SYNC at the latest) uses the same forces as
    the immediate one: a lock-step run gives bit-identical frames either way."""
    cfg = LoopConfig(duration_s=0.3)
    reference = run_lockstep(cfg).digest()
    make = lockstep.make_emulator

    def deferring(*a: Any, **kw: Any) -> Any:
        node = make(*a, **kw)
        node.defer_advance = True
        return node

    monkeypatch.setattr(lockstep, "make_emulator", deferring)
    assert run_lockstep(cfg).digest() == reference


# --- options and process levers ----------------------------------------------------------------
def test_cpu_lists_parse_like_taskset() -> None:
    assert parse_cpu_list("1") == (1,)
    assert parse_cpu_list("0-1") == (0, 1)
    assert parse_cpu_list("1,0,1") == (0, 1)
    for bad in ("", "a", "1-", "-1", "1,,2"):
        with pytest.raises(ConfigError, match="--cpu"):
            parse_cpu_list(bad)


def test_options_name_the_field_the_value_and_the_limit() -> None:
    with pytest.raises(ConfigError, match=r"--rt-priority: value 0 outside 1 \.\. 99"):
        RealtimeOptions(rt_priority=0)
    with pytest.raises(ConfigError, match=r"--cpu: value \[999\] names CPUs"):
        RealtimeOptions(cpus=(999,))


def test_a_refused_lever_is_one_line_and_the_run_goes_on(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*a: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    said: list[str] = []
    applied = prepare_process(RealtimeOptions(rt_priority=10, cpus=(0,), mlock=False), said.append)
    assert applied["rt_priority"] is None and applied["cpus"] is None
    assert len(said) == 2 and all("\n" not in line for line in said)
    assert "SCHED_FIFO refused" in said[1] and "default scheduler" in said[1]
    assert "--cpu [0]" in said[0]


def test_the_cpu_latency_request_is_written_held_and_refused_in_one_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import struct

    import hil.runs.rt_process as rt_process

    monkeypatch.setattr(rt_process, "_qos_fds", [])
    monkeypatch.setattr(rt_process, "CPU_DMA_LATENCY", str(tmp_path / "missing" / "qos"))
    said: list[str] = []
    applied = prepare_process(RealtimeOptions(cpu_latency=True), said.append)
    assert applied["cpu_latency_us"] is None and rt_process._qos_fds == []
    assert len(said) == 1 and "\n" not in said[0] and "qos" in said[0]
    device = tmp_path / "qos"  # a file stands for the device: what is written, and kept open
    device.write_bytes(b"")
    monkeypatch.setattr(rt_process, "CPU_DMA_LATENCY", str(device))
    applied = prepare_process(RealtimeOptions(cpu_latency=True), said.append)
    try:
        assert applied["cpu_latency_us"] == 0 and len(said) == 1
        assert device.read_bytes() == struct.pack("i", 0)
        assert len(rt_process._qos_fds) == 1
        os.fstat(rt_process._qos_fds[0])  # still open: closing it would drop the request
    finally:
        for fd in rt_process._qos_fds:
            os.close(fd)


@pytest.mark.parametrize(("rate_hz", "duration_s"), [(5.0, 60.0), (5.0, 0.2), (1000.0, 0.001)])
def test_the_warm_up_rehearses_any_valid_run(rate_hz: float, duration_s: float) -> None:
    """The rehearsal is at least one control cycle and at most the run: at 5 Hz (the SocketCAN
    tier's rate) its 0.15 s would be under one period, a configuration refused at build."""
    from hil.runs.realtime import warm_up

    assert warm_up(LoopConfig(rate_hz=rate_hz, duration_s=duration_s, controller="pid")) > 0


def test_gc_control_freezes_then_gives_the_collector_back() -> None:
    assert gc.isenabled()
    control = GcControl(True)
    control.start()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        control.in_slack(10**6, until=math.inf)  # due, with slack: a young collection runs
        assert sum(control.collections) == 1
        control.in_slack(10**6 + 1, until=math.inf)  # not due again yet
        assert sum(control.collections) == 1
    finally:
        control.stop()
        gc.unfreeze()
    assert gc.isenabled()
    assert control.summary()["collect_us"]["n"] == 1


# --- hil demo --realtime -----------------------------------------------------------------------
def _hil(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        check=False,
    )


def test_demo_realtime_writes_the_demo_outputs_and_consistent_statistics(tmp_path: Path) -> None:
    """The paper's fafs for 1.2 s at 250 Hz (stable in lock-step at that rate): whatever the
    machine's load, it either ends normally (exit 0) or stops on a trip named on one stderr
    line (exit 1); both write results.json, stats.json, run.mcap and latency.png, and the
    statistics add up."""
    out = tmp_path / "rt"
    done = _hil("demo", "--realtime", "--out", str(out), "--rate-hz", "250", "--duration-s", "1.2")
    assert done.returncode in (0, 1), done.stderr
    stats = json.loads((out / "stats.json").read_text())
    rt = stats["realtime"]
    assert (out / "results.json").exists() and (out / "latency.png").stat().st_size > 1000
    assert rt["cycles_run"] == stats["sync_cycles"]  # an overrun skips periods, not SYNCs
    assert (rt["overruns"] == 0) == (rt["cycles_skipped"] == 0)
    assert 0 <= rt["deadline_misses"] <= rt["cycles_run"]
    assert rt["latency"]["cycles"] == rt["cycles_run"]
    lat = rt["latency"]["sync_to_last_command_us"]
    assert lat["n"] + rt["latency"]["cycles_without_command"] == rt["cycles_run"]
    assert lat["p50"] <= lat["p99"] <= lat["max"] + 5.0
    assert stats["emulator_realtime"]["compute_per_sync_us"]["n"] >= 1
    minutes = rt["compute_minutes_us"]  # a run shorter than a minute: both are all of it
    assert minutes["first_minute"]["n"] == minutes["last_minute"]["n"] == rt["compute_us"]["n"]
    blocks = rt["desired_trajectory"]
    assert blocks["steps"] == stats["trajectory_cycles"] and blocks["block_steps"] == 128
    assert 0 <= blocks["blocks_on_demand"] <= blocks["blocks_computed"]
    assert blocks["blocks_computed"] <= -(-stats["trajectory_cycles"] // 128)
    log = read_log(out / "run.mcap")
    assert len(log.frames) == stats["recording"]["frames_recorded"]
    assert stats["recording"]["frames_recorded"] >= 13 * rt["cycles_run"] * 0.5
    # the writer process's 3D channels carry the desired pose too, from the steps the loop
    # hands it (none before the first command)
    from mcap.reader import make_reader

    with open(out / "run.mcap", "rb") as f:
        tfs = [bytes(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/tf"])]
    desired = sum(b"platform_desired" in data for data in tfs)
    assert tfs and desired < len(tfs)
    if done.returncode == 0:
        assert desired > 0
        assert stats["phase"] == "inactive"
        table = json.loads((out / "results.json").read_text())["fafs"]
        assert {"X", "dq1", "eps6"} <= set(table) and all(v > 0 for v in table.values())
        assert done.stderr.strip() == "" or "refused" in done.stderr
    else:  # a loaded machine: the trip and its reason, on one line
        line = done.stderr.strip().splitlines()[-1]
        trip = re.match(
            r"hil demo: (stopped on a trip at SYNC cycle \d+ \(t = [\d.]+ s\)|"
            r"never became active: stopped at SYNC cycle \d+): (\w+): ",
            line,
        )
        assert trip is not None and trip.group(2) in MONITOR_CHECKS, line
        assert stats["phase"] == "fault"
        assert json.loads((out / "results.json").read_text())["fafs"]["trip"]["reason"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--rt-priority", "0"], "--rt-priority: value 0 outside 1 .. 99"),
        (["--cpu", "999"], "--cpu: value [999] names CPUs this process may not use"),
        (["--cpu", "x"], "--cpu: value 'x' is not a CPU list"),
        (["--sync", "bogus"], "--sync: value 'bogus' is not one of auto, python, kernel"),
        (["--sync", "kernel"], "--sync kernel: interface 'virtual' has no broadcast manager"),
    ],
)
def test_bad_realtime_options_exit_2_with_one_line(
    tmp_path: Path, args: list[str], message: str
) -> None:
    done = _hil("demo", "--realtime", "--out", str(tmp_path / "o"), *args, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr
    assert not (tmp_path / "o" / "run.mcap").exists()


def test_realtime_levers_need_realtime(tmp_path: Path) -> None:
    done = _hil("demo", "--out", str(tmp_path / "o"), "--rt-priority", "5", timeout=60)
    assert done.returncode == 2 and "need --realtime" in done.stderr


def _emulator_thread(cfg: LoopConfig) -> tuple[Any, list[BaseException]]:
    """`serve_emulator(cfg, realtime=True)` in a started thread; its exception, if any."""
    import threading

    from hil.runs.processes import serve_emulator

    errors: list[BaseException] = []

    def emulate() -> None:
        try:
            serve_emulator(cfg, timeout_s=20, realtime=True)
        except BaseException as exc:  # reported by the test
            errors.append(exc)

    t = threading.Thread(target=emulate)
    t.start()
    return t, errors


def test_the_realtime_master_writes_its_log_in_slack(tmp_path: Path) -> None:
    """`hil run --realtime --record` + `hil emulate --realtime` (threads, one virtual channel):
    every frame the master saw is in its log, whatever the load did to the cycles."""

    from hil.runs.processes import run_controller

    channel = f"rt-rec-{uuid.uuid4().hex}"
    cfg = LoopConfig(
        duration_s=0.3,
        rate_hz=250,
        bus=BusConfig("virtual", channel),
        record_path=tmp_path / "master.mcap",
    )
    emu_cfg = LoopConfig(**{**vars(cfg), "record_path": tmp_path / "emu.mcap"})
    t, errors = _emulator_thread(emu_cfg)
    stats = run_controller(cfg, realtime=True, timeout_s=20)
    t.join(60)
    assert not errors
    rec = stats.extra["recording"]
    assert rec["frames_received"] + rec["frames_sent"] == rec["frames_recorded"]
    assert len(read_log(tmp_path / "master.mcap").frames) == rec["frames_recorded"]
    assert rec["peak_backlog"] >= 1 and rec["writer"] == "child process"
    assert len(read_log(tmp_path / "emu.mcap").frames) > 0
    assert np.isfinite(stats.extra["realtime"]["sync_lateness_us"]["p50"])


def test_own_unit_frames_skipped_by_this_node_are_not_counter_jumps() -> None:
    """A node that sends no unit frame in a cycle (a deadline, a law that gave no force) sees
    the gap in its own frames coming back; that is not a frame lost on the bus. Its own frame
    replayed is still refused, and the same gap in a frame of another process's leg counts."""
    from hil.controllers.base import make_leg_units
    from hil.node.controller_node import ControllerNode

    setup = lockstep.prepare(LoopConfig(duration_s=0.01))
    units = make_leg_units("fafs", {}, period_s=setup.period_s)
    proto = setup.protocol
    channel = f"echo-{uuid.uuid4().hex}"
    with (
        can.Bus(interface="virtual", channel=channel, receive_own_messages=True) as bus,
        can.Bus(interface="virtual", channel=channel) as other,
    ):
        node = ControllerNode(
            {leg: units[leg - 1] for leg in (1, 2, 3)},
            setup.desired,
            bus,
            proto,
            fd=True,
            period_s=setup.period_s,
            force_limit_n=5e4,
        )

        def unit(leg: int, counter: int) -> can.Message:
            return proto.encode_unit_frame(
                leg, force_n=0.0, controlword=6, mode=10, c_dq=0.0, c_dq_rate=0.0, counter=counter
            )

        for counter in (0, 2, 5, 9):  # cycles 1, 3, 4, 6, 7, 8 not sent by this node
            node._send(unit(2, counter))
            node.handle(bus.recv(timeout=1))  # our own frame back
        assert node.decoder.jumps_accepted == 0
        assert node.decoder.rejections.total() == 0
        other.send(unit(2, 9))  # a copy of our last frame, replayed by another node
        node.handle(bus.recv(timeout=1))
        assert node.decoder.rejections.total() == 1  # stale
        for counter in (0, 2):  # leg 4 (a neighbour of leg 3) is hosted elsewhere
            other.send(unit(4, counter))
            node.handle(bus.recv(timeout=1))
        assert node.decoder.jumps_accepted == 1 and node.decoder.lost_frames == 1


def test_the_pair_bus_carries_frames_both_ways_and_goes_quiet_when_alone() -> None:
    from hil.bus.pair_bus import register, socket_pair

    a, b = socket_pair()
    register("pair-a", a)
    register("pair-b", b)
    one = BusConfig("socketpair", "pair-a").open(fd=True, receive_own_messages=True)
    two = BusConfig("socketpair", "pair-b").open(fd=True)
    proto = Protocol.load()
    sent = proto.encode_sync(7, fd=True)
    one.send(sent)
    own = one.recv(timeout=1)
    got = two.recv(timeout=1)
    assert own is not None and not own.is_rx and bytes(own.data) == bytes(sent.data)
    assert got is not None and got.is_rx and got.is_fd and got.bitrate_switch
    assert bytes(got.data) == bytes(sent.data) and got.timestamp == own.timestamp
    assert two.recv(timeout=0) is None
    two.shutdown()
    one.send(sent)  # nobody left on the bus: heard by none, counted, no error
    assert one.recv(timeout=0.01) is not None  # our own copy still comes back
    assert one.recv(timeout=0.01) is None
    assert one.unheard == 1  # type: ignore[attr-defined]
    one.shutdown()
    with pytest.raises(can.CanInterfaceNotImplementedError, match="no socket registered"):
        BusConfig("socketpair", "pair-a").open(fd=True)


def test_the_emulator_in_a_child_process_runs_the_same_demo(tmp_path: Path) -> None:
    """`hil demo --realtime --emulator process`: the drives in a child process on a socket
    pair; the same outputs, and the log holds the child's truth."""
    out = tmp_path / "rt"
    done = _hil(
        "demo", "--realtime", "--emulator", "process", "--out", str(out), "--rate-hz", "250",
        "--duration-s", "1.2", "--no-plots",
    )  # fmt: skip
    assert done.returncode in (0, 1), done.stderr
    stats = json.loads((out / "stats.json").read_text())
    assert "child process" in stats["mode"]
    assert stats["emulator_realtime"]["compute_per_sync_us"]["n"] >= 1
    assert stats["realtime"]["cycles_run"] == stats["sync_cycles"]
    log = read_log(out / "run.mcap")
    assert log.error is None and len(log.frames) == stats["recording"]["frames_recorded"]
    if done.returncode == 0:
        assert stats["phase"] == "inactive"
        assert json.loads((out / "results.json").read_text())["fafs"]["dq1"] > 0


def test_the_kernel_sync_master_starts_each_cycle_on_the_sync_it_hears(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The kernel-SYNC master's logic on python-can's virtual bus: a stand-in for the kernel's
    broadcast manager sends the 240-frame SYNC sequence from a thread of its own; the master
    begins a cycle on each SYNC it receives (the CiA 301 counter unwrapped across wraps), and
    its statistics add up whatever the load did. (The real BCM: the SocketCAN tier.)"""
    import threading
    import time

    import hil.bus.kernel_sync as kernel_sync
    import hil.runs.processes as processes
    from hil.protocol.sync import sync_sequence
    from hil.runs.processes import run_controller

    class FakeKernel:
        def __init__(self, bus: Any, protocol: Protocol, fd: bool, period_s: float) -> None:
            self.where = "a stand-in broadcast manager"
            self._stop = threading.Event()
            frames = sync_sequence(protocol, fd)
            self._bus = can.Bus(interface="virtual", channel=channel, fd=fd)  # the run's
            self.sent = 0

            def run() -> None:
                t0 = time.monotonic()
                while not self._stop.is_set():
                    self._bus.send(frames[self.sent % len(frames)])
                    self.sent += 1
                    time.sleep(max(0.0, t0 + self.sent * period_s - time.monotonic()))

            self._thread = threading.Thread(target=run, daemon=True)
            self._thread.start()

        def stop(self) -> None:
            self._stop.set()
            self._thread.join(5)
            self._bus.shutdown()

    kernels: list[FakeKernel] = []

    def start(bus: Any, protocol: Protocol, fd: bool, period_s: float) -> FakeKernel:
        kernels.append(FakeKernel(bus, protocol, fd, period_s))
        return kernels[-1]

    monkeypatch.setattr(kernel_sync, "start_kernel_sync", start)
    monkeypatch.setattr(processes, "uses_kernel_sync", lambda opts, interface: True)
    channel = f"rt-kernel-{uuid.uuid4().hex}"
    cfg = LoopConfig(duration_s=1.2, rate_hz=250, bus=BusConfig("virtual", channel))
    t, errors = _emulator_thread(cfg)
    stats = run_controller(cfg, realtime=True, timeout_s=20)
    t.join(60)
    assert not errors, errors
    rt = stats.extra["realtime"]
    assert rt["sync_source"].startswith("kernel")
    assert kernels and kernels[0]._stop.is_set()  # stopped at the end of the run
    life = stats.extra["lifecycle"]
    if life[-1]["to"] == "inactive":  # a normal end: across at least one wrap of the counter
        assert stats.cycles > 240
    # (a loaded machine may trip the run before the wrap: the trip's reason is checked below;
    # the unwrapping itself is checked on the simulated clock, tests/test_sync_lockstep.py)
    assert rt["cycles_run"] + rt["cycles_skipped"] == stats.cycles
    assert rt["sync_frames_rejected"] == 0
    assert rt["interval_jitter_us"]["n"] == rt["cycles_run"] - 1
    assert (rt["overruns"] == 0) == (rt["sync_lateness_us"]["max"] < 4000.0)
    assert life[-1]["to"] in ("inactive", "fault")
    if life[-1]["to"] == "inactive":
        assert life[-2]["reason"] == "end of run"
    else:  # a trip, while active or during the end-of-run stop (a loaded machine)
        stop = next(x for x in life if x["to"] == "stopping")
        trip = stop["reason"]
        if trip == "end of run":
            trip = life[-1]["reason"].split("; then ", 1)[1]
        assert trip.split(":")[0] in MONITOR_CHECKS, life
