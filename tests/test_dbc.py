"""The DBC file: loads strictly in cantools, CANopen ids, E2E shape, comments, units, ranges."""

import re
from pathlib import Path

import cantools
import cantools.database.can as cdb
import pytest

from hil.errors import ProtocolError
from hil.protocol.codec import Protocol, default_dbc_path

LEGS = range(1, 7)
E2E_MESSAGES = ("SYNC", "SYNC_FD", "FEEDBACK", "FEEDBACK_FD", "EXCHANGE", "COMMAND", "UNIT")


@pytest.fixture(scope="module")
def db() -> cdb.Database:
    database = cantools.database.load_file(str(default_dbc_path()), strict=True)
    assert isinstance(database, cdb.Database)
    return database


def attributes(message: cdb.Message) -> dict[str, object]:
    assert message.dbc is not None
    return {name: attr.value for name, attr in message.dbc.attributes.items()}


def node_id(db: cdb.Database, node: str) -> int:
    (found,) = [n for n in db.nodes if n.name == node]
    return int(found.dbc.attributes["CANopenNodeId"].value)


def test_nodes(db: cdb.Database) -> None:
    names = {node.name for node in db.nodes}
    assert names == {"CONTROLLER"} | {f"LEG_UNIT_{i}" for i in LEGS} | {f"DRIVE_{i}" for i in LEGS}
    for node in db.nodes:
        assert node.comment, f"node {node.name} has no comment"
    assert [node_id(db, f"DRIVE_{i}") for i in LEGS] == list(LEGS)
    assert node_id(db, "CONTROLLER") == 0x20
    assert [node_id(db, f"LEG_UNIT_{i}") for i in LEGS] == [0x20 + i for i in LEGS]


@pytest.mark.parametrize(
    ("pattern", "cob_base", "sender", "length", "is_fd"),
    [
        ("FEEDBACK_{i}", 0x180, "DRIVE_{i}", 8, False),  # TPDO1 of the drive
        ("COMMAND_{i}", 0x200, "DRIVE_{i}", 6, False),  # RPDO1 of the drive
        ("FEEDBACK_FD_{i}", 0x280, "DRIVE_{i}", 8, True),  # TPDO2 of the drive
        ("UNIT_{i}", 0x300, "DRIVE_{i}", 12, True),  # RPDO2 of the drive
        ("HEARTBEAT_{i}", 0x700, "DRIVE_{i}", 1, False),
        ("EXCHANGE_{i}", 0x180, "LEG_UNIT_{i}", 8, False),  # TPDO1 of node 0x20+i
    ],
)
def test_canopen_ids_follow_the_node_ids(
    db: cdb.Database, pattern: str, cob_base: int, sender: str, length: int, is_fd: bool
) -> None:
    for i in LEGS:
        message = db.get_message_by_name(pattern.format(i=i))
        assert message.frame_id == cob_base + node_id(db, sender.format(i=i))
        assert message.length == length
        assert message.is_fd is is_fd
        assert not message.is_extended_frame


def test_sync_messages(db: cdb.Database) -> None:
    sync = db.get_message_by_name("SYNC")
    assert (sync.frame_id, sync.is_fd, sync.senders) == (0x080, False, ["CONTROLLER"])
    sync_fd = db.get_message_by_name("SYNC_FD")
    assert sync_fd.is_fd
    assert sync_fd.frame_id == 0x180 + node_id(db, "CONTROLLER")  # TPDO1 of node 0x20
    fd_ids = [m.frame_id for m in db.messages if m.is_fd]
    assert sync_fd.frame_id == min(fd_ids)  # wins arbitration among the FD profile's frames
    for message in (sync, sync_fd):
        counter = message.get_signal_by_name("cycle_counter")
        assert (counter.start, counter.length, counter.minimum, counter.maximum) == (16, 8, 1, 240)


def test_senders_and_receivers(db: cdb.Database) -> None:
    for i in LEGS:
        prev, nxt = (i - 2) % 6 + 1, i % 6 + 1
        neighbours = {f"LEG_UNIT_{prev}", f"LEG_UNIT_{nxt}"}
        assert db.get_message_by_name(f"FEEDBACK_{i}").senders == [f"DRIVE_{i}"]
        assert db.get_message_by_name(f"COMMAND_{i}").receivers == {f"DRIVE_{i}"}
        assert db.get_message_by_name(f"EXCHANGE_{i}").receivers == neighbours
        assert db.get_message_by_name(f"UNIT_{i}").receivers == neighbours | {f"DRIVE_{i}"}
        assert db.get_message_by_name(f"UNIT_{i}").senders == [f"LEG_UNIT_{i}"]


def test_every_message_and_signal_is_commented_and_scaled_signals_have_units(
    db: cdb.Database,
) -> None:
    for message in db.messages:
        assert message.comment and len(message.comment) > 40, message.name
        for sig in message.signals:
            assert sig.comment and len(sig.comment) > 40, f"{message.name}.{sig.name}"
            assert sig.minimum is not None and sig.maximum is not None
            assert sig.byte_order == "little_endian"
            if sig.scale != 1 or sig.offset != 0:
                assert sig.unit, f"{message.name}.{sig.name} is scaled but has no unit"
                # the comment justifies the resolution and the range
                assert "Resolution" in sig.comment and "Range" in sig.comment


def test_e2e_signals_and_data_ids(db: cdb.Database) -> None:
    names = [m.name for m in db.messages if re.sub(r"_\d$", "", m.name) in E2E_MESSAGES]
    assert len(names) == 2 + 5 * 6
    data_ids = set()
    for name in names:
        message = db.get_message_by_name(name)
        crc = message.get_signal_by_name("crc")
        counter = message.get_signal_by_name("alive_counter")
        assert (crc.start, crc.length, crc.is_signed) == (0, 8, False)
        assert (counter.start, counter.length, counter.minimum, counter.maximum) == (8, 4, 0, 15)
        data_id = attributes(message)["E2EDataId"]
        assert data_id == 0x1000 + message.frame_id  # the documented tie to the identifier
        data_ids.add(data_id)
    assert len(data_ids) == len(names)
    for i in LEGS:
        heartbeat = db.get_message_by_name(f"HEARTBEAT_{i}")
        assert "E2EDataId" not in attributes(heartbeat)
        assert [s.name for s in heartbeat.signals] == ["state"]


def test_fd_messages_switch_bit_rate(db: cdb.Database) -> None:
    for message in db.messages:
        if message.is_fd:
            assert attributes(message)["CANFD_BRS"] == 1
            assert message.length in (*range(9), 12, 16, 20, 24, 32, 48, 64)


@pytest.mark.parametrize(
    ("signal", "scale", "minimum", "maximum", "unit"),
    [
        ("position_m", 1e-6, 2.0, 6.0, "m"),
        ("velocity_m_s", 1e-5, -4.0, 4.0, "m/s"),
        ("force_n", 0.01, -60000.0, 60000.0, "N"),
        ("c_dq", 1e-7, -0.5, 0.5, "c*m"),
        ("c_dq_rate", 1e-6, -5.0, 5.0, "c*m/s"),
    ],
)
def test_physical_signals(
    db: cdb.Database, signal: str, scale: float, minimum: float, maximum: float, unit: str
) -> None:
    found = [s for m in db.messages for s in m.signals if s.name == signal]
    assert found
    for sig in found:
        assert sig.scale == pytest.approx(scale, rel=1e-12)
        assert (sig.minimum, sig.maximum, sig.unit) == (minimum, maximum, unit)


def test_position_range_covers_the_stroke_with_margin(db: cdb.Database) -> None:
    sig = db.get_message_by_name("FEEDBACK_1").get_signal_by_name("position_m")
    assert sig.minimum is not None and sig.maximum is not None
    assert sig.minimum < 2.9 and sig.maximum > 4.4  # stroke of plant_emulator's paper platform
    assert sig.scale <= 1e-6


def test_the_protocol_refuses_a_dbc_without_e2e_data_id(tmp_path: Path) -> None:
    text = default_dbc_path().read_text(encoding="cp1252")
    broken = tmp_path / "broken.dbc"
    broken.write_text(text.replace('BA_ "E2EDataId" BO_ 385 4481;\n', ""), encoding="cp1252")
    with pytest.raises(ProtocolError, match=r"FEEDBACK_1 \(0x181\).*E2EDataId"):
        Protocol.load(broken)


def test_the_protocol_refuses_an_unreadable_or_invalid_dbc(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="cannot be read"):
        Protocol.load(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc", encoding="ascii")
    with pytest.raises(ProtocolError, match="not a valid DBC"):
        Protocol.load(bad)
