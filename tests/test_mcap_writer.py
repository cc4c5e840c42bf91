"""The recording's fast paths write what the stock code writes, byte for byte.

* :class:`hil.logs.mcap_writer.ChunkWriter` against mcap's own :class:`mcap.writer.Writer`:
  the same schemas, channels, metadata and messages (several channels, log times out of
  order, messages of every size, across many chunk boundaries) give the same file.
* :func:`hil.logs.record.frame_json` and :func:`hil.logs.record.signals_json` against
  ``json.dumps`` of the records they stand for, including the values they hand to
  ``json.dumps`` (NaN, ints, bools, odd names).
"""

from __future__ import annotations

import io
import json
import math
import random

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from hil.logs.mcap_writer import ChunkWriter
from hil.logs.record import frame_json, frame_record, signals_json, signals_template


def _write(cls: type[Writer], seed: int, chunk_size: int, compression: CompressionType) -> bytes:
    rng = random.Random(seed)
    out = io.BytesIO()
    w = cls(
        out,
        chunk_size=chunk_size,
        compression=compression,
        enable_crcs=True,
        enable_data_crcs=True,
    )
    w.start(profile="", library="test")
    w.add_metadata("run", {"seed": str(seed)})
    channels = []
    for k in range(4):
        sid = w.register_schema(name=f"s{k}", encoding="jsonschema", data=b"{}")
        channels.append(w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid))
    t = 1_000_000_000
    seq = dict.fromkeys(channels, 0)
    for i in range(3000):
        cid = rng.choice(channels)
        t += rng.randint(-2000, 100_000)  # out of order now and then
        data = bytes(rng.getrandbits(8) for _ in range(rng.choice((0, 1, 8, 64, 300, 5000))))
        w.add_message(cid, log_time=t, data=data, publish_time=t + i, sequence=seq[cid])
        seq[cid] += 1
        if i == 1500:
            late = w.register_channel(topic="/late", message_encoding="json", schema_id=0)
            channels.append(late)
            seq[late] = 0
    w.finish()
    return out.getvalue()


@pytest.mark.parametrize("chunk_size", [512, 16 * 1024, 1 << 20])
@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_chunk_writer_writes_the_stock_writers_bytes(
    chunk_size: int, compression: CompressionType
) -> None:
    stock = _write(Writer, 7, chunk_size, compression)
    fast = _write(ChunkWriter, 7, chunk_size, compression)
    assert len(fast) == len(stock)
    assert fast == stock


def test_chunk_writer_takes_its_fast_path_with_the_installed_mcap() -> None:
    """If an mcap release renames the writer's private state, the fallback keeps the bytes
    right (the test above) and this one says the fast path is gone."""
    assert ChunkWriter(io.BytesIO()).fast is True
    assert ChunkWriter(io.BytesIO(), use_chunking=False).fast is False


def test_unchunked_chunk_writer_falls_back_to_the_stock_bytes() -> None:
    def write(cls: type[Writer]) -> bytes:
        out = io.BytesIO()
        w = cls(out, use_chunking=False)
        w.start()
        cid = w.register_channel(topic="/a", message_encoding="json", schema_id=0)
        for i in range(50):
            w.add_message(cid, log_time=i, data=b"x" * i, publish_time=i, sequence=i)
        w.finish()
        return out.getvalue()

    assert write(ChunkWriter) == write(Writer)


_floats = st.floats(allow_nan=True, allow_infinity=True)
_stamps = st.one_of(_floats, st.integers(0, 2**40))


@settings(max_examples=300, deadline=None)
@given(
    stamp=_stamps,
    override=st.one_of(st.none(), _stamps),
    fid=st.integers(0, 0x1FFFFFFF),
    flags=st.tuples(*[st.booleans()] * 5),
    data=st.binary(max_size=64),
    cycle=st.integers(-1, 2**31),
    direction=st.sampled_from([None, "rx", "tx", 'odd"dir']),
)
def test_frame_json_is_json_dumps_of_the_frame_record(
    stamp: float,
    override: float | None,
    fid: int,
    flags: tuple[bool, ...],
    data: bytes,
    cycle: int,
    direction: str | None,
) -> None:
    ext, fd, brs, err, rtr = flags
    msg = can.Message(
        timestamp=stamp,
        arbitration_id=fid,
        is_extended_id=ext,
        is_fd=fd,
        bitrate_switch=brs,
        is_error_frame=err,
        is_remote_frame=rtr and not fd,
        data=data,
        check=False,
    )
    record = frame_record(msg, cycle, timestamp=override)
    if direction is not None:
        record["dir"] = direction
    want = json.dumps(record).encode()
    assert frame_json(msg, cycle, timestamp=override, direction=direction) == want


_names = st.text(min_size=1, max_size=12)
_values = st.one_of(_floats, st.integers(-(2**53), 2**53), st.booleans())


@settings(max_examples=300, deadline=None)
@given(
    names=st.lists(_names, min_size=0, max_size=10, unique=True),
    values=st.lists(_values, min_size=10, max_size=10),
    log_time=_stamps,
    reorder=st.booleans(),
)
def test_signals_json_is_json_dumps_of_the_record(
    names: list[str], values: list[object], log_time: float, reorder: bool
) -> None:
    signals = dict(zip(names, values, strict=False))
    template = signals_template(signals)
    if reorder:  # a record whose names are not the template's: json.dumps writes it
        signals = dict(reversed(list(signals.items())))
    want = json.dumps({"log_time_s": log_time, **signals}).encode()
    assert signals_json(template, log_time, signals) == want  # type: ignore[arg-type]


def test_signals_json_of_numpy_floats_and_dbc_names() -> None:
    """np.float64 is a float: json writes it as one, so does the template (not as
    ``np.float64(...)``); names with ``%`` or quotes are quoted as json quotes them."""
    signals = {"position_m": np.float64(0.1), "a%sb": 1.5, 'q"': -0.0, "x": 1e-300}
    template = signals_template(signals)
    got = signals_json(template, 12.25, signals)  # type: ignore[arg-type]
    assert got == json.dumps({"log_time_s": 12.25, **signals}).encode()
    assert json.loads(got)["position_m"] == 0.1
    nan = dict(signals, x=math.nan)
    assert signals_json(template, 12.25, nan) == json.dumps({"log_time_s": 12.25, **nan}).encode()
