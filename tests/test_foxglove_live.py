"""``hil demo --foxglove``: the run served live over Foxglove's WebSocket protocol.

The client here is written from RFC 6455 and the protocol's spec (``foxglove.websocket.v1`` and
its successor ``foxglove.sdk.v1``, which foxglove-sdk 0.30 speaks:
advertise, subscribe, binary message data ``0x01 | subscription u32 | log time u64 |
payload``), not the SDK's: it connects on loopback while the demo runs, subscribes to the raw
frames and the transforms as they are advertised, and decodes what it receives.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from hil.cli import main
from hil.errors import ConfigError
from hil.logs.foxglove_live import parse_endpoint

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
"""What the client offers, as Foxglove's app does: foxglove-sdk 0.30's server speaks
``foxglove.sdk.v1``, the successor of ``foxglove.websocket.v1`` with the same framing."""
WANTED = ("/tf", "/can/virtual/frames")


class Client:
    """A minimal WebSocket client (text frames out, masked; any frame in)."""

    def __init__(self, port: int, give_up_s: float = 60.0) -> None:
        deadline = time.monotonic() + give_up_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=give_up_s)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}"
                "\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        lines = head.decode().split("\r\n")
        assert lines[0].split()[1] == "101", lines[0]
        headers = {
            k.lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)
        }
        accept = base64.b64encode(
            hashlib.sha1((key + "258EAFA5-E914-47DA-95CA-C5AB0DC85B11").encode()).digest()
        ).decode()
        assert headers["sec-websocket-accept"] == accept
        assert headers["sec-websocket-protocol"] in SUBPROTOCOLS

    def _exact(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("closed")
            data += chunk
        return data

    def send_text(self, text: str) -> None:
        payload = text.encode()
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x81]) + (
            bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        )
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def receive(self) -> tuple[int, bytes]:
        """One message: (opcode, payload); fragments joined, pings answered."""
        opcode, data = 0, b""
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else b""
            payload = self._exact(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            op = b0 & 0x0F
            if op == 9:  # ping: pong, masked
                key = os.urandom(4)
                body = bytes(b ^ key[i % 4] for i, b in enumerate(payload))
                self.sock.sendall(bytes([0x8A, 0x80 | len(payload)]) + key + body)
                continue
            if op:
                opcode = op
            data += payload
            if b0 & 0x80:
                return opcode, data


def _listen(port: int, got: dict[str, Any]) -> None:
    client = Client(port)
    subscriptions: dict[int, dict[str, Any]] = {}
    try:
        while True:
            opcode, data = client.receive()
            if opcode == 8:  # close
                return
            if opcode == 1:
                msg = json.loads(data)
                got.setdefault("ops", []).append(msg["op"])
                if msg["op"] == "status" and "unknown channel" in msg.get("message", "").lower():
                    # the server advertises a channel a moment before it accepts subscriptions
                    # to it (foxglove-sdk 0.30); subscribe again, a few times at most
                    cid = int(msg["message"].rsplit(":", 1)[1])
                    subs = [{"id": k, "channelId": cid}
                            for k, ch in subscriptions.items() if ch["id"] == cid]  # fmt: skip
                    retries = got["retries"] = got.get("retries", 0) + 1
                    if subs and retries < 100:
                        time.sleep(0.01)
                        client.send_text(json.dumps({"op": "subscribe", "subscriptions": subs}))
                if msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        if ch["topic"] in WANTED:
                            sub = len(subscriptions) + 1
                            subscriptions[sub] = ch
                            subs.append({"id": sub, "channelId": ch["id"]})
                    if subs:
                        client.send_text(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif opcode == 2 and data[0] == 0x01:
                sub, log_time = struct.unpack_from("<IQ", data, 1)
                ch = subscriptions[sub]
                got.setdefault(ch["topic"], []).append((log_time, data[13:], ch))
    except (ConnectionError, OSError):
        return
    finally:
        client.sock.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_demo_serves_frames_and_transforms_live(tmp_path: Path) -> None:
    port = _free_port()
    got: dict[str, Any] = {}
    listener = threading.Thread(target=_listen, args=(port, got), daemon=True)
    listener.start()
    status = main(["demo", "--out", str(tmp_path), "--duration-s", "0.3", "--no-plots",
                   "--quiet", "--foxglove", f"127.0.0.1:{port}"])  # fmt: skip
    assert status == 0
    listener.join(timeout=30)
    assert not listener.is_alive()  # the server closed when the run ended
    assert got["ops"][0] == "serverInfo"
    frames = got["/can/virtual/frames"]
    assert len(frames) > 100
    record = json.loads(frames[-1][1])
    assert {"id", "data", "timestamp"} <= set(record)
    transforms = got["/tf"]
    ch = transforms[0][2]
    assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
        "protobuf", "foxglove.FrameTransform", "protobuf"
    )  # fmt: skip
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.FrameTransform"))
    children = {cls.FromString(payload).child_frame_id for _, payload, _ in transforms}
    assert {"base", "platform", "leg_1", "leg_6"} <= children
    times = [t for t, _, _ in transforms]
    assert times == sorted(times)


def test_endpoint_defaults_to_loopback_and_refuses_a_bad_port() -> None:
    assert parse_endpoint("8765") == ("127.0.0.1", 8765)
    assert parse_endpoint("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_endpoint("[::1]:9000") == ("::1", 9000)
    for bad in ("http", "70000", "host:", "-1"):
        with pytest.raises(ConfigError, match="expected \\[HOST:\\]PORT"):
            parse_endpoint(bad)


def test_a_port_in_use_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        status = main(["demo", "--out", str(tmp_path / "o"), "--duration-s", "0.2",
                       "--foxglove", f"127.0.0.1:{port}"])  # fmt: skip
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--foxglove 127.0.0.1:{port}: cannot serve there" in err[0], err


def _transforms(path: Path, child: str) -> list[tuple[int, Any]]:
    """The ``child`` transforms of a log, decoded with the log's own protobuf schema."""
    from mcap.reader import make_reader

    out, cls = [], None
    with open(path, "rb") as f:
        for schema, _, message in make_reader(f).iter_messages(topics=["/tf"]):
            if cls is None:
                assert schema is not None
                pool = descriptor_pool.DescriptorPool()
                for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(file)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            tf = cls.FromString(message.data)
            if tf.child_frame_id == child:
                out.append((message.log_time, tf))
    return out


def test_hil_run_serves_live_and_its_log_has_the_feedbacks_pose(tmp_path: Path) -> None:
    """``hil run`` (the controller alone, its own process in a real setup; threads here on one
    virtual bus): served live with transforms and frames; its log's platform pose is the
    forward kinematics of the fed-back lengths; ``hil emulate``'s log has the true pose."""
    import dataclasses
    import uuid

    import numpy as np

    from hil.logs.foxglove_live import FoxgloveLive
    from hil.platform.kinematics import Kinematics, rotation
    from hil.platform.params import load_params
    from hil.runs.lockstep import BusConfig, LoopConfig
    from hil.runs.processes import run_controller, serve_emulator

    cfg = LoopConfig(duration_s=0.3, bus=BusConfig("virtual", f"fox-{uuid.uuid4().hex}"))
    emu_cfg = dataclasses.replace(cfg, record_path=tmp_path / "emulate.mcap")
    ctl_cfg = dataclasses.replace(cfg, record_path=tmp_path / "run.mcap")
    errors: list[BaseException] = []

    def emulate() -> None:
        try:
            serve_emulator(emu_cfg, timeout_s=30)
        except BaseException as exc:  # reported below
            errors.append(exc)

    got: dict[str, Any] = {}
    with FoxgloveLive("127.0.0.1", 0) as live:
        listener = threading.Thread(target=_listen, args=(live.port, got), daemon=True)
        listener.start()
        emulator = threading.Thread(target=emulate)
        emulator.start()
        run_controller(ctl_cfg, timeout_s=30, live=live)
        emulator.join(60)
    listener.join(30)
    assert not errors, errors
    assert len(got["/can/virtual/frames"]) > 100 and len(got["/tf"]) > 10
    params = load_params()
    kin = Kinematics(params.base_joints_m, params.top_joints_m)
    # the controller's log: each platform pose has the leg lengths last fed back before it
    lengths: list[float | None] = [None] * 6
    feedback = []
    from mcap.reader import make_reader

    with open(ctl_cfg.record_path, "rb") as f:  # type: ignore[arg-type]
        # in the order recorded: a received frame keeps the bus's (here simulated) stamp, a
        # sent one the wall time, so log-time order is not arrival order in this log
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            name = channel.topic.rsplit("/", 1)[-1]
            if name.startswith("FEEDBACK_FD_"):
                lengths[int(name[-1]) - 1] = json.loads(message.data)["position_m"]
            elif name == "SYNC_FD" and None not in lengths:
                feedback.append((message.log_time, list(lengths)))
    measured = dict(feedback)
    poses = _transforms(ctl_cfg.record_path, "platform")  # type: ignore[arg-type]
    assert len(poses) > 5
    for ns, tf in poses:
        x, y, z, w = tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w
        angles_r = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        p = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        legs = p + kin.top @ angles_r.T - kin.base
        assert np.abs(np.linalg.norm(legs, axis=1) - measured[ns]).max() < 1e-9
    # the emulator's log: the true pose, as in a demo's
    truth = {}
    with open(emu_cfg.record_path, "rb") as f:  # type: ignore[arg-type]
        for _, _, message in make_reader(f).iter_messages(topics=["/emulator/truth"]):
            truth[message.log_time] = json.loads(message.data)
    true_poses = _transforms(emu_cfg.record_path, "platform")  # type: ignore[arg-type]
    assert len(true_poses) > 5
    for ns, tf in true_poses:
        row = truth[ns]
        assert abs(tf.translation.z - row["Z"]) < 1e-12
        r = rotation([row["alpha"], row["beta"], row["gamma"]])
        x, y, z, w = tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w
        assert (
            abs(r[0, 1] - 2 * (x * y - z * w)) < 1e-9
            and abs(r[2, 2] - (1 - 2 * (x * x + y * y))) < 1e-9
        )


def test_hil_run_serves_live_without_a_recording(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``hil run --foxglove PORT`` without ``--record``: the same channels served, no file
    written (the controller through the command; its emulator a thread on the same bus)."""
    import uuid

    from hil.runs.lockstep import BusConfig, LoopConfig
    from hil.runs.processes import serve_emulator

    channel = f"fox-{uuid.uuid4().hex}"
    errors: list[BaseException] = []

    def emulate() -> None:
        try:
            serve_emulator(
                LoopConfig(duration_s=0.5, bus=BusConfig("virtual", channel)), timeout_s=30
            )
        except BaseException as exc:  # reported below
            errors.append(exc)

    monkeypatch.chdir(tmp_path)
    port = _free_port()
    got: dict[str, Any] = {}
    listener = threading.Thread(target=_listen, args=(port, got), daemon=True)
    listener.start()
    emulator = threading.Thread(target=emulate)
    emulator.start()
    status = main(["run", "-i", "virtual", "-c", channel, "--duration-s", "0.5",
                   "--timeout-s", "30", "--foxglove", f"127.0.0.1:{port}"])  # fmt: skip
    emulator.join(60)
    listener.join(30)
    assert status == 0 and not errors, errors
    out = capsys.readouterr().out
    assert "live view only: nothing is recorded" in out
    assert json.loads(out[out.index("{") :])["extra"]["recording"]["path"] is None
    assert len(got["/can/virtual/frames"]) > 100 and len(got["/tf"]) > 5
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_writer_process_serves_live_without_a_file(tmp_path: Path) -> None:
    """A realtime master's writer process with no path: it serves, and writes no file."""
    from hil.logs.record_process import ProcessFrameRecorder, RecordingProcess
    from hil.logs.replay import read_log
    from hil.runs.lockstep import LoopConfig, run_lockstep

    source = tmp_path / "source.mcap"
    run_lockstep(LoopConfig(duration_s=0.05, record_path=source))
    frames = read_log(source).frames
    port = _free_port()
    writer = RecordingProcess(None, metadata={}, dbc_text=None, dbc_path=None,
                              bus_name="virtual", live=("127.0.0.1", port))  # fmt: skip
    got: dict[str, Any] = {}
    listener = threading.Thread(target=_listen, args=(port, got), daemon=True)
    listener.start()
    tap = ProcessFrameRecorder(writer)
    deadline = time.monotonic() + 60
    while not got.get("/can/virtual/frames") and time.monotonic() < deadline:
        for _, msg in frames:
            msg.timestamp += 1.0
            tap(msg, "rx")
        tap.flush()
        time.sleep(0.05)
    result = writer.close()
    listener.join(30)
    assert got.get("/can/virtual/frames")
    assert result["frames_recorded"] >= len(frames)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["source.mcap"]


def test_a_writer_process_serves_its_log_live(tmp_path: Path) -> None:
    """A realtime loop's log is written by a writer process (hil/logs/record_process.py): with
    an endpoint it serves the log there, the scene sampled from the truth it is handed."""
    import numpy as np

    from hil.logs.record_process import ProcessFrameRecorder, RecordingProcess, SceneSpec
    from hil.logs.replay import read_log
    from hil.platform.params import load_params
    from hil.runs.lockstep import LoopConfig, run_lockstep

    source = tmp_path / "source.mcap"
    run_lockstep(LoopConfig(duration_s=0.05, record_path=source))
    frames = read_log(source).frames
    truth = []
    from mcap.reader import make_reader

    with open(source, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/emulator/truth"]):
            row = json.loads(m.data)
            truth.append(
                (m.log_time / 1e9, [row[k] for k in ("X", "Y", "Z", "alpha", "beta", "gamma")])
            )
    params = load_params()
    spec = SceneSpec(
        tuple(map(tuple, np.reshape(params.base_joints_m, (6, 3)).tolist())),
        tuple(map(tuple, np.reshape(params.top_joints_m, (6, 3)).tolist())),
    )
    port = _free_port()
    writer = RecordingProcess(tmp_path / "rt.mcap", metadata={}, dbc_text=None, dbc_path=None,
                              bus_name="virtual", scene=spec, live=("127.0.0.1", port))  # fmt: skip
    got: dict[str, Any] = {}
    listener = threading.Thread(target=_listen, args=(port, got), daemon=True)
    listener.start()
    tap = ProcessFrameRecorder(writer)
    deadline = time.monotonic() + 60
    rounds = 0
    # the log again and again (its time stamps later each round) until the client, which
    # subscribes once the channels are advertised, has received both
    while not (got.get("/tf") and got.get("/can/virtual/frames")) and time.monotonic() < deadline:
        shift = rounds * 1.0
        for _, msg in frames:
            msg.timestamp += 1.0 if rounds else 0.0
            tap(msg, "rx")
        tap.flush()
        for t_s, pose in truth:
            writer.record_truth(t_s + shift, pose)
        rounds += 1
        time.sleep(0.05)
    writer.close()
    listener.join(30)
    assert got.get("/tf") and got.get("/can/virtual/frames"), (rounds, list(got))
    assert read_log(tmp_path / "rt.mcap").error is None


def test_a_writer_process_on_a_port_in_use_is_a_usage_error(tmp_path: Path) -> None:
    from hil.logs.record_process import RecordingProcess

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ConfigError, match=f"--foxglove 127.0.0.1:{port}: cannot serve there"):
            RecordingProcess(tmp_path / "x.mcap", metadata={}, dbc_text=None, dbc_path=None,
                             bus_name="virtual", live=("127.0.0.1", port))  # fmt: skip
