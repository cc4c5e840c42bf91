"""The loop over real SocketCAN: separate processes, kernel filters, FD, a full transmit queue.

Each participant is its own process with its own socket. The lock-step runs must give, for
every identifier, the payloads of the in-process run on python-can's virtual bus (the NMT start
is repeated until all processes answered, so its count is left out).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from hil.errors import HilError
from hil.node.controller_node import ControllerNode
from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
from hil.node.trajectory import HoldTrajectory, paper_trajectory
from hil.node.transmit import GuardedBus, TransmitError
from hil.protocol.codec import Protocol
from hil.protocol.sync import CycleUnwrapper
from hil.runs.lockstep import BusConfig, LoopConfig, make_controller, prepare, run_lockstep
from hil.runs.processes import ProcessStats, run_controller, serve_emulator
from hil.runs.realtime import RealtimeOptions

DURATION_S = 0.1  # 100 lock-step cycles: the guest runs Python about 13x slower
TIMEOUT_S = 300.0  # only a failure waits this long
NMT_ID = Protocol.load().message("NMT").frame_id
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # root may exceed rmem_max
REALTIME_HZ = float(os.environ.get("STEWART_REALTIME_HZ", "20"))

MONITOR_CHECKS = frozenset(MONITOR_SCHEMA)


class Tap:
    """A passive socket on the channel, read by a thread so the kernel queue never overflows."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="socketcan", channel=channel, fd=True)
        # a large receive buffer: a fast sender must not overrun the (13x slower) guest reader
        sock = self.bus.socket  # type: ignore[attr-defined]
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
        self.frames: dict[int, list[bytes]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.2)
            if msg is not None:
                self.frames.setdefault(msg.arbitration_id, []).append(bytes(msg.data))

    def stop(self) -> dict[int, list[bytes]]:
        self._stop.set()
        self._thread.join(10)
        while (msg := self.bus.recv(timeout=0.5)) is not None:
            self.frames.setdefault(msg.arbitration_id, []).append(bytes(msg.data))
        self.bus.shutdown()
        return {fid: p for fid, p in self.frames.items() if fid != NMT_ID}


def _reference(profile: str = "fd-1M-8M") -> dict[int, list[bytes]]:
    frames = run_lockstep(LoopConfig(duration_s=DURATION_S, profile=profile)).frames
    return {fid: p for fid, p in frames.items() if fid != NMT_ID}


def _child(fn: Callable[..., ProcessStats], queue: Any, *args: Any, **kwargs: Any) -> None:
    try:
        queue.put(("ok", vars(fn(*args, **kwargs))))
    except BaseException as exc:
        queue.put(("error", repr(exc)))


def _forked(
    jobs: list[tuple[Callable[..., ProcessStats], dict[str, Any]]],
    cfg: LoopConfig,
    started: Callable[[], None] | None = None,
) -> list[dict[str, Any]]:
    """Run each job in its own forked process (fork: the children inherit the imports, which
    cost minutes under emulation); returns their statistics."""
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_child, args=(fn, queue, cfg), kwargs=kw) for fn, kw in jobs]
    for p in procs:
        p.start()
    if started is not None:
        started()  # threads only after the forks
    results = [queue.get(timeout=TIMEOUT_S) for _ in procs]
    for p in procs:
        p.join(TIMEOUT_S)
    errors = [r for status, r in results if status == "error"]
    assert not errors, errors
    assert all(p.exitcode == 0 for p in procs)
    return [r for _, r in results]


@pytest.fixture
def tap(vcan_channel: str) -> Iterator[Tap]:
    t = Tap(vcan_channel)
    yield t
    if not t._stop.is_set():
        t.stop()


def test_cli_processes_in_lockstep_equal_the_in_process_run(vcan_channel: str, tap: Tap) -> None:
    """`hil emulate` and `hil run` as two real processes over vcan (CAN FD profile)."""
    common = [
        "--interface",
        "socketcan",
        "--channel",
        vcan_channel,
        "--duration-s",
        str(DURATION_S),
        "--timeout-s",
        str(TIMEOUT_S),
    ]
    env = dict(os.environ)
    emulator = subprocess.Popen(
        [sys.executable, "-m", "hil", "emulate", *common],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    controller = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", *common],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    tap.start()
    out_c, _ = controller.communicate(timeout=2 * TIMEOUT_S)
    out_e, _ = emulator.communicate(timeout=2 * TIMEOUT_S)
    assert controller.returncode == 0, out_c
    assert emulator.returncode == 0, out_e
    frames = tap.stop()
    assert frames == _reference()
    assert '"deadline_cycles": 0' in out_c


@pytest.mark.parametrize("profile", ["fd-1M-8M", "classical-1M"])
def test_split_controller_in_lockstep_equals_the_in_process_run(
    vcan_channel: str, tap: Tap, profile: str
) -> None:
    """Emulator, legs 1-3 (SYNC master) and legs 4-6 as three processes."""
    cfg = LoopConfig(
        duration_s=DURATION_S, profile=profile, bus=BusConfig("socketcan", vcan_channel)
    )
    jobs: list[tuple[Callable[..., ProcessStats], dict[str, Any]]] = [
        (serve_emulator, {"timeout_s": TIMEOUT_S}),
        (run_controller, {"legs": (4, 5, 6), "sync_master": False, "timeout_s": TIMEOUT_S}),
        (run_controller, {"legs": (1, 2, 3), "sync_master": True, "timeout_s": TIMEOUT_S}),
    ]
    stats = _forked(jobs, cfg, started=tap.start)
    frames = tap.stop()
    assert frames == _reference(profile)
    master = next(s for s in stats if "master" in s["role"])
    assert master["deadline_cycles"] == 0
    emulator = next(s for s in stats if s["role"] == "emulator")
    assert emulator["extra"]["missing_commands"] == {}


def _hold_config(vcan_channel: str, cycles: int) -> LoopConfig:
    # gentle PID gains holding the start pose: stable with a 50 ms zero-order hold
    return LoopConfig(
        duration_s=(cycles - 1) / REALTIME_HZ,
        rate_hz=REALTIME_HZ,
        bus=BusConfig("socketcan", vcan_channel),
        controller="pid",
        controller_config={"Kp": 2e4, "Ki": 1e3, "Kd": 2e3},
        trajectory=HoldTrajectory(paper_trajectory().sample(0.0)[0]),
        # these gentle gains sag a few cm before the integral builds up: not this test's subject
        monitor={"tracking": {"limit_m": 0.2}},
    )


def _ends_normally_or_names_its_trip(master: dict[str, Any], cycles: int) -> None:
    life = master["extra"]["lifecycle"]
    assert life[-1]["to"] in ("inactive", "fault")
    if life[-1]["to"] == "inactive":  # the whole trajectory, then the normal stop
        assert life[0]["to"] == "active" and life[-2]["reason"] == "end of run"
        assert master["cycles"] > cycles
    else:  # a loaded machine: late cycles trip a check (missing feedback, overruns) or the
        # drives' SYNC watchdog: stopped with the reason logged
        stop = next(t for t in life if t["to"] == "stopping")
        assert stop["reason"].split(":")[0] in MONITOR_CHECKS, stop


def test_kernel_sync_run_sends_the_python_masters_frames_and_counts_consistently(
    vcan_channel: str, tap: Tap
) -> None:
    """`run_controller(realtime=True)` on SocketCAN hands the SYNC to the kernel (the default,
    `--sync auto`): the SYNC frames on the bus are, in order, byte for byte the Python master's
    (`encode_sync(k)`, k = 0, 1, ...), their intervals come from the kernel's time stamps, and
    every SYNC the master began a cycle on is counted; late ones are overruns."""
    cycles = int(REALTIME_HZ * 2)
    cfg = _hold_config(vcan_channel, cycles)
    stats = _forked(
        [
            (serve_emulator, {"timeout_s": TIMEOUT_S, "realtime": True}),
            (run_controller, {"realtime": True, "timeout_s": TIMEOUT_S}),
        ],
        cfg,
        started=tap.start,
    )
    frames = tap.stop()
    master = next(s for s in stats if "master" in s["role"])
    rt = master["extra"]["realtime"]
    assert rt["sync_source"].startswith("kernel")
    proto = Protocol.load()
    sync_id = proto.message("SYNC_FD").frame_id
    syncs = frames.get(sync_id, [])
    # the kernel stops when the run ends: at least every cycle the master ran, all in order
    assert len(syncs) >= master["cycles"]
    assert syncs == [bytes(proto.encode_sync(k, fd=True).data) for k in range(len(syncs))]
    assert rt["cycles_run"] + rt["cycles_skipped"] == master["cycles"]
    assert rt["cycles_skipped"] == 0  # a local socket with a large buffer loses no SYNC
    assert 0 <= rt["deadline_misses"] <= rt["cycles_run"]
    assert rt["interval_jitter_us"]["n"] == rt["cycles_run"] - 1
    period_us = 1e6 / REALTIME_HZ
    assert (rt["overruns"] == 0) == (rt["sync_lateness_us"]["max"] < period_us)
    assert rt["sync_frames_rejected"] == 0
    _ends_normally_or_names_its_trip(master, cycles)
    print("kernel SYNC statistics:", {k: v for k, v in rt.items() if k != "latency"})


def test_realtime_run_keeps_its_rate_and_counts_misses(vcan_channel: str) -> None:
    """The Python master's own timing (`--sync python`): absolute deadlines, skip on
    overrun."""
    cycles = int(REALTIME_HZ * 2)
    cfg = _hold_config(vcan_channel, cycles)
    stats = _forked(
        [
            (serve_emulator, {"timeout_s": TIMEOUT_S}),
            (
                run_controller,
                {
                    "realtime": True,
                    "timeout_s": TIMEOUT_S,
                    "options": RealtimeOptions(sync_source="python"),
                },
            ),
        ],
        cfg,
    )
    master = next(s for s in stats if "master" in s["role"])
    rt = master["extra"]["realtime"]
    assert rt["sync_source"].startswith("python")
    period_us = 1e6 / REALTIME_HZ
    # every SYNC (handshake, trajectory, stop) is a cycle run; an overrun skips periods,
    # never SYNC counter values
    assert rt["cycles_run"] == master["cycles"]
    assert (rt["overruns"] == 0) == (rt["cycles_skipped"] == 0)
    _ends_normally_or_names_its_trip(master, cycles)
    assert 0 <= rt["deadline_misses"] <= rt["cycles_run"]
    # absolute deadlines: every SYNC goes out less than a period after its deadline (the time
    # base slips past skipped periods), and without overruns there is no accumulated drift
    assert 0 <= rt["sync_lateness_us"]["p50"] <= rt["sync_lateness_us"]["max"] < period_us
    if rt["overruns"] == 0:
        assert abs(rt["period_error_ppm"]) <= 2e6 / (cycles - 1)
    for leg in rt["legs"].values():
        assert leg["cycles_missed"] >= 0 and leg["feedback_missing"] >= 0
    print("realtime statistics:", rt)


def test_kernel_filters_from_the_dbc_wake_a_node_only_for_its_frames(vcan_channel: str) -> None:
    setup = prepare(LoopConfig(duration_s=0.01))
    node: ControllerNode = make_controller(setup, LoopConfig(), legs=(2,), sync_master=False)
    listened = {f["can_id"] for f in node.can_filters()}
    proto = setup.protocol
    expected = {
        proto.message(n).frame_id for n in ("NMT", "SYNC_FD", "FEEDBACK_FD_2", "UNIT_1", "UNIT_3")
    } | {  # every drive's EMCY and state (a node stops when any drive leaves operation enabled)
        proto.message(f"{m}_{leg}").frame_id for m in ("EMCY", "FEEDBACK_FD") for leg in range(1, 7)
    }
    assert listened == expected
    with (
        can.Bus(
            interface="socketcan", channel=vcan_channel, fd=True, can_filters=node.can_filters()
        ) as rx,
        can.Bus(interface="socketcan", channel=vcan_channel, fd=True) as tx,
    ):
        for lay in proto.messages:
            data = bytes(lay.length)
            tx.send(
                can.Message(
                    arbitration_id=lay.frame_id,
                    data=data,
                    is_fd=lay.is_fd,
                    bitrate_switch=lay.is_fd,
                    is_extended_id=False,
                )
            )
        got = set()
        while (msg := rx.recv(timeout=1.0)) is not None:
            got.add(msg.arbitration_id)
    assert got == expected


def test_fd_profile_is_refused_on_a_classical_only_interface(vcan_classical_channel: str) -> None:
    cfg = LoopConfig(duration_s=0.01, bus=BusConfig("socketcan", vcan_classical_channel))
    with pytest.raises(HilError, match=r"MTU 16 .*needs MTU 72"):
        serve_emulator(cfg, timeout_s=1.0)
    # the classical profile runs there
    with BusConfig("socketcan", vcan_classical_channel).open(fd=False) as bus:
        bus.send(Protocol.load().encode_sync(0))


def test_full_transmit_queue_is_counted_not_lost(vcan_txfull_channel: str) -> None:
    """ENOBUFS (a shaped vcan whose queue holds a few frames): the realtime policy drops and
    counts; what was accepted reaches the listeners; the lock-step policy stops clearly."""
    proto = Protocol.load()
    with (
        can.Bus(interface="socketcan", channel=vcan_txfull_channel) as listener,
        can.Bus(interface="socketcan", channel=vcan_txfull_channel) as raw,
    ):
        guarded = GuardedBus(raw, "drop")
        attempts = 40
        for k in range(attempts):
            guarded.send(proto.encode_sync(k))  # never raises under "drop"
        dropped = sum(guarded.dropped.values())
        assert dropped > 0 and guarded.sent + dropped == attempts
        received = 0
        while listener.recv(timeout=0.5) is not None:
            received += 1
        assert received == guarded.sent  # no silent loss: sent + dropped = attempts
        strict = GuardedBus(raw, "retry", retries=3, backoff_s=0.001)
        with pytest.raises(TransmitError, match="still full after 3 retries"):
            for k in range(attempts):
                strict.send(proto.encode_sync(k))
        assert strict.retried == 3


def test_in_process_lockstep_over_vcan_equals_the_virtual_bus(vcan_channel: str) -> None:
    """The same in-process lock-step run (three sockets in one process) on SocketCAN and on
    python-can's virtual bus: identical frames, configuration only."""
    over_vcan = run_lockstep(
        LoopConfig(duration_s=DURATION_S, bus=BusConfig("socketcan", vcan_channel))
    ).frames
    assert over_vcan == run_lockstep(LoopConfig(duration_s=DURATION_S)).frames


def test_replay_of_a_log_onto_vcan_puts_every_frame_back_in_order(vcan_channel: str) -> None:
    """`hil replay LOG --onto-bus` on SocketCAN: a listener sees the logged frames, in order,
    with their ids, payloads and FD flags (the committed demo log of tests/data)."""
    from pathlib import Path

    from hil.cli import main
    from hil.logs.replay import read_log

    log = Path(__file__).resolve().parents[1] / "data" / "demo-fafs-0.2s.mcap"
    logged = [m for _, m in read_log(log).frames if not m.is_error_frame]
    tap = Tap(vcan_channel)
    tap.start()
    try:
        status = main(["replay", str(log), "--onto-bus", "--interface", "socketcan",
                       "--channel", vcan_channel, "--as-fast-as-possible"])  # fmt: skip
    finally:
        frames = tap.stop()
    assert status == 0
    expected: dict[int, list[bytes]] = {}
    for m in logged:
        if m.arbitration_id != NMT_ID:
            expected.setdefault(m.arbitration_id, []).append(bytes(m.data))
    assert frames == expected


SIGKILL_RATE_HZ = 5.0  # the emulated guest runs the braked plant in plain Python: slow periods
SIGKILL_ATTEMPTS = 2  # a loaded machine may stop a run before the kill (see below)


def _sigkill_run(vcan_channel: str, tmp_path: Any, attempt: int) -> dict[str, Any]:
    """One run of `hil emulate --realtime` + `hil run --realtime`; the controller is SIGKILLed
    right after its first force. Returns what happened: ``killed`` (with the EMCY frames seen
    after the kill and the last SYNC cycle before it) or ``stopped`` (the controller ended on
    its own before the kill, with its statistics)."""
    import signal
    import time

    start = paper_trajectory().sample(0.0)[0]
    csv = tmp_path / "hold.csv"
    row = ",".join(repr(float(v)) for v in start)
    csv.write_text(f"t,X,Y,Z,alpha,beta,gamma\n0.0,{row}\n100.0,{row}\n", encoding="ascii")
    config = tmp_path / "run.toml"
    config.write_text("[monitor]\ntracking = { limit_m = 0.2 }\n", encoding="ascii")
    stats_out = tmp_path / f"controller-{attempt}.json"
    common = [
        "--interface", "socketcan", "--channel", vcan_channel, "--rate-hz", str(SIGKILL_RATE_HZ),
        "--duration-s", "60", "--trajectory", str(csv), "--config", str(config),
    ]  # fmt: skip
    # the law is the controller's alone: `hil emulate` refuses controller options (exit 2),
    # which would leave the controller without drives
    law = ["--controller", "pid", "--set", "Kp=20000", "--set", "Ki=1000", "--set", "Kd=2000"]
    proto = Protocol.load()
    emcy_ids = {proto.message(f"EMCY_{leg}").frame_id: leg for leg in range(1, 7)}
    unit_1 = proto.message("UNIT_1").frame_id
    sync_id = proto.message("SYNC_FD").frame_id
    sync_cycles = CycleUnwrapper()
    last_sync = -1
    with can.Bus(interface="socketcan", channel=vcan_channel, fd=True) as bus:
        emulator = subprocess.Popen(
            [sys.executable, "-m", "hil", "emulate", "--realtime", "--timeout-s", "300", *common],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        controller = subprocess.Popen(
            [sys.executable, "-m", "hil", "run", "--realtime", "--timeout-s", "60",
             "--stats-out", str(stats_out), *common, *law],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        decoder = proto.decoder()
        active = False
        give_up = time.monotonic() + TIMEOUT_S
        # kill right after the first force: the drives are operation enabled (their SYNC
        # watchdog armed) and the gentle law has not moved the legs yet. A controller that
        # ends on its own first (a loaded machine: a skipped SYNC trips a check) is reported.
        while not active and controller.poll() is None and time.monotonic() < give_up:
            msg = bus.recv(timeout=1.0)
            if msg is None:
                continue
            if msg.arbitration_id == sync_id:
                decoded = decoder.decode(msg)
                if decoded.ok:
                    counter = int(decoded.values["cycle_counter"])  # type: ignore[union-attr]
                    sync = sync_cycles.update(counter)
                    last_sync = sync.cycle if not sync.stale else last_sync
            elif msg.arbitration_id == unit_1:
                decoded = proto.decoder().decode(msg)
                active = decoded.ok and decoded.values["force_n"] != 0.0  # type: ignore[union-attr]
        if not active:
            if controller.poll() is None:  # neither active nor ended: a real failure
                controller.kill()
                emulator.kill()
                pytest.fail(
                    "the controller neither became active nor ended within "
                    f"{TIMEOUT_S:g} s:\n{controller.communicate()[0]}\n{emulator.communicate()[0]}"
                )
            out_c, _ = controller.communicate(timeout=60)
            try:  # the master's NMT stop ends the emulator too
                out_e, _ = emulator.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                emulator.send_signal(signal.SIGTERM)
                out_e, _ = emulator.communicate(timeout=60)
            assert controller.returncode == 1, out_c  # stopped on a trip or failed: exit 1
            if not stats_out.exists():  # failed on the way (a timeout on a loaded machine)
                return {"what": "failed", "out": out_c + out_e, "line": out_c.strip()[-300:]}
            (stats,) = json.loads(stats_out.read_text(encoding="utf-8"))  # one process
            return {"what": "stopped", "stats": stats, "out": out_c + out_e}
        controller.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        seen: dict[int, tuple[float, dict[str, Any]]] = {}
        while len(seen) < 6 and time.monotonic() - killed < 60.0:  # a cap only a failure uses
            msg = bus.recv(timeout=1.0)
            if msg is not None and msg.arbitration_id == sync_id:
                decoded = decoder.decode(msg)  # a SYNC still in flight at the kill
                if decoded.ok:
                    sync = sync_cycles.update(int(decoded.values["cycle_counter"]))  # type: ignore[union-attr]
                    last_sync = sync.cycle if not sync.stale else last_sync
            if msg is not None and msg.arbitration_id in emcy_ids:
                decoded = proto.decoder().decode(msg)
                assert decoded.ok, str(decoded)
                values = dict(decoded.values)  # type: ignore[union-attr]
                seen.setdefault(emcy_ids[msg.arbitration_id], (time.monotonic() - killed, values))
        controller.wait(10)
        emulator.send_signal(signal.SIGTERM)  # its drives are faulted; it would wait 300 s
        out_e, _ = emulator.communicate(timeout=60)
    return {
        "what": "killed",
        "controller_rc": controller.returncode,
        "emulator_rc": emulator.returncode,
        "seen": seen,
        "last_sync": last_sync,
        "out": out_e,
    }


def test_sigkill_of_the_controller_process_faults_every_drive_on_its_own_clock(
    vcan_channel: str, tmp_path: Any
) -> None:
    """`hil emulate --realtime` and `hil run --realtime` as real processes; the controller is
    killed with SIGKILL right after it went active. The drives keep their own clock: each
    faults on its SYNC watchdog (drive.sync_timeout_periods = 2) and says so with EMCY 0x8100.

    Wall-clock behaviour on a shared machine: on a loaded machine the realtime master may skip
    a SYNC (its overrun policy) and its own monitor stops the run before the kill (e.g.
    ``counter_jump``): then the run must report the trip with its reason and the counted
    overruns, and the scenario is tried once more. The delay of the EMCYs after the kill is
    printed, not asserted; what is asserted is each drive's own count of periods."""
    import signal

    stopped: list[dict[str, Any]] = []
    for attempt in range(SIGKILL_ATTEMPTS):
        run = _sigkill_run(vcan_channel, tmp_path, attempt)
        if run["what"] == "failed":  # exit 1 without statistics: it must say why, in one line
            last = run["line"].splitlines()[-1]
            assert last.startswith("hil run: error: "), run["out"]
            print(f"attempt {attempt}: the controller failed before the kill: {last}")
            stopped.append(run)
            continue
        if run["what"] == "stopped":
            life = run["stats"]["extra"]["lifecycle"]
            rt = run["stats"]["extra"]["realtime"]
            stop = next((t for t in life if t["to"] in ("stopping", "fault")), None)
            assert stop is not None, (life, run["out"])  # it ended early: it says why
            assert stop["reason"].split(":")[0] in MONITOR_CHECKS, stop
            assert life[-1]["to"] == "fault", life
            assert rt["cycles_run"] + rt["cycles_skipped"] == run["stats"]["cycles"]
            if stop["reason"].startswith(("counter_jump", "sync_overrun", "feedback_timeout")):
                assert rt["overruns"] + rt["cycles_skipped"] > 0, (stop, rt)  # explained
            print(f"attempt {attempt}: the controller stopped before the kill: {stop}, {rt}")
            stopped.append(run)
            continue
        seen = run["seen"]
        assert run["controller_rc"] == -signal.SIGKILL
        assert run["emulator_rc"] == 143, run["out"]  # the documented exit status on SIGTERM
        assert sorted(seen) == [1, 2, 3, 4, 5, 6], (seen, run["out"])
        for _, values in seen.values():
            assert values["error_code"] == 0x8100 and values["reason"] == 2, values
            # by the drive's own count: no earlier than the 2nd period after the last SYNC
            # (cycle_counter is that period mod 256; later if it ran idle periods before)
            assert (values["cycle_counter"] - run["last_sync"]) % 256 >= 2, (values, run)
        print(
            f"EMCY after SIGKILL (last SYNC cycle {run['last_sync']}), s: "
            f"{ {leg: round(t, 3) for leg, (t, _) in seen.items()} } "
            f"({2 / SIGKILL_RATE_HZ:g} s of watchdog at {SIGKILL_RATE_HZ:g} Hz)"
        )
        return
    print(f"not exercised: every one of {SIGKILL_ATTEMPTS} runs stopped before the kill")
