"""The MCAP log of a realtime participant, written by a child process.

Writing one frame to MCAP costs about 25 us in Python (JSON of the raw frame and of its decoded
signals, the MCAP records, zstd): at the FD profile's 1 kHz with some twenty frames per cycle
that is half a core, which a fixed-rate loop cannot spend in its own thread (the slack of a
cycle is shorter, and in the realtime demo the emulator thread needs the same GIL). So the
loop's tap (:class:`ProcessFrameRecorder`) only packs each frame into a buffer (about 1 us),
and once per cycle, in the slack, hands the buffer to a writer process through a pipe without
blocking; the writer (``python -m hil.logs.record_process`` semantics, started with ``spawn``) runs
the ordinary :class:`hil.logs.record.FrameRecorder` into the MCAP file.

Nothing is dropped: a batch the pipe cannot take now stays in the parent's buffer and goes
with the next one; a backlog above ``max_backlog`` frames is written with a blocking write
(counted in ``forced_writes``). At the end the parent sends an empty batch; the writer closes
the file (summary, index) and reports its counts. If the parent dies (SIGKILL) the writer
sees the pipe's end, writes what it had and closes the file: the log stays readable. The
writer ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole process group; the parent
unwinds and closes the log through the pipe).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import multiprocessing
import os
import signal
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import can

from hil.errors import ConfigError, HilError
from hil.protocol.frame_bytes import RX, TX, frame_flags, frame_from

_FRAME = struct.Struct("<BdIHB")  # kind 0, timestamp, id, flags, payload length
_TRUTH = struct.Struct("<Bd6d")  # kind 1, time, pose
_STEP = struct.Struct("<Bq")  # kind 2, the controller's trajectory step (the desired pose's)
_LEN = struct.Struct("!i")  # multiprocessing.Connection's framing
_F_SETPIPE_SZ = 1031
PIPE_BYTES = 1 << 20
"""The pipe's capacity (Linux F_SETPIPE_SZ; the default pipe-max-size): about half a second of
the FD profile's traffic at 1 kHz."""
START_TIMEOUT_S = 60.0
CLOSE_TIMEOUT_S = 120.0


def _writer_main(
    conn: Connection,
    done: Connection,
    path: str | None,
    metadata: dict[str, str],
    dbc_text: str | None,
    dbc_path: str | None,
    bus_name: str,
    scene: SceneSpec | None = None,
    live: tuple[str, int] | None = None,
) -> None:
    """The writer process: batches from ``conn`` into the MCAP file, counts back on ``done``
    (``live``: serves the log's channels too; its start's outcome is the first message)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with contextlib.suppress(OSError, AttributeError):  # never compete with the loop
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # not the parent's FIFO
        os.sched_setaffinity(0, range(os.cpu_count() or 1))  # nor pinned to its CPUs
        os.nice(5)
    from hil.logs.record import FrameRecorder, McapRecorder, record_truth
    from hil.protocol.codec import Protocol

    server = None
    if live is not None:
        from hil.logs.foxglove_live import FoxgloveLive

        try:
            server = FoxgloveLive(*live)
        except ConfigError as exc:
            done.send_bytes(b"error:" + str(exc).encode())
            return
    try:
        recorder = McapRecorder(
            path, metadata=metadata, dbc_text=dbc_text, live=server, own_live=server is not None
        )
    except ConfigError as exc:  # the file cannot be written: the parent says it, one line
        if server is not None:
            server.close()
        done.send_bytes(b"error:" + str(exc).encode())
        return
    if scene is not None:
        scene.attach(recorder)
    frames = FrameRecorder(recorder, Protocol.load(dbc_path), bus_name)
    done.send_bytes(b"ready" if server is None else f"ready:{server.url}".encode())
    ended = "end of run"
    try:
        while True:
            try:
                batch = conn.recv_bytes()
            except (EOFError, OSError):
                ended = "the recording process ended without closing the log"
                break
            if not batch:
                break
            view = memoryview(batch)
            i = 0
            while i < len(view):
                if view[i] == 0:
                    _, stamp, fid, flags, n = _FRAME.unpack_from(view, i)
                    i += _FRAME.size
                    msg = frame_from(
                        stamp, fid, flags, bytes(view[i : i + n]), is_rx=bool(flags & RX),
                        channel=None,
                    )  # fmt: skip
                    i += n
                    frames.write(msg, "tx" if flags & TX else "rx", stamp)
                elif view[i] == 2:
                    _, step = _STEP.unpack_from(view, i)
                    i += _STEP.size
                    if scene is not None and scene.desired is not None:
                        scene.desired.step = step
                else:
                    _, t_s, *pose = _TRUTH.unpack_from(view, i)
                    i += _TRUTH.size
                    record_truth(recorder, t_s, _Pose(pose))
    finally:
        recorder.close()
        done.send_bytes(json.dumps({**frames.stats(), "writer": ended}).encode())


@dataclass(frozen=True)
class SceneSpec:
    """The 3D channels of a log a writer process writes (:mod:`hil.logs.foxglove_scene`), as
    plain data for the child: the joints, and the pose's source: ``start_pose`` None, the truth
    the log records (an emulator's); else the feedback's forward kinematics from there (a
    controller's, whose truth, if any, is written only at the end)."""

    base_joints_m: tuple[tuple[float, ...], ...]
    top_joints_m: tuple[tuple[float, ...], ...]
    start_pose: tuple[float, ...] | None = None
    desired: Any = None  # a hil.logs.foxglove_scene.TrajectoryPose on StepTimes, or None

    def attach(self, recorder: Any) -> None:
        from hil.logs.foxglove_scene import FoxgloveScene

        FoxgloveScene(self, desired=self.desired, from_feedback=self.start_pose).attach(recorder)


class _Pose(list):  # type: ignore[type-arg]
    """A pose list with numpy's ``tolist`` (what :func:`hil.logs.record.record_truth` calls)."""

    def tolist(self) -> list[float]:
        return list(self)


class RecordingProcess:
    """The writer process of one MCAP file, and the parent's side of its pipe."""

    def __init__(
        self,
        path: str | Path | None,
        *,
        metadata: Mapping[str, str],
        dbc_text: str | None,
        dbc_path: str | Path | None,
        bus_name: str,
        scene: SceneSpec | None = None,
        live: tuple[str, int] | None = None,
    ) -> None:
        self.path = None if path is None else Path(path)
        self._what = "the live view" if self.path is None else f"recording '{self.path}'"
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._start(
            None if self.path is None else str(self.path),
            {k: str(v) for k, v in metadata.items()},
            dbc_text,
            None if dbc_path is None else str(dbc_path),
            bus_name,
            scene,
            live,
        )
        self._fd = self._conn.fileno()
        with contextlib.suppress(OSError):  # else 64 KiB: more batches wait in our buffer
            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, PIPE_BYTES)
        os.set_blocking(self._fd, False)
        self._pending = bytearray()  # framed batches not yet taken by the pipe
        self.closed = False
        self.result: dict[str, Any] = {}

    def _start(self, *writer_args: Any) -> None:
        """The writer process (``spawn``: a fresh interpreter), its pipes, its first word."""
        ctx = multiprocessing.get_context("spawn")
        reader, self._conn = ctx.Pipe(duplex=False)
        done_reader, done_writer = ctx.Pipe(duplex=False)
        self._done = done_reader
        self._process = ctx.Process(
            target=_writer_main,
            args=(reader, done_writer, *writer_args),
            name="mcap-writer",
            daemon=False,
        )
        self._process.start()
        reader.close()
        done_writer.close()
        self._wait_started()

    def _wait_started(self) -> None:
        """The writer's first word: ready (serving live, or not), or why it could not start."""
        if not self._done.poll(START_TIMEOUT_S):
            self._process.kill()
            raise HilError(f"{self._what}: the writer process did not start")
        try:
            started = self._done.recv_bytes()
        except EOFError:  # it died before its first word (it prints its own traceback)
            self._process.join(START_TIMEOUT_S)
            raise HilError(
                f"{self._what}: the writer process ended as it started (exit "
                f"{self._process.exitcode})"
            ) from None
        if started.startswith(b"error:"):  # the live server or the file: a usage error
            self._process.join(START_TIMEOUT_S)
            raise ConfigError(started[len(b"error:") :].decode())
        if started.startswith(b"ready:"):
            print(f"serving Foxglove's WebSocket protocol on {started[6:].decode()}", flush=True)

    def send(self, batch: bytes | bytearray, *, block: bool = False) -> None:
        """Queue one batch (framed as :class:`multiprocessing.connection.Connection` does)
        and write as much of the queue as the pipe takes now (all of it with ``block``)."""
        if batch:
            self._pending += _LEN.pack(len(batch))
            self._pending += batch
        self.pump(block=block)

    def pump(self, *, block: bool = False) -> None:
        pending = self._pending
        if not pending:
            return
        if block:
            os.set_blocking(self._fd, True)
        try:
            while pending:
                try:
                    n = os.write(self._fd, pending)
                except BlockingIOError:
                    return  # the pipe is full: the rest goes with the next batch
                except BrokenPipeError as exc:
                    raise HilError(f"{self._what}: the writer process is gone ({exc})") from exc
                del pending[:n]
        finally:
            if block:
                os.set_blocking(self._fd, False)

    def record_truth(self, t_s: float, pose: Any) -> None:
        """The plant's pose on ``/emulator/truth`` (one record, sent now without blocking)."""
        self.send(_TRUTH.pack(1, t_s, *(float(x) for x in pose)))

    @property
    def pending_bytes(self) -> int:
        return len(self._pending)

    def close(self) -> dict[str, Any]:
        """Send the rest and the end; wait for the writer to close the file."""
        if self.closed:
            return self.result
        self.closed = True
        try:
            self.pump(block=True)
            os.set_blocking(self._fd, True)
            self._conn.send_bytes(b"")
        finally:
            self._conn.close()
        if self._done.poll(CLOSE_TIMEOUT_S):
            self.result = json.loads(self._done.recv_bytes())
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.exitcode != 0:
            raise HilError(
                f"{self._what}: the writer process failed (exit "
                f"{self._process.exitcode}); the log may be incomplete"
            )
        return self.result


class ProcessFrameRecorder:
    """The tap of a realtime loop whose log a :class:`RecordingProcess` writes, with the
    interface the realtime loops use (``backlog``, ``drain``, ``flush``, ``stats``). A sent
    frame is stamped with ``time.time()`` when the bus took it, a received one keeps its bus
    time stamp; the payload is copied at once (the sender may reuse its message object)."""

    def __init__(self, writer: RecordingProcess, *, max_backlog: int = 20_000) -> None:
        self.writer = writer
        self._buf = bytearray()
        self._count = 0  # frames in _buf
        self.received = 0
        self.sent = 0
        self.max_backlog = max_backlog
        self.forced = 0
        self.peak_backlog = 0
        self.batches = 0
        self._step: int | None = None

    def __call__(self, msg: can.Message, direction: str) -> None:
        tx = direction == "tx"
        flags = frame_flags(msg) | (RX if msg.is_rx else 0) | (TX if tx else 0)
        data = msg.data
        self._buf += _FRAME.pack(0, time.time() if tx else msg.timestamp, msg.arbitration_id,
                                 flags, len(data))  # fmt: skip
        self._buf += data
        self._count += 1
        if tx:
            self.sent += 1
        else:
            self.received += 1
        if self._count > self.max_backlog:
            self.forced += 1
            self._ship(block=True)

    def note_step(self, step: int) -> None:
        """The controller's trajectory step, in the stream where it stands among the frames:
        the writer's scene evaluates its desired pose there (an unchanged step is not sent)."""
        if step != self._step:
            self._step = step
            self._buf += _STEP.pack(2, step)

    @property
    def backlog(self) -> int:
        return self._count + (1 if self.writer.pending_bytes else 0)

    def _ship(self, *, block: bool = False) -> None:
        if self._count > self.peak_backlog:
            self.peak_backlog = self._count
        if self._buf:
            self.batches += 1
        self.writer.send(self._buf, block=block)
        self._buf = bytearray()
        self._count = 0

    def drain(self, until: float, clock: Any = time.monotonic) -> int:
        """Hand the frames queued so far to the writer (never blocks); returns how many."""
        n = self._count
        if n or self.writer.pending_bytes:
            self._ship()
        return n

    def flush(self) -> None:
        self._ship(block=True)

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "frames_received": self.received,
            "frames_sent": self.sent,
            "peak_backlog": self.peak_backlog,
            "forced_writes": self.forced,
            "batches": self.batches,
            "writer": "child process",
        }
        result = self.writer.result
        if result:
            out["frames_recorded"] = result.get("frames_recorded")
            out["messages_recorded"] = result.get("messages_recorded")
            if result.get("writer") != "end of run":
                out["writer_ended"] = result.get("writer")
        return out
