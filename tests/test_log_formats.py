"""MF4 and TRC (:mod:`hil.logs.mf4_trc`) beside python-can's other formats: every kind of frame
(classical, extended, FD with and without BRS and ESI, remote, empty, error) survives a round
trip through the format and ``hil replay --import`` with its flags, data and time (ESI up to the
MCAP, whose frame record has no ESI); what a format cannot hold is counted and said.
The committed log's round trip is in ``tests/test_replay.py``."""

from __future__ import annotations

from pathlib import Path

import can
import can.io.mf4
import pytest

from hil.cli import EXIT_OK, EXIT_USAGE, main
from hil.logs.log_formats import export_log
from hil.logs.log_read import read_log

LOG = Path(__file__).parent / "data" / "demo-fafs-0.2s.mcap"
T0 = 1700000000.000123  # a rig's wall clock


def every_kind() -> list[can.Message]:
    def frame(i: int, **kwargs: object) -> can.Message:
        return can.Message(timestamp=T0 + i * 0.0011, channel="can0", **kwargs)  # type: ignore[arg-type]

    return [
        frame(0, arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"),
        frame(1, arbitration_id=0x1ABCDE12, is_extended_id=True, data=b"\xff" * 8),
        frame(2, arbitration_id=0x124, is_extended_id=False, is_fd=True, data=bytes(range(12))),
        frame(3, arbitration_id=0x125, is_extended_id=False, is_fd=True, bitrate_switch=True,
              data=bytes(range(64))),
        frame(4, arbitration_id=0x126, is_extended_id=False, is_fd=True, bitrate_switch=True,
              error_state_indicator=True, data=bytes(range(20))),
        frame(5, arbitration_id=0x127, is_extended_id=False, is_fd=True,
              error_state_indicator=True, data=bytes(range(8))),
        frame(6, arbitration_id=0x128, is_extended_id=False, is_remote_frame=True, dlc=4),
        frame(7, arbitration_id=0x1ABCDE13, is_extended_id=True, is_remote_frame=True, dlc=2),
        frame(8, arbitration_id=0x129, is_extended_id=False, data=b""),
        frame(9, arbitration_id=0, is_error_frame=True, dlc=0),
    ]  # fmt: skip


def key(msg: can.Message) -> tuple[object, ...]:
    return (
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.dlc if msg.is_remote_frame else len(msg.data),
        bytes(msg.data),
    )


RESOLUTION_S = {".mf4": 1e-6, ".trc": 1.2e-6, ".asc": 1e-3, ".blf": 1e-6}
"""Of epoch times: mf4: float64 seconds from a start in whole us; trc: see tests/test_replay.py;
asc: its start is written to the millisecond; blf: python-can's (us here)."""


@pytest.mark.parametrize("suffix", [".mf4", ".trc", ".asc", ".blf"])
def test_every_kind_of_frame_round_trips(
    tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = every_kind()
    path = tmp_path / f"rig{suffix}"
    written = export_log([("can0", m) for m in frames], path)
    kept = [m for m in frames if not (suffix == ".trc" and m.is_error_frame)]
    assert written == len(kept)  # TRC: the error frame is left out, and counted
    assert main(["replay", str(path), "--import", str(tmp_path / "back.mcap")]) == EXIT_OK
    assert f"imported {len(kept)} frames" in capsys.readouterr().out
    back = [m for _, m in read_log(tmp_path / "back.mcap").frames]
    # the MCAP frame record has no ESI flag (hil.logs.record): the format's reader shows it
    assert [key(m)[:4] + key(m)[5:] for m in back] == [key(m)[:4] + key(m)[5:] for m in kept]
    assert [key(m) for m in can.LogReader(str(path))] == [key(m) for m in kept]
    for a, b in zip(kept, back, strict=True):
        assert abs(a.timestamp - b.timestamp) <= RESOLUTION_S[suffix]


def test_trc_times_count_from_the_first_frame_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An error frame first: left out, and the times of the rest count from the first
    frame written (python-can's own writer counts them from the frame it skipped)."""
    frames = every_kind()
    source = tmp_path / "rig.log"
    error = can.Message(timestamp=T0 - 0.5, is_error_frame=True, channel="can0")
    export_log([("can0", m) for m in [error, *frames[:3]]], source)  # candump keeps it
    mcap = tmp_path / "rig.mcap"
    assert main(["replay", str(source), "--import", str(mcap)]) == EXIT_OK
    out = tmp_path / "rig.trc"
    assert main(["replay", str(mcap), "--export", str(out)]) == EXIT_OK
    assert "exported 3 frames" in capsys.readouterr().out.splitlines()[-1]
    back = list(can.LogReader(str(out)))
    assert [m.timestamp for m in back] == pytest.approx(
        [m.timestamp for m in frames[:3]], abs=1.2e-6
    )
    text = out.read_text()
    assert ";$FILEVERSION=2.1" in text and " FD " in text  # the FD frame, as its type


def test_trc_export_line_counts_the_error_frames(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = every_kind()
    source = tmp_path / "rig.log"
    export_log([("can0", m) for m in frames], source)
    mcap = tmp_path / "rig.mcap"
    assert main(["replay", str(source), "--import", str(mcap)]) == EXIT_OK
    assert main(["replay", str(mcap), "--export", str(tmp_path / "rig.trc")]) == EXIT_OK
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith(f"exported {len(frames) - 1} frames to ")
    assert last.endswith("(1 error frames left out: TRC has none python-can reads)")


def test_mf4_measurement_starts_at_the_first_frame(tmp_path: Path) -> None:
    """python-can's writer starts it when the file is opened: a lock-step log (times from 0)
    would lie ~1.7e9 s before it. Here it starts at the log's first frame."""
    import asammdf

    out = tmp_path / "run.mf4"
    assert main(["replay", str(LOG), "--export", str(out)]) == EXIT_OK
    first = read_log(LOG).frames[0][1].timestamp
    mdf = asammdf.MDF(str(out))
    try:
        start = mdf.header.start_time.timestamp()
    finally:
        mdf.close()
    assert 0 <= first - start < 1e-6


@pytest.mark.parametrize("direction", ["export", "import"])
def test_mf4_without_asammdf_is_one_line_exit_2(
    tmp_path: Path,
    direction: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(can.io.mf4, "asammdf", None)
    mf4 = tmp_path / "run.mf4"
    argv = (
        ["replay", str(LOG), "--export", str(mf4)]
        if direction == "export"
        else ["replay", str(mf4), "--import", str(tmp_path / "back.mcap")]
    )
    assert main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "MF4 needs the asammdf package, which is not installed" in err
    assert "pip install 'stewart-hil[mf4]'" in err and len(err.splitlines()) == 1
    assert not mf4.exists() and not (tmp_path / "back.mcap").exists()
