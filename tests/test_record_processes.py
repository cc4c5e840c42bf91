"""Recording in the participant processes (``hil run/emulate --record``), SIGINT/SIGTERM
closing the file, a SIGKILLed recorder's completed chunks (issue 6, second slice)."""

from __future__ import annotations

import dataclasses
import os
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import can
from mcap.reader import make_reader

from hil.cli import EXIT_SIGTERM
from hil.logs.replay import read_log
from hil.node.controller_node import NMT_STOP
from hil.protocol.codec import Protocol
from hil.runs.lockstep import BusConfig, LoopConfig, run_lockstep
from hil.runs.processes import ProcessStats, run_controller, serve_emulator

DURATION_S = 0.1
ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = Protocol.load()


def _topic_counts(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        for cid, n in summary.statistics.channel_message_counts.items():
            counts[summary.channels[cid].topic] = n
    return counts


def test_run_and_emulate_record_every_frame_they_receive_and_send(tmp_path: Path) -> None:
    channel = f"rec-{uuid.uuid4().hex}"
    cfg = LoopConfig(duration_s=DURATION_S, bus=BusConfig("virtual", channel))
    emu_cfg = dataclasses.replace(cfg, record_path=tmp_path / "emulate.mcap")
    ctl_cfg = dataclasses.replace(cfg, record_path=tmp_path / "run.mcap")
    results: list[ProcessStats] = []
    errors: list[BaseException] = []

    def emulate() -> None:
        try:
            results.append(serve_emulator(emu_cfg, timeout_s=20))
        except BaseException as exc:  # reported below
            errors.append(exc)

    with can.Bus(interface="virtual", channel=channel) as tap:
        t = threading.Thread(target=emulate)
        t.start()
        ctl = run_controller(ctl_cfg, timeout_s=20)
        t.join(60)
        assert not errors, errors
        seen: list[can.Message] = []
        while (msg := tap.recv(timeout=0)) is not None:
            seen.append(msg)
        on_bus = len(seen)
    (emu,) = results
    cycles = emu.cycles
    for stats, path in ((emu, emu_cfg.record_path), (ctl, ctl_cfg.record_path)):
        rec: dict[str, Any] = stats.extra["recording"]
        assert rec["frames_recorded"] == rec["frames_received"] + rec["frames_sent"] > 0
        assert rec["frames_sent"] == stats.extra["transmit"]["sent"]
        contents = read_log(path)  # type: ignore[arg-type]
        assert contents.error is None
        assert len(contents.frames) == rec["frames_recorded"]
        assert contents.run["dbc_sha256"]
        assert {bus for bus, _ in contents.frames} == {"virtual"}
    # the emulator records what it saw on the bus, nothing else: every frame but those sent
    # before it opened its bus (NMT start repeats, the units' heartbeats). It runs until the
    # master's NMT stop, so it has the last cycle's commands too.
    nmt_id = PROTOCOL.message("NMT").frame_id
    nmt_stop = (nmt_id, bytes([NMT_STOP, 0]))
    on_the_bus = Counter((m.arbitration_id, bytes(m.data)) for m in seen)
    assert on_the_bus[nmt_stop] == 1
    emu_log = read_log(emu_cfg.record_path)  # type: ignore[arg-type]
    recorded = Counter((m.arbitration_id, bytes(m.data)) for _, m in emu_log.frames)
    assert not recorded - on_the_bus
    assert recorded[nmt_stop] == 1
    missed = on_the_bus - recorded
    early = {fid for fid, _ in missed}
    assert early <= {nmt_id} | {0x720 + leg for leg in range(1, 7)}
    assert nmt_stop not in missed
    # the controller hears its own frames back too (receive_own_messages): what it received
    # and what it sent are each on the bus. It stops reading when its last cycle is done, so
    # what it leaves unread is all from the last SYNC on (how much of that it still read
    # depends on thread scheduling: the emulator runs in another thread): at least its NMT
    # stop and the drives' heartbeats answering it
    ctl_records = _frame_records(ctl_cfg.record_path)  # type: ignore[arg-type]
    got: dict[str, Counter[tuple[int, bytes]]] = {}
    for direction in ("rx", "tx"):
        got[direction] = Counter(
            (r["id"], bytes.fromhex(r["data"])) for r in ctl_records if r["dir"] == direction
        )
        assert got[direction] and not got[direction] - on_the_bus
    sync_id = PROTOCOL.message("SYNC_FD").frame_id
    last_sync = max(i for i, m in enumerate(seen) if m.arbitration_id == sync_id)
    tail = Counter((m.arbitration_id, bytes(m.data)) for m in seen[last_sync:])
    unread = on_the_bus - got["rx"]
    assert not unread - tail
    assert unread[nmt_stop] == 1 and got["tx"][nmt_stop] == 1
    stopped_beats = [(fid, d) for (fid, d) in unread if 0x701 <= fid <= 0x706 and d == b"\x04"]
    assert len(stopped_beats) == 6
    assert ctl.extra["recording"]["frames_received"] == on_bus - sum(unread.values())
    # both processes went through the lifecycle: SYNC cycles = handshake + trajectory + stop
    assert ctl.extra["phase"] == "inactive"
    assert [(t["from"], t["to"]) for t in ctl.extra["lifecycle"]] == [
        ("inactive", "active"),
        ("active", "stopping"),
        ("stopping", "inactive"),
    ]
    assert ctl.cycles == emu.cycles == ctl.extra["lifecycle"][-1]["cycle"] + 1
    emu_topics = _topic_counts(emu_cfg.record_path)  # type: ignore[arg-type]
    assert emu_topics["/emulator/truth"] == cycles
    assert emu_topics["/can/virtual/frames"] == emu.extra["recording"]["frames_recorded"]
    assert emu_topics["/can/virtual/FEEDBACK_FD_1"] == cycles  # decoded per message
    assert emu_topics["/can/virtual/UNIT_1"] == cycles  # the last cycle's too (until NMT stop)
    assert "/emulator/truth" not in _topic_counts(ctl_cfg.record_path)  # type: ignore[arg-type]
    # same run metadata keys as a lock-step recording
    lockstep_log = tmp_path / "lockstep.mcap"
    run_lockstep(LoopConfig(duration_s=DURATION_S, record_path=lockstep_log))
    keys = set(read_log(lockstep_log).run)
    assert keys <= set(read_log(emu_cfg.record_path).run)  # type: ignore[arg-type]
    assert keys <= set(read_log(ctl_cfg.record_path).run)  # type: ignore[arg-type]


def _frame_records(path: Path) -> list[dict[str, Any]]:
    import json

    with open(path, "rb") as f:
        return [
            json.loads(m.data)
            for _, ch, m in make_reader(f).iter_messages()
            if ch.topic.endswith("/frames")
        ]


def _hil(*args: str, **kwargs: Any) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "hil", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def test_sigterm_closes_the_recording_cleanly(tmp_path: Path) -> None:
    log = tmp_path / "emulate.mcap"
    proc = _hil(
        "emulate", "--record", str(log), "--interface", "virtual", "--timeout-s", "120",
        "--duration-s", "0.1",
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 120)  # never block the suite
        assert ready, "no ready line within 120 s"
        line = proc.stdout.readline()  # "recording to ...": the recorder is open
        assert line.startswith("recording to"), (line, proc.stderr.read() if proc.stderr else "")
        assert log.exists()
        time.sleep(0.2)  # waiting for a SYNC that never comes
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == EXIT_SIGTERM == 143, err
    assert "terminated (SIGTERM)" in err
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None  # the footer, summary and index were written
    contents = read_log(log)
    assert contents.error is None and contents.run["dbc_sha256"]


def test_sigkill_mid_run_leaves_completed_chunks_readable(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    log = out / "run.mcap"
    proc = _hil("demo", "--out", str(out), "--duration-s", "6", "--no-plots")
    try:
        give_up = time.monotonic() + 120
        while not (log.exists() and log.stat().st_size > 200_000):
            assert proc.poll() is None, "the demo ended before it was killed"
            assert time.monotonic() < give_up, "run.mcap did not grow past 200 kB"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    contents = read_log(log)
    assert len(contents.frames) > 0
    assert contents.error is not None  # no footer: it says where it stopped
    assert 0 < contents.error.offset <= contents.error.size == log.stat().st_size
    assert contents.error.frames == len(contents.frames)
    assert "is damaged at byte" in str(contents.error) and "truncated" in str(contents.error)
    assert contents.metadata["run"]["dbc_sha256"]
    # the frames read are whole cycles' worth in bus order: SYNC first
    assert contents.frames[0][1].arbitration_id == 0x000  # NMT start
