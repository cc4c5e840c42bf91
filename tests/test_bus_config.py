"""python-can's bus options on every command that opens a bus (:mod:`hil.bus.config`): a
configuration file and the ``CAN_*`` environment select the bus as they do for python-can's
own tools, ``--print-bus-config`` prints the result, and a bad value is one line, exit 2.

The oracle for "as python-can resolves it" is python-can itself: ``can.util.load_config`` and
``can.Bus(config_context=...)`` under the same files and environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import can.util
import pytest

from hil.cli import EXIT_OK, EXIT_USAGE, main

ROOT = Path(__file__).resolve().parents[1]
BUS_COMMANDS = [
    ["demo", "--out", "{out}"],
    ["run"],
    ["emulate"],
    ["compare", "--out", "{out}"],
    ["replay", str(ROOT / "tests" / "data" / "demo-fafs-0.2s.mcap"), "--onto-bus"],
]
CANRC = """\
[default]
interface = socketcan
channel = can9

[rig]
interface = virtual
channel = from-file
bitrate = 1000000
receive_own_messages = False
"""


@pytest.fixture
def canrc(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A python-can configuration file, the only one python-can reads in this test."""
    path = tmp_path / ".canrc"
    path.write_text(CANRC)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(path)])
    return path


def printed(argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Any:
    argv = [a.replace("{out}", str(tmp_path / "out")) for a in argv]
    assert main([*argv, "--print-bus-config"]) == EXIT_OK
    captured = capsys.readouterr()
    assert captured.err == ""
    assert not (tmp_path / "out").exists()  # printed, nothing ran
    return json.loads(captured.out)


@pytest.mark.parametrize("argv", BUS_COMMANDS, ids=lambda a: a[0])
def test_config_file_and_environment_select_the_bus(
    argv: list[str],
    canrc: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """[rig] names the interface and the bit rate, CAN_CHANNEL_rig (before the file; the
    suffix is the context as given) the channel; python-can resolves the same and opens a
    virtual bus on that channel."""
    monkeypatch.setenv("CAN_CHANNEL_rig", "from-env")
    got = printed([*argv, "--can-config-context", "rig"], tmp_path, capsys)
    assert got["interface"] == "virtual" and got["channel"] == "from-env"
    assert got["bitrate"] == 1000000 and got["config_context"] == "rig"
    assert got["bus_kwargs"] == {"receive_own_messages": False}
    assert got["fd"] is (None if argv[0] == "replay" else True)  # the FD profile (replay: frames)
    theirs = can.util.load_config(context="rig")
    assert (theirs["interface"], theirs["channel"], theirs["bitrate"]) == (
        got["interface"],
        got["channel"],
        got["bitrate"],
    )
    with can.Bus(config_context="rig") as bus:
        assert bus.channel_info == "Virtual bus channel from-env"


def test_without_a_context_the_default_section_and_plain_variables(
    canrc: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    got = printed(["run"], tmp_path, capsys)
    assert (got["interface"], got["channel"]) == ("socketcan", "can9")  # [default]
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "env-chan")
    monkeypatch.setenv("CAN_BITRATE", "1000000")
    monkeypatch.setenv("CAN_CONFIG", '{"rx_queue_size": 64}')
    got = printed(["run"], tmp_path, capsys)
    assert (got["interface"], got["channel"], got["bitrate"]) == ("virtual", "env-chan", 1000000)
    assert got["bus_kwargs"] == {"rx_queue_size": 64}
    # the command line wins over every source
    got = printed(["run", "-c", "cli-chan", "-b", "1000000"], tmp_path, capsys)
    assert got["channel"] == "cli-chan"


def test_nothing_configured_is_a_fresh_virtual_bus(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "none")])
    got = printed(["demo", "--out", "{out}"], tmp_path, capsys)
    assert got["interface"] == "virtual" and got["channel"] == "(a fresh virtual channel)"
    assert got["bitrate"] is None and got["bus_kwargs"] == {} and got["fd"] is True


def test_the_configured_bus_is_the_one_checked_and_armed(
    canrc: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without --print-bus-config the resolved bus is the one the command checks: [default]'s
    socketcan can9 does not exist here; CAN_INTERFACE=pcan is a real interface (no --arm)."""
    assert main(["run"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "bus: interface 'socketcan' channel 'can9'" in err and len(err.splitlines()) == 1
    monkeypatch.setenv("CAN_INTERFACE", "pcan")
    monkeypatch.setenv("CAN_CHANNEL", "PCAN_USBBUS1")
    for argv in (["run"], ["emulate"], ["replay", str(BUS_COMMANDS[4][1]), "--onto-bus"]):
        assert main(argv) == EXIT_USAGE
        err = capsys.readouterr().err
        assert "interface 'pcan' channel 'PCAN_USBBUS1' is a real interface" in err
        assert "pass --arm" in err and len(err.splitlines()) == 1


def test_every_option_reaches_python_can(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """What python-can's can.Bus is handed for a real adapter: the options, the backend's
    keyword arguments, FD from the profile, and ignore_config (resolved once, here)."""
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "none")])
    opened: list[dict[str, Any]] = []

    def stand_in(**kwargs: Any) -> can.BusABC:
        opened.append(kwargs)
        raise can.CanInitializationError("no adapter here")

    monkeypatch.setattr(can, "Bus", stand_in)
    argv = ["run", "-i", "kvaser", "-c", "0", "-b", "1000000", "--data-bitrate", "8000000",
            "--bus-kwargs", "serial=1234", "app_name=hil", "--arm"]  # fmt: skip
    assert main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "bus: interface 'kvaser' channel 0: cannot be opened" in err
    (kwargs,) = opened
    assert kwargs["interface"] == "kvaser" and kwargs["channel"] == 0
    assert (kwargs["bitrate"], kwargs["data_bitrate"], kwargs["fd"]) == (1000000, 8000000, True)
    assert (kwargs["serial"], kwargs["app_name"], kwargs["ignore_config"]) == (1234, "hil", True)
    opened.clear()
    timing = ["--timing", "f_clock=80000000", "nom_brp=1", "nom_tseg1=59", "nom_tseg2=20",
              "nom_sjw=20", "data_brp=1", "data_tseg1=7", "data_tseg2=2", "data_sjw=2"]  # fmt: skip
    assert main(["emulate", "-i", "pcan", "-c", "PCAN_USBBUS1", *timing, "--arm"]) == EXIT_USAGE
    capsys.readouterr()
    timing_given = opened[0]["timing"]
    assert isinstance(timing_given, can.BitTimingFd)
    assert (timing_given.nom_bitrate, timing_given.data_bitrate) == (1_000_000, 8_000_000)


BAD: list[tuple[list[str], dict[str, str], str]] = [
    (["-b", "fast"], {}, "argument -b/--bitrate: invalid int value: 'fast'"),
    (["--bus-kwargs", "novalue"], {}, "Unable to parse bus keyword argument 'novalue'"),
    (["--timing", "f_clock=8000000"], {}, "Invalid --timing argument. Incomplete parameters"),
    (["-i", "socketcna"], {}, "python-can has no interface 'socketcna'"),
    ([], {"CAN_INTERFACE": "socketcna"}, 'Unknown interface type "socketcna"'),
    ([], {"CAN_BITRATE": "fast"}, "bitrate 'fast' (from the command line, python-can's"),
    ([], {"CAN_CONFIG": "{bitrate"}, "CAN_CONFIG is not a JSON object"),
    (["-b", "500000"], {}, "bitrate 500000 bit/s, but the profile fd-1M-8M runs the bus at 1e+06"),
    (["--data-bitrate", "5000000"], {}, "data_bitrate 5e+06 bit/s, but the profile fd-1M-8M"),
    ([], {"CAN_CONFIG": '{"fd": false}'}, "fd False (from the command line"),
]


@pytest.mark.parametrize(("extra", "env", "fragment"), BAD, ids=[b[2][:30] for b in BAD])
@pytest.mark.parametrize("print_it", [False, True], ids=["run", "print"])
def test_a_bad_value_is_one_line_exit_2(
    extra: list[str],
    env: dict[str, str],
    fragment: str,
    print_it: bool,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "none")])
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    out = tmp_path / "out"
    argv = ["demo", "--out", str(out), *extra] + (["--print-bus-config"] if print_it else [])
    assert main(argv) == EXIT_USAGE
    captured = capsys.readouterr()
    assert captured.out == "" and fragment in captured.err
    assert len(captured.err.splitlines()) == 1 and not out.exists()


def test_python_m_hil_reads_home_canrc_like_python_can(tmp_path: Path) -> None:
    """End to end in a fresh interpreter: ~/.canrc from $HOME and the environment, printed by
    `python -m hil`, equal python-can's own resolution in the same environment."""
    (tmp_path / ".canrc").write_text(CANRC)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(HOME=str(tmp_path), CAN_CHANNEL="plain-env", PYTHONPATH=str(ROOT))
    argv = [sys.executable, "-m", "hil", "emulate", "--can-config-context", "rig"]
    done = subprocess.run(
        [*argv, "--print-bus-config"], env=env, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr
    ours = json.loads(done.stdout)
    code = "import can.util, json; print(json.dumps(can.util.load_config(context='rig')))"
    theirs = json.loads(
        subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        ).stdout
    )
    # [rig] gives the interface and the bit rate; CAN_CHANNEL (before any file) the channel
    assert ours["channel"] == theirs["channel"] == "plain-env"
    assert ours["interface"] == theirs["interface"] == "virtual"
    assert ours["bitrate"] == theirs["bitrate"] == 1000000
