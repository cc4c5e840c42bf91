"""Recording and replay-decode benchmark (issue 6).

Run: ``python -m benchmarks.record_bench`` (``make bench-record``). Prints figures, asserts
nothing.

* **Recording**: the frames of a lock-step run of the default FD profile (``fd-1M-8M``, 1 kHz),
  recorded as a participant records them (:class:`hil.logs.record.FrameRecorder`: the raw frame on
  ``/can/<bus>/frames`` and every signal decoded on ``/can/<bus>/<MESSAGE>``, zstd chunks of
  16 kB), into a file in a temporary directory. Figure: frames per second, best of REPEATS.
* **Replay-decode**: :func:`hil.logs.replay.read_log` of that file (the verifying reader of
  :mod:`hil.logs.log_verify`: every record, CRC, index and statistic checked, every raw frame
  rebuilt) and the DBC decode of every frame. Frames per second.
* Against the FD profile's frame rate at 1 kHz: per cycle SYNC_FD, 6 FEEDBACK_FD and 6 UNIT
  (13 frames), plus the six drives' heartbeats at 10 Hz: 13,060 frames/s. Target: recording
  at least 3x that.
* **With the 3D channels** (issue 15, :mod:`hil.logs.foxglove_scene`): the same frames with a
  scene attached and the truth handed at each SYNC (as a lock-step run's recorder has it), and
  what the scene alone costs per sample and per second of run.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from hil.logs.foxglove_scene import SCENE_RATE_HZ, FoxgloveScene
from hil.logs.record import FrameRecorder, McapRecorder, record_truth
from hil.logs.replay import read_log
from hil.platform.params import load_params
from hil.protocol.codec import Protocol
from hil.protocol.profiles import load_profile
from hil.runs.lockstep import LoopConfig, run_lockstep

DURATION_S = 2.0
REPEATS = 5
FRAMES_PER_CYCLE = 13  # SYNC_FD + 6 FEEDBACK_FD + 6 UNIT
HEARTBEATS_PER_S = 6 * 10  # six drives at 10 Hz
TARGET_RATIO = 3.0
COST_SAMPLES = 500


def _truth(path: Path) -> list[np.ndarray]:
    """The plant's pose at each SYNC, from a log's ``/emulator/truth``."""
    keys = ("X", "Y", "Z", "alpha", "beta", "gamma")
    with open(path, "rb") as f:
        return [
            np.array([json.loads(m.data)[k] for k in keys])
            for _, _, m in make_reader(f).iter_messages(topics=["/emulator/truth"])
        ]


def main() -> None:
    protocol = Protocol.load()
    profile = load_profile("fd-1M-8M")
    fd_rate = FRAMES_PER_CYCLE * profile.rate_hz + HEARTBEATS_PER_S
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "source.mcap"
        run_lockstep(LoopConfig(duration_s=DURATION_S, record_path=source))
        frames = read_log(source).frames
        n = len(frames)
        print(f"frames: {n} of a {DURATION_S:g} s lock-step run ({profile.name}, "
              f"{profile.rate_hz:g} Hz)")  # fmt: skip

        truth = _truth(source)
        sync_id = protocol.message("SYNC_FD").frame_id
        params = load_params()

        def record(out: Path, scene: bool, truth_log: bool) -> tuple[float, McapRecorder]:
            """The frames as a tap records them; ``scene``: the 3D channels too, sampled from
            the truth at each SYNC; ``truth_log``: the truth recorded too (/emulator/truth, as
            in a lock-step run's log; it then feeds the scene, as there)."""
            t0 = time.perf_counter()
            with McapRecorder(out, dbc_text=Path(protocol.source).read_text()) as recorder:
                sampler = FoxgloveScene(params).attach(recorder) if scene else None
                tap = FrameRecorder(recorder, protocol, "bench")
                k = 0
                for _, msg in frames:
                    tap(msg, "rx")
                    if msg.arbitration_id == sync_id and k < len(truth):
                        if truth_log:
                            record_truth(recorder, msg.timestamp, truth[k])
                        elif sampler is not None:
                            sampler.on_truth(msg.timestamp, truth[k])
                        k += 1
            return time.perf_counter() - t0, recorder

        variants = {"frames": (False, False), "3d": (True, False), "all": (True, True)}
        best: dict[str, float] = {}
        sizes: dict[str, int] = {}
        for i in range(REPEATS):
            for name, (scene, truth_log) in variants.items():
                out = Path(tmp) / f"{name}{i}.mcap"
                seconds, recorder = record(out, scene, truth_log)
                best[name] = min(best.get(name, math.inf), seconds)
                sizes[name] = out.stat().st_size
                if name == "frames":
                    recorded = recorder.frames_recorded.get("bench", 0)
                if name == "3d":
                    samples = recorder.scene.samples
        out = Path(tmp) / f"frames{REPEATS - 1}.mcap"
        size = sizes["frames"]

        decode_s = []
        for _ in range(REPEATS):
            decoder = protocol.decoder()
            t0 = time.perf_counter()
            contents = read_log(out)
            for _, msg in contents.frames:
                decoder.decode(msg)
            decode_s.append(time.perf_counter() - t0)

        # the 3D channels' own cost, per sample and per second of a 1 kHz run
        with McapRecorder(Path(tmp) / "cost.mcap") as recorder:
            scene = FoxgloveScene(params).attach(recorder)
            pose = truth[len(truth) // 2]
            t0 = time.perf_counter()
            for i in range(COST_SAMPLES):
                scene.write(i * 20_000_000, pose)
            sample_us = (time.perf_counter() - t0) / COST_SAMPLES * 1e6
            recorder.scene = None  # the truth record alone
            t0 = time.perf_counter()
            for i in range(COST_SAMPLES):
                record_truth(recorder, i * 1e-3, pose)
            truth_us = (time.perf_counter() - t0) / COST_SAMPLES * 1e6

    rec_rate = n / best["frames"]
    dec_rate = n / min(decode_s)
    print(f"recording (raw + all signals decoded, zstd):  {rec_rate:>10,.0f} frames/s "
          f"({size / n:.0f} bytes/frame in the file)")  # fmt: skip
    scene_rate = n / best["3d"]
    all_rate = n / best["all"]
    print(f"  + the 3D channels (/tf, /scene, {samples} samples):    {scene_rate:>10,.0f} frames/s "
          f"({sizes['3d'] / n:.0f} bytes/frame)")  # fmt: skip
    print(f"  + the truth they are sampled from (a demo's log): {all_rate:>10,.0f} frames/s "
          f"({sizes['all'] / n:.0f} bytes/frame)")  # fmt: skip
    scene_ms = SCENE_RATE_HZ * sample_us / 1000  # per second of run
    frames_ms = fd_rate / rec_rate * 1000  # recording the FD profile's traffic, per second
    print(f"  their cost: {sample_us:.0f} us per scene sample (9 transforms, 1 scene update): "
          f"{scene_ms:.1f} ms per second of run at {SCENE_RATE_HZ:g} Hz, "
          f"{100 * scene_ms / frames_ms:.1f} % of recording the FD profile's frames "
          f"({frames_ms:.0f} ms/s); the truth they read, {truth_us:.0f} us per record, "
          "is in every emulator's log anyway")  # fmt: skip
    scene_total_ms = (fd_rate / scene_rate - fd_rate / rec_rate) * 1000
    print(f"  the 3D channels in all, per second of the FD profile at {profile.rate_hz:g} Hz: "
          f"{scene_total_ms:.0f} ms ({frames_ms:.0f} -> {fd_rate / scene_rate * 1000:.0f} ms "
          "of recording)")  # fmt: skip
    print(f"frames recorded: {recorded} of {n}; read back: {len(contents.frames)}")
    print(f"replay-decode (verified read + DBC decode):   {dec_rate:>10,.0f} frames/s")
    print(f"FD profile at {profile.rate_hz:g} Hz:  {fd_rate:>10,.0f} frames/s "
          f"({FRAMES_PER_CYCLE} per cycle + {HEARTBEATS_PER_S} heartbeats/s)")  # fmt: skip
    print(f"with the 3D channels / FD frame rate: {scene_rate / fd_rate:.1f}x "
          f"(target >= {TARGET_RATIO:g}x); "
          f"with the truth too: {all_rate / fd_rate:.1f}x")  # fmt: skip
    print(f"recording / FD frame rate: {rec_rate / fd_rate:.1f}x (target >= {TARGET_RATIO:g}x); "
          f"replay-decode / FD frame rate: {dec_rate / fd_rate:.1f}x")  # fmt: skip


if __name__ == "__main__":
    main()
