"""The platform in Foxglove's 3D panel: transforms and a scene, with Foxglove's own schemas.

A :class:`FoxgloveScene` attached to a :class:`hil.logs.record.McapRecorder` (``recorder.scene``)
adds two channels to the log, both protobuf-encoded with the ``foxglove-sdk``'s message classes
and schemas (``foxglove.messages``), written through the recorder's MCAP writer like every other
channel (same chunks, same CRCs, same verifier):

* ``/tf`` (``foxglove.FrameTransform``): ``base`` (the base plate, at the world frame: the
  parameter file's world frame is at the centre of the base plate, z up), ``platform`` (the
  true pose, or the measured one: below), ``platform_desired`` (the trajectory's) and ``leg_1`` ..
  ``leg_6`` (at each base joint ``b_i``, z along the leg towards its top joint), all children
  of ``world``;
* ``/scene`` (``foxglove.SceneUpdate``): the base and top plates and the six legs as cylinders
  (each leg as long as it is, coloured by its drive's CiA 402 state as the drive last reported
  it in its feedback frame), and the desired top plate as a translucent ghost.

Sources. The true pose is what the recorder already records as ``/emulator/truth`` (the plant's
state at each SYNC, :func:`hil.logs.record.record_truth`): the scene is sampled from those very
values, so its ``platform`` transform reproduces the truth channel exactly. A log without the
truth (the controller's process: ``from_feedback``) has the pose the feedback measures instead,
the forward kinematics of the fed-back leg lengths, sampled at the SYNC frames. The drive states are
the statuswords of the FEEDBACK frames the recorder records (what the controller sees). The
desired pose is the trajectory's (``desired``: a callable the run's composition gives, the pose
at the trajectory step the controller is at; ``None`` before the run is active): the bus does not
carry it. Rate: :data:`SCENE_RATE_HZ`, and a sample at the first SYNC after any drive's state
changed.

Conventions: pose ``[X, Y, Z, alpha, beta, gamma]`` with ``R = Rz(gamma) Ry(beta) Rx(alpha)``
(:mod:`hil.platform.kinematics`), so the quaternion is ``q = q_z(gamma) q_y(beta) q_x(alpha)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    KeyValuePair,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from numpy.typing import ArrayLike

from hil.platform.errors import KinematicsError
from hil.platform.kinematics import Kinematics
from hil.platform.params import PlatformParams
from hil.protocol.cia402 import State, state_from_statusword

SCENE_RATE_HZ = 50.0
"""Samples per second of ``/tf`` and ``/scene``. Foxglove draws the 3D panel at the display's
rate (about 60 Hz); the platform's motion (the paper's trajectory, well under 10 Hz) looks the
same at 50 Hz as at the loop's 1 kHz, for a twentieth of the messages. The signals themselves
(``/can/<bus>/<MESSAGE>``, ``/emulator/truth``) stay at every cycle for the Plot panel."""

TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
WORLD = "world"
LEGS = 6
PLATE_THICKNESS_M = 0.05
LEG_DIAMETER_M = 0.12

STATE_COLOURS: dict[State | None, tuple[float, float, float, float]] = {
    State.OPERATION_ENABLED: (0.20, 0.75, 0.30, 1.0),  # green: in control
    State.SWITCHED_ON: (0.95, 0.80, 0.20, 1.0),  # amber: on the way up
    State.READY_TO_SWITCH_ON: (0.95, 0.80, 0.20, 1.0),
    State.QUICK_STOP_ACTIVE: (0.95, 0.50, 0.10, 1.0),  # orange: stopping
    State.FAULT_REACTION_ACTIVE: (0.90, 0.15, 0.15, 1.0),  # red: fault
    State.FAULT: (0.90, 0.15, 0.15, 1.0),
    State.SWITCH_ON_DISABLED: (0.55, 0.55, 0.60, 1.0),  # grey: braked, off
    State.NOT_READY_TO_SWITCH_ON: (0.55, 0.55, 0.60, 1.0),
    None: (0.30, 0.30, 0.35, 1.0),  # no feedback yet, or a statusword CiA 402 does not define
}
"""The colour of a leg by its drive's CiA 402 state (RGBA, 0..1)."""

_BASE_COLOUR = (0.35, 0.40, 0.50, 1.0)
_TOP_COLOUR = (0.30, 0.55, 0.85, 1.0)
_GHOST_COLOUR = (0.85, 0.85, 0.95, 0.25)


class SceneSink(Protocol):
    """What the scene writes through (:class:`hil.logs.record.McapRecorder`)."""

    def binary_channel(
        self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, encoding: str
    ) -> int: ...

    def write_bytes(self, channel_id: int, log_time_ns: int, data: bytes) -> None: ...


def quaternion(angles: ArrayLike) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of ``R = Rz(gamma) Ry(beta) Rx(alpha)``: ``q_z q_y q_x``."""
    a, b, g = (0.5 * float(v) for v in np.asarray(angles, dtype=float).reshape(3))
    ca, sa, cb, sb, cg, sg = (
        math.cos(a),
        math.sin(a),
        math.cos(b),
        math.sin(b),
        math.cos(g),
        math.sin(g),
    )
    # q_z(g) q_y(b) = (-sg sb, cg sb, sg cb, cg cb) as (x, y, z, w); times q_x(a) = (sa, 0, 0, ca)
    x1, y1, z1, w1 = -sg * sb, cg * sb, sg * cb, cg * cb
    return (
        w1 * sa + x1 * ca,
        y1 * ca + z1 * sa,
        z1 * ca - y1 * sa,
        w1 * ca - x1 * sa,
    )


def rotation_from_quaternion(q: Sequence[float]) -> np.ndarray:
    """The rotation matrix of a unit quaternion ``(x, y, z, w)`` (what a viewer applies)."""
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _z_to(n: np.ndarray) -> tuple[float, float, float, float]:
    """The shortest rotation taking the z axis onto the unit vector ``n`` (a leg's axis)."""
    w = 1.0 + float(n[2])
    if w < 1e-12:  # pointing straight down: half a turn about x
        return (1.0, 0.0, 0.0, 0.0)
    x, y = -float(n[1]), float(n[0])
    norm = math.sqrt(x * x + y * y + w * w)
    return (x / norm, y / norm, 0.0, w / norm)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _colour(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _pose(position: Sequence[float] = (0.0, 0.0, 0.0), q: Sequence[float] = _IDENTITY) -> Pose:
    return Pose(
        position=Vector3(x=position[0], y=position[1], z=position[2]),
        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def _transform(
    ns: int, child: str, t: Sequence[float] | np.ndarray, q: Sequence[float]
) -> FrameTransform:
    return FrameTransform(
        timestamp=_stamp(ns),
        parent_frame_id=WORLD,
        child_frame_id=child,
        translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def _plate(
    ns: int, name: str, frame: str, diameter: float, rgba: Any, about: str = ""
) -> SceneEntity:
    return SceneEntity(
        timestamp=_stamp(ns),
        frame_id=frame,
        id=name,
        frame_locked=True,
        metadata=[KeyValuePair(key="pose", value=about)] if about else None,
        cylinders=[
            CylinderPrimitive(
                pose=_pose(),
                size=Vector3(x=diameter, y=diameter, z=PLATE_THICKNESS_M),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_colour(rgba),
            )
        ],
    )


_SYNC = -1


def _feedback_leg(topic: str) -> int:
    """The leg of a ``/can/<bus>/FEEDBACK_<i>`` or ``.../FEEDBACK_FD_<i>`` topic, ``_SYNC``
    for the SYNC frames, else 0."""
    name = topic.rsplit("/", 1)[-1]
    if topic.startswith("/can/") and name in ("SYNC", "SYNC_FD"):
        return _SYNC
    if not name.startswith("FEEDBACK_"):
        return 0
    tail = name.rsplit("_", 1)[-1]
    leg = int(tail) if tail.isdigit() else 0
    return leg if 1 <= leg <= LEGS else 0


class FoxgloveScene:
    """The 3D channels of one recording, sampled at ``rate_hz`` from the truth it records.

    ``desired``: returns the trajectory's pose now (or ``None``: not known yet); called once per
    sample. Attach with :meth:`attach` (``recorder.scene = scene``, channels registered).

    ``from_feedback`` (a log without the truth: ``hil run``, the controller alone): the
    ``platform`` pose is then the one the feedback measures, the forward kinematics of the leg
    lengths fed back (``position_m`` of the FEEDBACK frames, 1 um steps), sampled at the SYNC
    frames; the value is the Newton iteration's first guess (e.g. the trajectory's start)."""

    def __init__(
        self,
        params: PlatformParams | Any,
        *,
        desired: Callable[[], ArrayLike | None] | None = None,
        rate_hz: float = SCENE_RATE_HZ,
        from_feedback: ArrayLike | None = None,
    ) -> None:
        self.base = np.array(params.base_joints_m, dtype=float).reshape(LEGS, 3)
        self.top = np.array(params.top_joints_m, dtype=float).reshape(LEGS, 3)
        self.base_diameter = 2.0 * float(np.max(np.linalg.norm(self.base[:, :2], axis=1)))
        self.top_diameter = 2.0 * float(np.max(np.linalg.norm(self.top[:, :2], axis=1)))
        self.desired = desired
        self.period_ns = round(1e9 / rate_hz)
        self.statusword: list[int | None] = [None] * LEGS
        self._sampled_states: list[State | None] = [None] * LEGS
        self._state_changed = False
        self.samples = 0
        self._next_ns = 0
        self._feedback_topics: dict[str, int] = {}
        self._sink: SceneSink | None = None
        self._tf = self._scene = 0
        self._kinematics: Kinematics | None = None
        self._guess = np.zeros(6)
        self.lengths: list[float | None] = [None] * LEGS
        self.fk_failures = 0  # samples skipped: the fed-back lengths had no pose (FK failed)
        self.pose_source = "true (the emulator's plant state)"
        self.start_pose = (
            None
            if from_feedback is None
            else tuple(float(v) for v in np.asarray(from_feedback, dtype=float).reshape(6))
        )
        if from_feedback is not None:
            self._kinematics = Kinematics(self.base, self.top)
            self._guess = np.asarray(from_feedback, dtype=float).reshape(6)
            self.pose_source = "measured (forward kinematics of the fed-back leg lengths)"

    def spec(self) -> Any:
        """This scene as plain data for a writer process. A desired pose goes with it when it
        is a :class:`TrajectoryPose` on :class:`StepTimes` (plain data too): the writer then
        evaluates the trajectory at the steps the loop hands it
        (:meth:`hil.logs.record_process.ProcessFrameRecorder.note_step`)."""
        from hil.logs.record_process import SceneSpec

        desired = self.desired
        portable = None
        if isinstance(desired, TrajectoryPose) and isinstance(desired.times, StepTimes):
            portable = TrajectoryPose(desired.workspace, desired.times)
        return SceneSpec(
            tuple(map(tuple, self.base.tolist())),
            tuple(map(tuple, self.top.tolist())),
            self.start_pose,
            portable,
        )

    def attach(self, sink: Any) -> FoxgloveScene:
        """Register ``/tf`` and ``/scene`` on ``sink`` (a recorder) and become its scene."""
        self._sink = sink
        for topic, cls in ((TF_TOPIC, FrameTransform), (SCENE_TOPIC, SceneUpdate)):
            schema = cls.get_schema()
            cid = sink.binary_channel(topic, schema.name, schema.encoding, schema.data, "protobuf")
            if topic == TF_TOPIC:
                self._tf = cid
            else:
                self._scene = cid
        sink.scene = self
        return self

    # --- inputs (from the recorder) ----------------------------------------------------------
    def on_signals(self, topic: str, t_s: float, signals: Mapping[str, float]) -> None:
        """A decoded frame: a FEEDBACK frame's statusword is its drive's state (and, from the
        feedback, its length); a SYNC frame is a sample's time from the feedback."""
        leg = self._feedback_topics.get(topic)
        if leg is None:
            leg = self._feedback_topics[topic] = _feedback_leg(topic)
        if leg > 0:
            status = signals.get("status")
            if status is not None and (sw := int(status)) != self.statusword[leg - 1]:
                # a statusword unchanged since the last frame is a state already compared: a
                # sample since then took it as its state, or it was flagged as changed then
                self.statusword[leg - 1] = sw
                if state_from_statusword(sw) is not self._sampled_states[leg - 1]:
                    self._state_changed = True
            if self._kinematics is not None and "position_m" in signals:
                self.lengths[leg - 1] = float(signals["position_m"])
        elif leg == _SYNC and self._kinematics is not None:
            self._from_feedback(t_s)

    def on_truth(self, t_s: float, pose: Any) -> None:
        """The plant's pose at a SYNC: a sample when ``1 / rate_hz`` has passed, or when a
        drive's state changed since the last sample (each transition is seen when it happens)."""
        if self._kinematics is not None:
            return  # this scene's pose is the feedback's
        ns = round(t_s * 1e9)
        if self._due(ns):
            self.write(ns, np.asarray(pose, dtype=float))

    def _due(self, ns: int) -> bool:
        if (ns < self._next_ns and not self._state_changed) or self._sink is None:
            return False
        self._next_ns = ns + self.period_ns
        return True

    def _from_feedback(self, t_s: float) -> None:
        ns = round(t_s * 1e9)
        lengths = self.lengths
        if any(x is None for x in lengths) or not self._due(ns):
            return
        assert self._kinematics is not None
        try:
            pose = self._kinematics.forward(
                [float(x) for x in lengths if x is not None], self._guess
            )
        except KinematicsError:
            self.fk_failures += 1
            return
        self._guess = pose
        self.write(ns, pose)

    # --- output ------------------------------------------------------------------------------
    def messages(
        self, ns: int, pose: np.ndarray, desired: ArrayLike | None
    ) -> tuple[list[FrameTransform], SceneUpdate]:
        """The transforms and the scene update of one sample at ``ns`` (log time, ns)."""
        q = quaternion(pose[3:])
        transforms = [
            _transform(ns, "base", (0.0, 0.0, 0.0), _IDENTITY),
            _transform(ns, "platform", pose[:3], q),
        ]
        if desired is not None:
            d = np.asarray(desired, dtype=float)
            transforms.append(_transform(ns, "platform_desired", d[:3], quaternion(d[3:])))
        s = pose[:3] + self.top @ rotation_from_quaternion(q).T - self.base  # legs' vectors
        lengths = np.sqrt(np.einsum("ij,ij->i", s, s))
        entities = [
            _plate(ns, "base_plate", "base", self.base_diameter, _BASE_COLOUR),
            _plate(ns, "top_plate", "platform", self.top_diameter, _TOP_COLOUR, self.pose_source),
        ]
        if desired is not None:
            entities.append(_plate(ns, "top_plate_desired", "platform_desired",
                                   self.top_diameter, _GHOST_COLOUR))  # fmt: skip
        for i in range(LEGS):
            leg = f"leg_{i + 1}"
            length = float(lengths[i])
            transforms.append(_transform(ns, leg, self.base[i], _z_to(s[i] / length)))
            sw = self.statusword[i]
            state = None if sw is None else state_from_statusword(sw)
            entities.append(
                SceneEntity(
                    timestamp=_stamp(ns),
                    frame_id=leg,
                    id=leg,
                    frame_locked=True,
                    cylinders=[
                        CylinderPrimitive(
                            pose=_pose((0.0, 0.0, 0.5 * length)),
                            size=Vector3(x=LEG_DIAMETER_M, y=LEG_DIAMETER_M, z=length),
                            bottom_scale=1.0,
                            top_scale=1.0,
                            color=_colour(STATE_COLOURS[state]),
                        )
                    ],
                    metadata=[
                        KeyValuePair(
                            key="cia402_state", value="unknown" if state is None else state.label
                        )
                    ],
                )
            )
        return transforms, SceneUpdate(entities=entities)

    def write(self, ns: int, pose: np.ndarray) -> None:
        """One sample through the sink: every transform on ``/tf``, the scene on ``/scene``."""
        assert self._sink is not None
        desired = self.desired() if self.desired is not None else None
        transforms, scene = self.messages(ns, pose, desired)
        self._sampled_states = [None if sw is None else state_from_statusword(sw)
                                for sw in self.statusword]  # fmt: skip
        self._state_changed = False
        for tf in transforms:
            self._sink.write_bytes(self._tf, ns, tf.encode())
        self._sink.write_bytes(self._scene, ns, scene.encode())
        self.samples += 1


@dataclass(frozen=True)
class StepTimes:
    """The times of trajectory steps, ``start_s + period_s * k`` (what
    :meth:`hil.node.joint_window.JointWindow.times` gives), as plain data a writer process
    can be handed."""

    start_s: float
    period_s: float

    def __call__(self, steps: Sequence[int]) -> np.ndarray:
        return self.start_s + self.period_s * np.asarray(steps)


class TrajectoryPose:
    """The desired pose of a scene: the workspace trajectory at the step the controller is at.

    :meth:`on_command` is the controller node's command hook (it only notes the step, once per
    leg and cycle); calling the object evaluates the trajectory there (once per scene sample).
    ``None`` until the controller's first command (before the run is active)."""

    def __init__(self, workspace: Any, times: Callable[[Sequence[int]], np.ndarray]) -> None:
        self.workspace = workspace
        self.times = times
        self.step: int | None = None

    def on_command(self, cycle: int, step: int, leg: int, f: float, unit: Any) -> None:
        self.step = step

    def __call__(self) -> np.ndarray | None:
        if self.step is None:
            return None
        return np.asarray(self.workspace.sample(float(self.times([self.step])[0]))[0])
