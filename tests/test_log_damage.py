"""Damaged logs through every ``hil replay`` action (issue 12, logs).

A battery of damages built from a freshly recorded small log: each gives exit status 1 and one
line on stderr with the byte offset (where the test damaged it), the region and what was read,
and every action works on exactly the frames of the whole chunks before the damage, in order;
or, where every frame is provably intact (bytes after the end of the file), a warning and exit
status 0 with every frame. A file that is not MCAP is called that.
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from hil.cli import EXIT_OK, EXIT_PROBLEM, main
from hil.logs.replay import read_log
from hil.runs.lockstep import LoopConfig, run_lockstep
from tests import mcap_files as mf


@dataclass(frozen=True)
class Fresh:
    path: Path
    data: bytes
    records: list[mf.Record]
    frames: list[tuple[object, ...]]  # frame keys, in file order
    per_chunk: list[int]  # raw frames in each chunk


def key(msg: can.Message) -> tuple[object, ...]:
    return (msg.arbitration_id, msg.is_fd, msg.bitrate_switch, bytes(msg.data), msg.timestamp)


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> Fresh:
    path = tmp_path_factory.mktemp("fresh") / "run.mcap"
    run_lockstep(LoopConfig(duration_s=0.05, record_path=path))
    contents = read_log(path)
    assert contents.error is None and contents.warnings == []
    data = path.read_bytes()
    per_chunk = mf.frames_per_chunk(path)
    assert sum(per_chunk) == len(contents.frames) > 0 and len(per_chunk) > 10
    frames = [key(m) for _, m in contents.frames]
    return Fresh(path, data, mf.walk(data), frames, per_chunk)


@dataclass(frozen=True)
class Damage:
    data: bytes
    offset: int  # where the reader must report it
    chunks_before: int | None  # whole chunks before it (None: all of them)
    words: tuple[str, ...]  # in the line: the region and what was read


def _middle(fresh: Fresh) -> int:
    return len(fresh.per_chunk) // 2  # 0-based index of the chunk damaged


def chunk_opcode_unknown(f: Fresh) -> Damage:
    k = _middle(f)
    chunk = mf.of(f.records, mf.CHUNK)[k]
    data = bytearray(f.data)
    data[chunk.offset] = 0x46
    return Damage(bytes(data), chunk.offset, k, ("the data section", "opcode 0x46"))


def chunk_opcode_metadata(f: Fresh) -> Damage:
    """A known opcode in the wrong place: the chunk's body read as a metadata record."""
    k = _middle(f)
    chunk = mf.of(f.records, mf.CHUNK)[k]
    data = bytearray(f.data)
    data[chunk.offset] = mf.METADATA
    return Damage(bytes(data), chunk.offset, k, ("Metadata (0x0C)",))


def chunk_length_field(f: Fresh) -> Damage:
    k = _middle(f)
    chunk = mf.of(f.records, mf.CHUNK)[k]
    data = bytearray(f.data)
    length = struct.unpack_from("<Q", data, chunk.offset + 1)[0]
    struct.pack_into("<Q", data, chunk.offset + 1, length + 37)
    return Damage(bytes(data), chunk.offset, k, ("chunk", "Chunk (0x06)"))


def chunks_swapped(f: Fresh) -> Damage:
    k = _middle(f)
    blocks = mf.chunk_blocks(f.records)
    (a0, a1), (b0, b1) = blocks[k], blocks[k + 1]
    assert a1 == b0
    data = f.data[:a0] + f.data[b0:b1] + f.data[a0:a1] + f.data[b1:]
    return Damage(data, a0, k, (f"chunk {k + 1}", "sequence number"))


def chunk_removed(f: Fresh) -> Damage:
    """A chunk and its indexes cut out: the next chunk's first message shows the gap."""
    k = _middle(f)
    a0, a1 = mf.chunk_blocks(f.records)[k]
    return Damage(f.data[:a0] + f.data[a1:], a0, k, ("messages missing",))


def chunk_data_flipped(f: Fresh) -> Damage:
    k = _middle(f)
    chunk = mf.of(f.records, mf.CHUNK)[k]
    return Damage(mf.flip(f.data, chunk.end - 30, 0x10), chunk.offset, k, (f"chunk {k + 1}",))


def truncated_in_a_chunk(f: Fresh) -> Damage:
    k = _middle(f)
    chunk = mf.of(f.records, mf.CHUNK)[k]
    cut = (chunk.offset + chunk.end) // 2
    return Damage(f.data[:cut], chunk.offset, k, ("truncated", "Chunk (0x06)"))


def truncated_after_a_chunk(f: Fresh) -> Damage:
    """Cut between records (a crash after a chunk's indexes): the DataEnd is missing."""
    k = _middle(f)
    _, end = mf.chunk_blocks(f.records)[k]
    return Damage(f.data[:end], end, k + 1, ("truncated", "DataEnd"))


def truncated_in_the_summary(f: Fresh) -> Damage:
    stats = mf.of(f.records, mf.STATISTICS)[0]
    return Damage(f.data[: stats.offset + 20], stats.offset, None, ("summary", "truncated"))


def truncated_in_the_closing_magic(f: Fresh) -> Damage:
    footer = mf.of(f.records, mf.FOOTER)[0]
    return Damage(f.data[:-3], footer.end, None, ("closing magic", "truncated"))


def metadata_flipped(f: Fresh) -> Damage:
    """A byte of the DBC text: only the data-section CRC (DataEnd) sees it."""
    dbc = max(mf.of(f.records, mf.METADATA), key=lambda r: r.end - r.offset)
    data_end = mf.of(f.records, mf.DATA_END)[0]
    data = mf.flip(f.data, (dbc.offset + dbc.end) // 2, 0x02)
    return Damage(data, data_end.offset, None, ("the data section", "data-section CRC"))


def message_index_flipped(f: Fresh) -> Damage:
    k = _middle(f)
    chunk = mf.of(f.records, mf.CHUNK)[k]
    index = next(r for r in f.records if r.opcode == mf.MESSAGE_INDEX and r.offset > chunk.offset)
    data = mf.flip(f.data, index.end - 8)  # an offset entry
    return Damage(data, index.offset, k + 1, (f"message index of chunk {k + 1}",))


def statistics_flipped(f: Fresh) -> Damage:
    stats = mf.of(f.records, mf.STATISTICS)[0]
    return Damage(mf.flip(f.data, stats.body), stats.offset, None, ("Statistics", "recorded"))


def chunk_index_flipped(f: Fresh) -> Damage:
    index = mf.of(f.records, mf.CHUNK_INDEX)[3]
    data = mf.flip(f.data, index.body + 16)  # its chunk's offset
    return Damage(data, index.offset, None, ("chunk index of chunk 4", "chunk_start_offset"))


def metadata_index_flipped(f: Fresh) -> Damage:
    index = mf.of(f.records, mf.METADATA_INDEX)[1]
    return Damage(mf.flip(f.data, index.body), index.offset, None, ("metadata index 2",))


def summary_offset_flipped(f: Fresh) -> Damage:
    first = mf.of(f.records, mf.SUMMARY_OFFSET)[0]
    data = mf.flip(f.data, first.body + 1)  # its group's start
    return Damage(data, first.offset, None, ("summary offsets",))


def footer_offset_flipped(f: Fresh) -> Damage:
    footer = mf.of(f.records, mf.FOOTER)[0]
    return Damage(
        mf.flip(f.data, footer.body), footer.offset, None, ("the footer", "summary start")
    )


def footer_crc_flipped(f: Fresh) -> Damage:
    footer = mf.of(f.records, mf.FOOTER)[0]
    data = mf.flip(f.data, footer.body + 17)
    return Damage(data, footer.offset, None, ("the footer", "summary CRC"))


def closing_magic_flipped(f: Fresh) -> Damage:
    footer = mf.of(f.records, mf.FOOTER)[0]
    return Damage(mf.flip(f.data, len(f.data) - 2), footer.end, None, ("closing magic",))


DAMAGES: dict[str, Callable[[Fresh], Damage]] = {
    fn.__name__: fn
    for fn in (
        chunk_opcode_unknown,
        chunk_opcode_metadata,
        chunk_length_field,
        chunks_swapped,
        chunk_removed,
        chunk_data_flipped,
        truncated_in_a_chunk,
        truncated_after_a_chunk,
        truncated_in_the_summary,
        truncated_in_the_closing_magic,
        metadata_flipped,
        message_index_flipped,
        statistics_flipped,
        chunk_index_flipped,
        metadata_index_flipped,
        summary_offset_flipped,
        footer_offset_flipped,
        footer_crc_flipped,
        closing_magic_flipped,
    )
}


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    status = main(args)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _one_line(err: str) -> str:
    assert err.endswith("\n") and err.count("\n") == 1, err
    return err.strip()


@pytest.mark.parametrize("name", list(DAMAGES))
def test_damaged_log_is_read_to_its_first_damage(fresh: Fresh, name: str, tmp_path: Path) -> None:
    damage = DAMAGES[name](fresh)
    assert damage.data != fresh.data
    path = tmp_path / "bad.mcap"
    path.write_bytes(damage.data)
    contents = read_log(path)
    error = contents.error
    assert error is not None, name
    assert error.offset == damage.offset, str(error)
    n = (
        len(fresh.frames)
        if damage.chunks_before is None
        else sum(fresh.per_chunk[: damage.chunks_before])
    )
    assert [key(m) for _, m in contents.frames] == fresh.frames[:n]  # a prefix, in order
    assert error.frames == n
    text = str(error)
    assert f"is damaged at byte {damage.offset} of {len(damage.data)}, in " in text
    assert f"; {n} frames read and verified before it" in text
    for word in damage.words:
        assert word in text, (word, text)


@pytest.mark.parametrize("name", list(DAMAGES))
def test_every_replay_action_on_a_damaged_log_exits_1_with_one_line(
    fresh: Fresh, name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    damage = DAMAGES[name](fresh)
    path = tmp_path / "bad.mcap"
    path.write_bytes(damage.data)
    n = (
        len(fresh.frames)
        if damage.chunks_before is None
        else sum(fresh.per_chunk[: damage.chunks_before])
    )
    where = f"hil replay: error: log '{path}' is damaged at byte {damage.offset} of "
    # reading alone, and replay against the controller
    for extra in ([], ["--against-controller"]):
        status, _, err = _run(["replay", str(path), *extra], capsys)
        assert status == EXIT_PROBLEM, (extra, err)
        assert _one_line(err).startswith(where), err
    # export: exactly the frames before the damage, in order (no file when there are none)
    out = tmp_path / "bad.log"
    status, _, err = _run(["replay", str(path), "--export", str(out)], capsys)
    assert status == EXIT_PROBLEM and _one_line(err).startswith(where)
    exported = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out))] if n else []
    assert exported == [(k[0], k[3]) for k in fresh.frames[:n]]
    assert out.exists() == (n > 0)
    # onto a bus: the same frames, in order
    channel = f"damage-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel, fd=True) as rx:
        status, _, err = _run(
            ["replay", str(path), "--onto-bus", "--interface", "virtual", "--channel", channel,
             "--as-fast-as-possible"],
            capsys,
        )  # fmt: skip
        sent = []
        while (msg := rx.recv(timeout=0)) is not None:
            sent.append((msg.arbitration_id, bytes(msg.data)))
    assert status == EXIT_PROBLEM and _one_line(err).startswith(where)
    assert sent == [(k[0], k[3]) for k in fresh.frames[:n]]


def test_bytes_after_the_end_warn_and_every_frame_goes_on(
    fresh: Fresh, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "appended.mcap"
    path.write_bytes(fresh.data + b"trailing garbage\x00\x01")
    contents = read_log(path)
    assert contents.error is None and [key(m) for _, m in contents.frames] == fresh.frames
    at = len(fresh.data)
    for extra in ([], ["--against-controller"]):
        status, _, err = _run(["replay", str(path), *extra], capsys)
        assert status == EXIT_OK
        line = _one_line(err)
        assert line.startswith(
            f"warning: log '{path}': 18 bytes after the closing magic at byte {at}"
        )
    out = tmp_path / "appended.log"
    status, _, err = _run(["replay", str(path), "--export", str(out)], capsys)
    assert status == EXIT_OK and "after the closing magic" in _one_line(err)
    exported = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out))]
    assert exported == [(k[0], k[3]) for k in fresh.frames]


@pytest.mark.parametrize(
    ("content", "what"),
    [
        (b"", "the file is empty (0 bytes)"),
        (b"(1700000000.000100) can0 1A0##30300\n", "it begins with b'(1700000'"),
        (b"PK\x03\x04" + bytes(100), "it begins with b'PK\\x03\\x04"),
        (b"\x89MCAP", "the file ends after 5 bytes of the magic"),
    ],
)
def test_a_file_that_is_not_mcap_is_called_that(
    content: bytes, what: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    out = tmp_path / "x.log"
    for extra in ([], ["--against-controller"], ["--export", str(out)]):
        status, stdout, err = _run(["replay", str(path), *extra], capsys)
        assert status == EXIT_PROBLEM
        line = _one_line(err)
        assert what in line, line
        if len(content) != 5:  # a cut magic is an MCAP file's start: damaged, not foreign
            assert line.startswith(f"hil replay: error: log '{path}' is not an MCAP file (")
            assert "--import" in line
        assert stdout == ""  # nothing was read: no action ran
    assert not out.exists()


# --- import of python-can logs ---------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(fresh: Fresh, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("exported")
    paths = {}
    for suffix in (".log", ".blf", ".csv"):
        paths[suffix] = out / f"run{suffix}"
        assert main(["replay", str(fresh.path), "--export", str(paths[suffix])]) == EXIT_OK
    return paths


def _cut(path: Path, tmp_path: Path) -> Path:
    data = path.read_bytes()
    bad = tmp_path / f"cut{path.suffix}"
    bad.write_bytes(data[: len(data) // 2 + 3])  # mid-line, mid-container
    return bad


def _garbage(path: Path, tmp_path: Path) -> Path:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 12] = b"\xff\xfegarbage\x00#"
    bad = tmp_path / f"garbage{path.suffix}"
    bad.write_bytes(bytes(data))
    return bad


@pytest.mark.parametrize(
    ("suffix", "damage"),
    [(".log", _garbage), (".csv", _cut), (".csv", _garbage), (".blf", _cut), (".blf", _garbage)],
)
def test_import_of_a_damaged_python_can_log_exits_1_with_one_line(
    fresh: Fresh,
    exported: dict[str, Path],
    suffix: str,
    damage: Callable[[Path, Path], Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad = damage(exported[suffix], tmp_path)
    out = tmp_path / "imported.mcap"
    status, _, err = _run(["replay", str(bad), "--import", str(out)], capsys)
    assert status == EXIT_PROBLEM
    line = _one_line(err)
    assert line.startswith(f"hil replay: error: log '{bad}' is damaged"), line
    # what was imported is a prefix of the frames, in order, and the line says how many
    got = read_log(out)
    assert got.error is None
    n = len(got.frames)
    assert n < len(fresh.frames)
    assert [(m.arbitration_id, bytes(m.data)) for _, m in got.frames] == [
        (k[0], k[3]) for k in fresh.frames[:n]
    ]
    assert f"the {n} frames" in line
