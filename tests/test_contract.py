"""The DBC contract: the shipped DBC passes; each kind of change is refused, naming the message,
the field, the value found and the value expected; ``--write`` reproduces the committed file."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hil.errors import ProtocolError
from hil.protocol import contract
from hil.protocol.codec import Protocol, default_dbc_path

DBC_TEXT = default_dbc_path().read_text(encoding="ascii")
REPO = default_dbc_path().parents[1]


def write_dbc(tmp_path: Path, text: str) -> Path:
    assert text != DBC_TEXT, "the edit did not change the DBC"
    path = tmp_path / "changed.dbc"
    path.write_text(text, encoding="ascii")
    return path


def refusal(tmp_path: Path, text: str) -> list[str]:
    """Load a changed DBC; return the difference lines of the ProtocolError it must raise."""
    path = write_dbc(tmp_path, text)
    with pytest.raises(ProtocolError) as info:
        Protocol.load(path)
    header, *lines = str(info.value).split("\n")
    assert header.startswith(f"DBC {path}: does not match the protocol contract ")
    assert "python -m hil.protocol.contract --write" in header
    assert f"({len(lines)} difference(s);" in header
    return [line.strip() for line in lines]


def drop_message(text: str, frame_id: int) -> str:
    """Remove a message's BO_ block and every line that refers to it."""
    text = re.sub(rf"^BO_ {frame_id} \w+:.*\n(?: SG_ .*\n)*\n?", "", text, flags=re.MULTILINE)
    return re.sub(
        rf"^(?:CM_ (?:BO_|SG_)|BA_ \"\w+\" BO_|VAL_) {frame_id} .*\n", "", text, flags=re.MULTILINE
    )


def test_shipped_dbc_matches_the_contract() -> None:
    contract.check_contract(Protocol.load())
    Protocol.load(default_dbc_path())  # an explicit path is checked too
    names = {layout.name for layout in Protocol.load().messages}
    assert set(contract.REQUIRED_MESSAGES) <= names
    assert len(contract.REQUIRED_MESSAGES) == 3 + 8 * 6


def test_write_regenerates_exactly_the_committed_contract(tmp_path: Path) -> None:
    out = tmp_path / "contract.json"
    assert contract.main(["--write", "--output", str(out)]) == 0
    assert out.read_bytes() == contract.default_contract_path().read_bytes(), (
        "dbc/contract.json is not what `python -m hil.protocol.contract --write` makes of the "
        "DBC: regenerate it (and review the diff) after an intended wire-format change"
    )


def test_the_contract_file_records_the_dbc_hash_and_is_complete() -> None:
    document = json.loads(contract.default_contract_path().read_text(encoding="utf-8"))
    assert document["dbc_sha256"] == hashlib.sha256(default_dbc_path().read_bytes()).hexdigest()
    assert document["extra_messages"] == "refused"
    feedback = document["messages"]["FEEDBACK_1"]
    # the numbers in the file are the DBC's as cantools reads them, not typed in by hand
    db_sig = (
        Protocol.load().database.get_message_by_name("FEEDBACK_1").get_signal_by_name("position_m")
    )
    assert feedback["signals"]["position_m"]["scale"] == db_sig.scale
    assert feedback["signals"]["position_m"]["minimum"] == db_sig.minimum


def test_module_entry_point_checks_the_shipped_dbc() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "hil.protocol.contract"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "matches" in done.stdout


def test_module_entry_point_reports_a_changed_dbc(tmp_path: Path) -> None:
    path = write_dbc(tmp_path, DBC_TEXT.replace("BO_ 513 COMMAND_1: 6", "BO_ 513 COMMAND_1: 8"))
    assert contract.main(["--dbc", str(path)]) == 1


def test_missing_message(tmp_path: Path) -> None:
    lines = refusal(tmp_path, drop_message(DBC_TEXT, 1795))
    assert lines == ["message HEARTBEAT_3 (0x703): missing from the DBC (the contract expects it)"]


def test_changed_identifier(tmp_path: Path) -> None:
    text = re.sub(r"(BO_|SG_) 385 ", r"\1 399 ", DBC_TEXT)
    lines = refusal(tmp_path, text)
    assert lines == ["message FEEDBACK_1 (0x181): frame_id is 0x18F, the contract expects 0x181"]


def test_changed_length(tmp_path: Path) -> None:
    lines = refusal(tmp_path, DBC_TEXT.replace("BO_ 513 COMMAND_1: 6", "BO_ 513 COMMAND_1: 8"))
    assert lines == ["message COMMAND_1 (0x201): length is 8, the contract expects 6"]


def test_fd_flag_flipped(tmp_path: Path) -> None:
    text = DBC_TEXT.replace('BA_ "VFrameFormat" BO_ 641 14;', 'BA_ "VFrameFormat" BO_ 641 0;')
    lines = refusal(tmp_path, text)
    assert lines == [
        "message FEEDBACK_FD_1 (0x281): is_fd is False, the contract expects True",
        "message FEEDBACK_FD_1 (0x281): bitrate_switch is False, the contract expects True",
    ]
    text = DBC_TEXT.replace('BA_ "VFrameFormat" BO_ 513 0;', 'BA_ "VFrameFormat" BO_ 513 14;')
    lines = refusal(tmp_path, text)
    assert lines[0] == "message COMMAND_1 (0x201): is_fd is True, the contract expects False"


def test_bit_rate_switch_flipped(tmp_path: Path) -> None:
    text = DBC_TEXT.replace('BA_ "CANFD_BRS" BO_ 769 1;', 'BA_ "CANFD_BRS" BO_ 769 0;')
    lines = refusal(tmp_path, text)
    assert lines == ["message UNIT_1 (0x301): bitrate_switch is False, the contract expects True"]


def test_signal_removed(tmp_path: Path) -> None:
    text = re.sub(r"(BO_ 385 FEEDBACK_1: .*\n(?: SG_ .*\n)*?) SG_ status .*\n", r"\1", DBC_TEXT)
    lines = refusal(tmp_path, text)
    assert lines == [
        "message FEEDBACK_1 (0x181): signal 'status' is missing from the DBC (the contract "
        "expects it at bit 12)"
    ]


def test_extra_signal_refused(tmp_path: Path) -> None:
    text = DBC_TEXT.replace(
        "BO_ 0 NMT: 2 CONTROLLER\n",
        'BO_ 0 NMT: 3 CONTROLLER\n SG_ spare : 16|8@1+ (1,0) [0|255] "" DRIVE_1\n',
    )
    lines = refusal(tmp_path, text)
    assert lines == [
        "message NMT (0x000): length is 3, the contract expects 2",
        "message NMT (0x000): signal 'spare' is in the DBC but not in the contract",
    ]


def test_signal_length_changed(tmp_path: Path) -> None:
    text = DBC_TEXT.replace(
        " SG_ node_id : 8|8@1+ (1,0) [0|127]", " SG_ node_id : 8|7@1+ (1,0) [0|127]"
    )
    lines = refusal(tmp_path, text)
    assert lines == ["message NMT (0x000) signal 'node_id': length is 7, the contract expects 8"]


def test_start_bit_moved(tmp_path: Path) -> None:
    text = DBC_TEXT.replace(" SG_ velocity_m_s : 42|20@1-", " SG_ velocity_m_s : 43|20@1-", 1)
    lines = refusal(tmp_path, text)
    assert lines == [
        "message FEEDBACK_1 (0x181) signal 'velocity_m_s': start is 43, the contract expects 42"
    ]


def test_signedness_changed(tmp_path: Path) -> None:
    text = DBC_TEXT.replace(" SG_ node_id : 8|8@1+", " SG_ node_id : 8|8@1-")
    lines = refusal(tmp_path, text)
    assert lines == [
        "message NMT (0x000) signal 'node_id': is_signed is True, the contract expects False"
    ]


def test_scale_changed(tmp_path: Path) -> None:
    old = ' SG_ position_m : 20|22@1+ (0.000001,2) [2|6] "m" LEG_UNIT_1,CONTROLLER'
    assert old in DBC_TEXT
    text = DBC_TEXT.replace(old, old.replace("0.000001,2", "0.00001,2"), 1)  # not FEEDBACK_FD_1
    lines = refusal(tmp_path, text)
    assert lines == [
        "message FEEDBACK_1 (0x181) signal 'position_m': scale is 1e-05, the contract expects 1e-06"
    ]


def test_offset_changed(tmp_path: Path) -> None:
    old = ' SG_ position_m : 20|22@1+ (0.000001,2) [2|6] "m" LEG_UNIT_3,CONTROLLER'
    text = DBC_TEXT.replace(old, old.replace("(0.000001,2)", "(0.000001,1.9)"), 1)
    lines = refusal(tmp_path, text)
    assert lines == [
        "message FEEDBACK_3 (0x183) signal 'position_m': offset is 1.9, the contract expects 2"
    ]


def test_range_changed(tmp_path: Path) -> None:
    old = ' SG_ force_n : 24|24@1- (0.01,0) [-60000|60000] "N" DRIVE_4,LEG_UNIT_3,LEG_UNIT_5'
    assert old in DBC_TEXT
    lines = refusal(
        tmp_path, DBC_TEXT.replace(old, old.replace("[-60000|60000]", "[-80000|60000]"))
    )
    assert lines == [
        "message UNIT_4 (0x304) signal 'force_n': minimum is -80000, the contract expects -60000"
    ]
    old = ' SG_ state : 0|8@1+ (1,0) [0|127] "" CONTROLLER\n\nBO_ 1798'
    lines = refusal(tmp_path, DBC_TEXT.replace(old, old.replace("[0|127]", "[0|126]")))
    assert lines == [
        "message HEARTBEAT_5 (0x705) signal 'state': maximum is 126, the contract expects 127"
    ]


def test_e2e_data_id_changed(tmp_path: Path) -> None:
    text = DBC_TEXT.replace('BA_ "E2EDataId" BO_ 417 4513;', 'BA_ "E2EDataId" BO_ 417 4999;')
    lines = refusal(tmp_path, text)
    assert lines == ["message EXCHANGE_1 (0x1A1): data_id is 0x1387, the contract expects 0x11A1"]


def test_e2e_protection_removed(tmp_path: Path) -> None:
    text = re.sub(
        r" SG_ (crc|alive_counter) : \d+\|\d+@1\+ \(1,0\) \[0\|\d+\] \"\" "
        r"CONTROLLER,LEG_UNIT_6\n",
        "",
        DBC_TEXT,
    )
    text = text.replace('BA_ "E2EDataId" BO_ 134 4230;\n', "")
    lines = refusal(tmp_path, text)
    assert lines == [
        "message EMCY_6 (0x086): e2e is False, the contract expects True",
        "message EMCY_6 (0x086): data_id is none, the contract expects 0x1086",
        "message EMCY_6 (0x086): signal 'alive_counter' is missing from the DBC (the contract "
        "expects it at bit 48)",
        "message EMCY_6 (0x086): signal 'crc' is missing from the DBC (the contract expects "
        "it at bit 56)",
    ]


def test_extra_message_is_refused(tmp_path: Path) -> None:
    extra = 'BO_ 1000 DEBUG: 2 CONTROLLER\n SG_ value : 0|16@1+ (1,0) [0|65535] "" DRIVE_1\n\n'
    text = DBC_TEXT.replace("BO_ 0 NMT:", extra + "BO_ 0 NMT:")
    lines = refusal(tmp_path, text)
    assert lines == [
        "message DEBUG (0x3E8): is in the DBC but not in the contract (an extra message is "
        "refused: every decoder would accept its identifier)"
    ]


def test_several_changes_are_all_listed(tmp_path: Path) -> None:
    text = drop_message(DBC_TEXT, 1795).replace("BO_ 513 COMMAND_1: 6", "BO_ 513 COMMAND_1: 8")
    lines = refusal(tmp_path, text)
    assert lines == [
        "message COMMAND_1 (0x201): length is 8, the contract expects 6",
        "message HEARTBEAT_3 (0x703): missing from the DBC (the contract expects it)",
    ]


def test_check_can_be_skipped_for_codec_experiments(tmp_path: Path) -> None:
    path = write_dbc(tmp_path, DBC_TEXT.replace("BO_ 513 COMMAND_1: 6", "BO_ 513 COMMAND_1: 8"))
    assert Protocol.load(path, check_contract=False).message("COMMAND_1").length == 8


def test_write_refuses_a_dbc_without_a_required_message(tmp_path: Path) -> None:
    path = write_dbc(tmp_path, drop_message(DBC_TEXT, 0))
    with pytest.raises(ProtocolError, match=r"lacks the message\(s\) the code relies on: NMT$"):
        contract.generate(path)


def test_a_contract_file_that_drops_a_required_message_is_refused(tmp_path: Path) -> None:
    document = json.loads(contract.default_contract_path().read_text(encoding="utf-8"))
    del document["messages"]["SYNC_FD"]
    path = tmp_path / "contract.json"
    path.write_text(json.dumps(document), encoding="utf-8")
    with pytest.raises(ProtocolError, match=r"lacks the message\(s\) the code relies on: SYNC_FD"):
        contract.check_contract(Protocol.load(), path)


def test_an_unreadable_or_malformed_contract_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="cannot be read"):
        contract.load_contract(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{", encoding="utf-8")
    with pytest.raises(ProtocolError, match="not valid JSON"):
        contract.load_contract(bad)
    bad.write_text('{"format": 2}', encoding="utf-8")
    with pytest.raises(ProtocolError, match="format is 2, expected 1"):
        contract.load_contract(bad)


def test_a_bool_field_does_not_match_an_integer() -> None:
    found: dict[str, dict[str, object]] = {
        "X": {
            "frame_id": 1,
            "length": 1,
            "is_fd": 1,
            "bitrate_switch": False,
            "e2e": False,
            "data_id": None,
            "signals": {},
        }
    }
    want = {"X": dict(found["X"], is_fd=True)}
    assert contract.compare(found, want) == [
        "message X (0x001): is_fd is 1, the contract expects True"
    ]
