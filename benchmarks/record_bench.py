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
"""

from __future__ import annotations

import json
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
REPEATS = 3
FRAMES_PER_CYCLE = 13  # SYNC_FD + 6 FEEDBACK_FD + 6 UNIT
HEARTBEATS_PER_S = 6 * 10  # six drives at 10 Hz
TARGET_RATIO = 3.0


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

        def record(out: Path, scene: bool) -> tuple[float, McapRecorder]:
            t0 = time.perf_counter()
            with McapRecorder(out, dbc_text=Path(protocol.source).read_text()) as recorder:
                if scene:  # the 3D channels, sampled from the truth at each SYNC
                    FoxgloveScene(params).attach(recorder)
                tap = FrameRecorder(recorder, protocol, "bench")
                k = 0
                for _, msg in frames:
                    tap(msg, "rx")
                    if scene and msg.arbitration_id == sync_id and k < len(truth):
                        record_truth(recorder, msg.timestamp, truth[k])
                        k += 1
            return time.perf_counter() - t0, recorder

        record_s, scene_s = [], []
        for i in range(REPEATS):
            out = Path(tmp) / f"rec{i}.mcap"
            seconds, recorder = record(out, scene=False)
            record_s.append(seconds)
            recorded = recorder.frames_recorded.get("bench", 0)
            seconds, scene_recorder = record(Path(tmp) / f"scene{i}.mcap", scene=True)
            scene_s.append(seconds)
        size = out.stat().st_size
        scene_size = (Path(tmp) / f"scene{REPEATS - 1}.mcap").stat().st_size

        decode_s = []
        for _ in range(REPEATS):
            decoder = protocol.decoder()
            t0 = time.perf_counter()
            contents = read_log(out)
            for _, msg in contents.frames:
                decoder.decode(msg)
            decode_s.append(time.perf_counter() - t0)

    rec_rate = n / min(record_s)
    dec_rate = n / min(decode_s)
    print(f"recording (raw + all signals decoded, zstd):  {rec_rate:>10,.0f} frames/s "
          f"({size / n:.0f} bytes/frame in the file)")  # fmt: skip
    scene_rate = n / min(scene_s)
    print(f"  with the 3D channels (/tf, /scene at {SCENE_RATE_HZ:g} Hz + truth):"
          f"{scene_rate:>10,.0f} frames/s ({scene_size / n:.0f} bytes/frame; "
          f"{scene_recorder.scene.samples} scene samples)")  # fmt: skip
    print(f"frames recorded: {recorded} of {n}; read back: {len(contents.frames)}")
    print(f"replay-decode (verified read + DBC decode):   {dec_rate:>10,.0f} frames/s")
    print(f"FD profile at {profile.rate_hz:g} Hz:  {fd_rate:>10,.0f} frames/s "
          f"({FRAMES_PER_CYCLE} per cycle + {HEARTBEATS_PER_S} heartbeats/s)")  # fmt: skip
    print(f"with the 3D channels / FD frame rate: {scene_rate / fd_rate:.1f}x "
          f"(target >= {TARGET_RATIO:g}x)")  # fmt: skip
    print(f"recording / FD frame rate: {rec_rate / fd_rate:.1f}x (target >= {TARGET_RATIO:g}x); "
          f"replay-decode / FD frame rate: {dec_rate / fd_rate:.1f}x")  # fmt: skip


if __name__ == "__main__":
    main()
