"""The 3D channels of a recording (hil/logs/foxglove_scene.py): Foxglove's schemas, the pose.

Every message on ``/tf`` and ``/scene`` is decoded with protobuf against the schema written
in the log, and that schema is the SDK's own; the transforms of a short lock-step run give back
the plant's true pose (``/emulator/truth`` of the same log) to 1e-9, each leg reaches its top
joint, and the legs' colours follow the drives' CiA 402 states.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove.messages import FrameTransform, SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.unknown_fields import UnknownFieldSet
from mcap.reader import make_reader

from hil.logs.foxglove_scene import SCENE_RATE_HZ, STATE_COLOURS, quaternion
from hil.logs.replay import read_log
from hil.platform.kinematics import rotation
from hil.platform.params import load_params
from hil.protocol.cia402 import State
from hil.runs.lockstep import LoopConfig, RunResult, run_lockstep


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RunResult]:
    path = tmp_path_factory.mktemp("scene") / "run.mcap"
    return path, run_lockstep(LoopConfig(duration_s=0.3, record_path=path))


def _matrix(q: Any) -> np.ndarray:
    """The rotation of a unit quaternion, written out here (not the module's)."""
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _unknown(msg: Any) -> int:
    """Fields the schema does not know, anywhere in the message."""
    n = len(UnknownFieldSet(msg))
    for field, value in msg.ListFields():
        if field.message_type is None:
            continue
        for item in value if field.is_repeated else [value]:
            n += _unknown(item)
    return n


def _decoded(path: Path) -> tuple[dict[str, list[tuple[int, Any]]], dict[int, dict[str, float]]]:
    """Every /tf and /scene message decoded with protobuf from the log's own schema (each
    re-encodes to the very bytes written, no unknown field); the truth records by log time."""
    classes: dict[int, Any] = {}
    out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    truth: dict[int, dict[str, float]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic == "/emulator/truth":
                truth[message.log_time] = json.loads(message.data)
                continue
            if channel.topic not in ("/tf", "/scene"):
                continue
            assert schema is not None and schema.encoding == "protobuf"
            assert channel.message_encoding == "protobuf"
            if schema.id not in classes:
                sdk_class: Any = {"/tf": FrameTransform, "/scene": SceneUpdate}[channel.topic]
                sdk = sdk_class.get_schema()
                assert (schema.name, schema.encoding, schema.data) == (
                    sdk.name, sdk.encoding, sdk.data
                )  # fmt: skip
                files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                pool = descriptor_pool.DescriptorPool()
                for file in files.file:
                    pool.Add(file)
                classes[schema.id] = message_factory.GetMessageClass(
                    pool.FindMessageTypeByName(schema.name)
                )
            msg = classes[schema.id].FromString(message.data)
            assert _unknown(msg) == 0
            assert msg.SerializeToString(deterministic=True) == message.data
            out[channel.topic].append((message.log_time, msg))
    return out, truth


def test_every_3d_message_decodes_against_the_sdks_schemas(run: tuple[Path, RunResult]) -> None:
    path, result = run
    messages, _ = _decoded(path)
    sync_cycles = result.stats["sync_cycles"]
    period_s = result.profile.period_s
    samples = len(messages["/scene"])
    # one sample per 1/SCENE_RATE_HZ of the run's SYNC cycles (the first at cycle 0)
    # plus one at each SYNC after a drive changed its state (a few, at the enable and the stop)
    periodic = sync_cycles * period_s * SCENE_RATE_HZ
    assert periodic <= samples <= periodic + 12
    children: dict[str, int] = defaultdict(int)
    for ns, tf in messages["/tf"]:
        assert tf.parent_frame_id == "world"
        assert tf.timestamp.seconds * 10**9 + tf.timestamp.nanos == ns
        children[tf.child_frame_id] += 1
    legs = {f"leg_{i}": samples for i in range(1, 7)}
    assert children == {"base": samples, "platform": samples, **legs,
                        "platform_desired": children["platform_desired"]}  # fmt: skip
    assert 0 < children["platform_desired"] < samples  # none before the first command
    ids = {e.id for _, scene in messages["/scene"] for e in scene.entities}
    assert ids == {"base_plate", "top_plate", "top_plate_desired", *legs}
    # the log stays what hil replay verifies (CRCs, indexes, statistics)
    assert len(read_log(path).frames) == result.stats["frames_recorded"]


def test_the_platform_transform_reproduces_the_true_pose(run: tuple[Path, RunResult]) -> None:
    path, _ = run
    messages, truth = _decoded(path)
    params = load_params()
    base = np.array(params.base_joints_m).reshape(6, 3)
    top = np.array(params.top_joints_m).reshape(6, 3)
    frames: dict[int, dict[str, Any]] = defaultdict(dict)
    for ns, tf in messages["/tf"]:
        frames[ns][tf.child_frame_id] = tf
    lengths = {
        ns: {e.id: e.cylinders[0].size.z for e in s.entities} for ns, s in messages["/scene"]
    }
    assert frames
    worst = 0.0
    for ns, tfs in frames.items():
        row = truth[ns]  # the truth record of that SYNC
        pose = np.array([row[k] for k in ("X", "Y", "Z", "alpha", "beta", "gamma")])
        tf = tfs["platform"]
        p = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        r = _matrix(tf.rotation)
        worst = max(
            worst, float(np.abs(p - pose[:3]).max()), float(np.abs(r - rotation(pose[3:])).max())
        )
        for i in range(6):  # each leg: from its base joint, along z, to its top joint
            leg = tfs[f"leg_{i + 1}"]
            origin = np.array([leg.translation.x, leg.translation.y, leg.translation.z])
            length = lengths[ns][f"leg_{i + 1}"]
            tip = origin + _matrix(leg.rotation)[:, 2] * length
            joint = pose[:3] + rotation(pose[3:]) @ top[i]
            worst = max(worst, float(np.abs(origin - base[i]).max()),
                        float(np.abs(tip - joint).max()))  # fmt: skip
    assert worst < 1e-9


def test_the_desired_transform_is_the_trajectorys_pose(run: tuple[Path, RunResult]) -> None:
    path, result = run
    messages, _ = _decoded(path)
    desired = result.log.pose_desired  # the run log's, at every trajectory step
    hits = 0
    for _, tf in messages["/tf"]:
        if tf.child_frame_id != "platform_desired":
            continue
        p = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        row = int(np.argmin(np.abs(desired[:, :3] - p).sum(axis=1)))
        assert np.abs(desired[row, :3] - p).max() < 1e-12
        assert np.abs(_matrix(tf.rotation) - rotation(desired[row, 3:])).max() < 1e-9
        hits += 1
    assert hits > 0


def test_legs_are_coloured_by_their_drives_state(run: tuple[Path, RunResult]) -> None:
    path, result = run
    messages, _ = _decoded(path)
    seen: list[set[str]] = []
    for _, scene in messages["/scene"]:
        states = set()
        for e in scene.entities:
            if not e.id.startswith("leg_"):
                continue
            (state,) = [kv.value for kv in e.metadata if kv.key == "cia402_state"]
            c = e.cylinders[0].color
            expected = {s.label if s else "unknown": rgba for s, rgba in STATE_COLOURS.items()}
            assert (c.r, c.g, c.b, c.a) == pytest.approx(expected[state])
            states.add(state)
        seen.append(states)
    assert seen[0] == {"unknown"}  # the first sample: before any feedback frame
    enabled = State.OPERATION_ENABLED.label
    assert any(s == {enabled} for s in seen)  # in control during the trajectory
    # the end-of-run stop (quick stop, then braked) is in the scene as it happens
    final = {State[name].label for name in result.stats["drive_states"]}
    assert final != {enabled}
    assert seen[-1] == final
    assert any(State.QUICK_STOP_ACTIVE.label in s for s in seen)


def test_quaternion_matches_the_kinematics_rotation() -> None:
    rng = np.random.default_rng(7)
    for angles in rng.uniform(-np.pi, np.pi, size=(200, 3)):
        x, y, z, w = quaternion(angles)
        assert x * x + y * y + z * z + w * w == pytest.approx(1.0, abs=1e-15)
        q = type("Q", (), {"x": x, "y": y, "z": z, "w": w})
        assert np.abs(_matrix(q) - rotation(angles)).max() < 1e-14


def test_the_shipped_layout_names_what_the_log_has(run: tuple[Path, RunResult]) -> None:
    """Every topic and field the layout's panels plot is in a demo log; the 3D panel shows
    the scene."""
    path, _ = run
    layout = json.loads(
        (Path(__file__).parent.parent / "foxglove/stewart-hil-layout.json").read_text()
    )
    fields: dict[str, set[str]] = defaultdict(set)
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json" and channel.topic not in fields:
                fields[channel.topic] = set(json.loads(message.data))
    kinds = set()
    for panel, config in layout["configById"].items():
        kinds.add(panel.split("!")[0])
        for p in config.get("paths", []):
            topic, _, field = p["value"].rpartition(".")
            assert field in fields[topic], p["value"]
    assert kinds == {"3D", "Plot", "StateTransitions"}
    assert layout["configById"]["3D!platform"]["topics"]["/scene"]["visible"]
    panels = json.dumps(layout["layout"])
    assert all(panel in panels for panel in layout["configById"])


def test_controller_legs_hold_each_units_values_per_cycle(run: tuple[Path, RunResult]) -> None:
    """/controller/legs: one record per trajectory step, the forces the run log has (the same
    hook), and each unit's dq_i within the feedback's resolution of the run log's (which
    takes the true lengths)."""
    path, result = run
    rows = {}
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/controller/legs"]):
            row = json.loads(message.data)
            rows[int(row["step"])] = row
    log = result.log
    assert sorted(rows) == list(range(len(log.t_s)))
    for step, row in rows.items():
        assert [row[f"force_{i}"] for i in range(1, 7)] == log.force[step].tolist()
        dq = np.array([row[f"dq_{i}"] for i in range(1, 7)])
        assert np.abs(dq - log.dq[step]).max() < 2e-5
        assert all(f"eps_{i}" in row and f"c_{i}" in row for i in range(1, 7))


def _topic(path: Path, topic: str) -> list[tuple[int, bytes]]:
    with open(path, "rb") as f:
        return [
            (m.log_time, bytes(m.data))
            for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)
        ]


def test_a_writer_process_log_has_the_desired_pose_an_in_process_log_has(
    run: tuple[Path, RunResult], tmp_path: Path
) -> None:
    """A realtime master's log is written by a writer process, which has no controller step:
    the loop hands it the step (``ProcessFrameRecorder.note_step``) among the frames. The same
    frames and steps give the same ``/tf`` and ``/scene`` messages, byte for byte, as the
    in-process recorder of a controller (pose from the feedback, desired from the steps)."""
    from hil.logs.foxglove_scene import FoxgloveScene, StepTimes, TrajectoryPose
    from hil.logs.record import FrameRecorder, McapRecorder
    from hil.logs.record_process import ProcessFrameRecorder, RecordingProcess
    from hil.protocol.codec import Protocol
    from hil.runs.lockstep import prepare

    source, _ = run
    frames = [msg for _, msg in read_log(source).frames]
    protocol = Protocol.load()
    sync_id = protocol.message("SYNC_FD").frame_id
    setup = prepare(LoopConfig(duration_s=0.3))
    times = StepTimes(setup.desired.start_s, setup.desired.period_s)

    def scene() -> FoxgloveScene:
        desired = TrajectoryPose(setup.workspace, times)
        return FoxgloveScene(setup.params, desired=desired, from_feedback=setup.start_pose)

    def steps() -> Any:  # after each SYNC from the 6th on, the step a controller would be at
        n = 0
        for msg in frames:
            step = None
            if msg.arbitration_id == sync_id:
                n += 1
                step = n - 6 if n > 5 else None
            yield msg, step

    inline = tmp_path / "inline.mcap"
    with McapRecorder(inline) as recorder:
        here = scene().attach(recorder)
        tap = FrameRecorder(recorder, protocol, "virtual")
        for msg, step in steps():
            tap(msg, "rx")
            if step is not None:
                assert isinstance(here.desired, TrajectoryPose)
                here.desired.step = step
    child = tmp_path / "child.mcap"
    writer = RecordingProcess(child, metadata={}, dbc_text=None, dbc_path=None,
                              bus_name="virtual", scene=scene().spec())  # fmt: skip
    ptap = ProcessFrameRecorder(writer)
    for msg, step in steps():
        ptap(msg, "rx")
        if step is not None:
            ptap.note_step(step)
    ptap.flush()
    writer.close()
    for topic in ("/tf", "/scene"):
        assert _topic(child, topic) == _topic(inline, topic), topic
    desired = [tf for _, tf in _decoded(child)[0]["/tf"] if tf.child_frame_id == "platform_desired"]
    assert len(desired) > 5
    # and each is the trajectory's pose at one of the steps handed over
    grid = [setup.workspace.sample(float(t))[0] for t in times(range(len(frames)))]
    for tf in desired:
        p = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        assert min(float(np.abs(p - g[:3]).max()) for g in grid) < 1e-12
