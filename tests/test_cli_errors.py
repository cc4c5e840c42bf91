"""Every subcommand with bad arguments, in-process through ``main(argv)``: the documented exit
status, exactly one line on stderr naming what was wrong, no traceback, and no output created.

Placeholders in an argv: ``{out}`` an output directory that must not be created, ``{file}`` an
existing file, ``{dir}`` an existing directory, ``{log}`` the committed MCAP log, ``{missing}``
a path that does not exist. A case runs in milliseconds: everything here is refused before any
loop runs."""

from __future__ import annotations

import errno
from pathlib import Path
from typing import Any

import can
import pytest

import hil.bus.opener as bus_module
from hil.cli import EXIT_USAGE, main

LOG = Path(__file__).parent / "data" / "demo-fafs-0.2s.mcap"
CAMPAIGN = str(Path(__file__).resolve().parents[1] / "campaigns" / "paper-ordering.toml")
USAGE = EXIT_USAGE

# (argv, exit status, a fragment of the one stderr line)
ARGUMENTS: list[tuple[list[str], int, str]] = [
    ([], USAGE, "hil: error: the following arguments are required: COMMAND"),
    (["nope"], USAGE, "invalid choice: 'nope'"),
    (["busload", "--rate-hz", "-1"], USAGE, "'-1' must be a finite number > 0"),
    (["busload", "--bogus"], USAGE, "unrecognized arguments: --bogus"),
    (["demo"], USAGE, "hil demo: error: the following arguments are required: --out"),
    (["demo", "--out", "{out}", "--duration-s", "x"], USAGE, "'x' is not a number"),
    (["demo", "--out", "{out}", "--emulator", "fork"], USAGE, "invalid choice: 'fork'"),
    (["demo", "--out", "{out}", "--set", "novalue"], USAGE, "'novalue' is not KEY=VALUE"),
    (["run", "--legs", "7"], USAGE, "legs must be distinct numbers in 1..6"),
    (["run", "--timeout-s", "0"], USAGE, "'0' must be a finite number > 0"),
    (["emulate", "--controller", "pid"], USAGE, "unrecognized arguments: --controller pid"),
    (["emulate", "--sync", "kernel"], USAGE, "unrecognized arguments: --sync kernel"),
    (["compare"], USAGE, "hil compare: error: the following arguments are required: --out"),
    (["compare", "--out", "{out}", "--jobs", "0"], USAGE, "argument --jobs: '0' must be >= 1"),
    (["compare", "--out", "{out}", "--jobs", "-3"], USAGE, "'-3' must be >= 1"),
    (["compare", "--out", "{out}", "--jobs", "two"], USAGE, "'two' is not a whole number"),
    (["compare", "--out", "{out}", "--set", "Kd=4500"], USAGE, "is not CONTROLLER.KEY=VALUE"),
    (["replay"], USAGE, "the following arguments are required: LOG"),
    (["replay", "{log}", "--max-differences", "-5"], USAGE, "'-5' must be >= 0"),
    (["replay", "{log}", "--speed", "2", "--as-fast-as-possible"], USAGE, "not allowed with"),
]

CONFIGURATION: list[tuple[list[str], int, str]] = [
    (["busload", "--profile", "nope"], USAGE, "no such shipped profile"),
    (["busload", "--profile", "{missing}"], USAGE, "cannot be read"),
    (["demo", "--out", "{file}"], USAGE, "is a file, not a directory: name a directory"),
    (["demo", "--out", "{file}/sub"], USAGE, "is a file, so nothing can be made under it"),
    (["compare", "--out", "{file}"], USAGE, "is a file, not a directory"),
    (["demo", "--out", "{out}", "--params", "{missing}"], USAGE, "cannot be read"),
    (["demo", "--out", "{out}", "--config", "{missing}"], USAGE, "cannot be read"),
    (["demo", "--out", "{out}", "--trajectory", "{missing}"], USAGE, "cannot be read"),
    (["demo", "--out", "{out}", "--dbc", "{missing}"], USAGE, "cannot be read"),
    (["demo", "--out", "{out}", "--controller", "nosuch"], USAGE, "'nosuch' is not known"),
    (["demo", "--out", "{out}", "--set", "nosuch=1"], USAGE, "'nosuch': value 1 is not a known"),
    (["demo", "--out", "{out}", "--profile", "fd-1M-5M", "--rate-hz", "1000"], USAGE, "70 %"),
    (["demo", "--out", "{out}", "--substeps", "0"], USAGE, "'substeps' (--substeps): value 0"),
    (["demo", "--out", "{out}", "--rt-priority", "5"], USAGE, "need --realtime"),
    (["demo", "--out", "{out}", "--realtime", "--sync", "kernel"], USAGE, "broadcast manager"),
    (["emulate", "--rt-priority", "5"], USAGE, "--rt-priority and --cpu need --realtime"),
    (
        ["compare", "--out", "{out}", "--controller", "pid", "--duration-s", "0.05"],
        USAGE,
        "--duration-s 0.05 is below 1 s: the comparison is Table 2",
    ),
    (["compare", "--out", "{out}", "--controller", ","], USAGE, "names no controller"),
    (["compare", "--out", "{out}", "--controller", "fafs,nosuch"], USAGE, "is not known"),
    (["compare", "--out", "{out}", "--set", "nosuch.x=1"], USAGE, "not in the comparison"),
    (
        ["compare", "--out", "{out}", "--controller", "pid", "--set", "pid.nosuch=1"],
        USAGE,
        "pid config 'nosuch': value 1 is not a known key",
    ),
    (["run", "--record", "{dir}"], USAGE, "--record '{dir}': is a directory: name a file"),
    (["run", "--stats-out", "{dir}"], USAGE, "--stats-out '{dir}': is a directory"),
    (["emulate", "--record", "{file}/x.mcap"], USAGE, "is a file, so nothing can be made"),
    (["replay", "{log}", "--export", "{out}/x.xyz"], USAGE, "unknown format '.xyz'"),
    (["replay", "{log}", "--export", "{out}/x"], USAGE, "unknown format '(none)'"),
    (["replay", "{log}", "--export", "{file}/x.log"], USAGE, "is a file, so nothing"),
    (["replay", "{log}", "--import", "{dir}"], USAGE, "--import '{dir}': is a directory"),
    (["replay", "{missing}"], USAGE, "cannot be read"),
    (["replay", "{log}", "--onto-bus"], USAGE, "give the bus with --channel"),
    (["sweep", "{missing}", "--out", "{out}"], USAGE, "campaign '{missing}': cannot be read"),
    (["sweep", "{log}", "--out", "{out}"], USAGE, "binary data (or UTF-16), not UTF-8 text"),
    (["sweep", CAMPAIGN, "--out", "{file}"], USAGE, "is a file, not a directory"),
    (
        ["sweep", CAMPAIGN, "--out", "{out}", "--scheduler", "localhost:8786"],
        USAGE,
        "must be an address like tcp://127.0.0.1:8786",
    ),
    (
        ["sweep", CAMPAIGN, "--out", "{out}", "--scheduler", "tcp://h:1", "--workers", "2"],
        USAGE,
        "--workers is for the local cluster",
    ),
    (["sweep", CAMPAIGN, "--out", "{out}", "--case", "x", "--resume"], USAGE, "--case runs one"),
    (["sweep", CAMPAIGN, "--out", "{out}", "--case", "pid/x"], USAGE, "no such case"),
]

# every subcommand that opens a bus, with the arguments that make it open one
BUS_COMMANDS: dict[str, list[str]] = {
    "demo": ["demo", "--out", "{out}"],
    "run": ["run"],
    "emulate": ["emulate"],
    "compare": ["compare", "--out", "{out}"],
    "replay": ["replay", "{log}", "--onto-bus"],
}
BUSES: list[tuple[list[str], int, str, bool]] = [
    # (bus arguments, exit status, fragment, does the line advise --arm)
    (["--interface", "socketcna", "--channel", "vcan0"], USAGE, "no interface 'socketcna'", False),
    (
        ["--interface", "socketcna", "--channel", "vcan0", "--arm"],
        USAGE,
        "python-can has no interface 'socketcna'",
        False,
    ),
    (
        ["--interface", "socketcan", "--channel", "nosuchcan9"],
        USAGE,
        "there is no network device 'nosuchcan9' on this machine",
        False,
    ),
    (
        ["--interface", "socketcan", "--channel", "nosuchcan9", "--arm"],
        USAGE,
        "there is no network device 'nosuchcan9'",
        False,
    ),
    (
        ["--interface", "pcan", "--channel", "PCAN_USBBUS1"],
        USAGE,
        "interface 'pcan' channel 'PCAN_USBBUS1' is a real interface",
        True,
    ),
    (["--interface", "socketcan"], USAGE, "SocketCAN needs a channel, e.g. --channel vcan0", False),
]


def _fill(argv: list[str], paths: dict[str, str]) -> list[str]:
    return [arg.format(**paths) for arg in argv]


@pytest.fixture
def paths(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "a-file").write_text("x\n", encoding="utf-8")
    (tmp_path / "a-dir").mkdir()
    return {
        "out": str(tmp_path / "out"),
        "file": str(tmp_path / "a-file"),
        "dir": str(tmp_path / "a-dir"),
        "log": str(LOG),
        "missing": str(tmp_path / "no-such-file.toml"),
    }


def one_line(
    argv: list[str],
    status: int,
    fragment: str,
    paths: dict[str, str],
    capsys: pytest.CaptureFixture[str],
    *,
    program: str | None = None,
) -> str:
    """Run ``main(argv)``; check the status, one stderr line with ``fragment``, no traceback,
    no output directory; return the line."""
    filled = _fill(argv, paths)
    assert main(filled, program=program) == status
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in out + err and "internal error" not in err
    assert fragment.format(**paths) in lines[0], lines[0]
    assert not Path(paths["out"]).exists(), "an output was created before the refusal"
    return lines[0]


@pytest.mark.parametrize(("argv", "status", "fragment"), ARGUMENTS + CONFIGURATION)
def test_bad_arguments_are_one_line(
    argv: list[str],
    status: int,
    fragment: str,
    paths: dict[str, str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    line = one_line(argv, status, fragment, paths, capsys)
    command = argv[0] if argv and not argv[0].startswith("-") and argv[0] != "nope" else ""
    assert line.startswith(f"hil {command}: error: " if command else "hil: error: ")


@pytest.mark.parametrize("command", list(BUS_COMMANDS))
@pytest.mark.parametrize(("bus", "status", "fragment", "advises_arm"), BUSES)
def test_a_bus_that_cannot_be_used_is_one_line_for_every_command(
    command: str,
    bus: list[str],
    status: int,
    fragment: str,
    advises_arm: bool,
    paths: dict[str, str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    line = one_line(BUS_COMMANDS[command] + bus, status, fragment, paths, capsys)
    assert ("--arm" in line) == advises_arm, line
    assert line.startswith(f"hil {command}: error: bus: interface ")


def test_plant_emulator_is_its_own_program(
    paths: dict[str, str], capsys: pytest.CaptureFixture[str]
) -> None:
    line = one_line(["--controller", "pid"], USAGE, "unrecognized arguments", paths, capsys,
                    program="emulate")  # fmt: skip
    assert line.startswith("plant-emulator: error: ")
    line = one_line(["--interface", "socketcna", "--channel", "x"], USAGE, "no interface",
                    paths, capsys, program="emulate")  # fmt: skip
    assert line.startswith("plant-emulator: error: bus: ")


def test_plant_emulator_help_lists_only_the_emulator(capsys: pytest.CaptureFixture[str]) -> None:
    from plant_emulator.cli import main as plant_main

    with pytest.raises(SystemExit) as done:
        plant_main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: plant-emulator ")
    for option in ("--interface", "--channel", "--record", "--realtime", "--config", "--arm"):
        assert option in text
    for controller_option in ("--controller", "--set", "--no-stop-at-end", "--sync", "--legs"):
        assert controller_option not in text


# --- conditions this machine cannot produce: a fake sysfs tree, a stand-in for can.Bus ---------
@pytest.fixture
def fake_vcans(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """vcan0 (MTU 72, up) and vcan1 (MTU 16, up) in a fake sysfs; `ip` cannot confirm them
    (they are not real), so the commands need --arm to go on to open them."""
    for name, mtu in (("vcan0", 72), ("vcan1", 16)):
        net = tmp_path / "sys" / "class" / "net" / name
        net.mkdir(parents=True)
        (net / "type").write_text("280\n", encoding="ascii")
        (net / "mtu").write_text(f"{mtu}\n", encoding="ascii")
        (net / "flags").write_text("0x40c1\n", encoding="ascii")
    monkeypatch.setattr(bus_module, "SYSFS_ROOT", tmp_path / "sys")


def _bus_raising(exc: BaseException) -> Any:
    def bus(**kwargs: Any) -> Any:
        raise exc

    return bus


@pytest.mark.parametrize("command", ["demo", "run", "emulate", "compare"])
@pytest.mark.parametrize(
    ("channel", "raised", "fragment"),
    [
        ("vcan1", None, "MTU 16 (classical CAN only); this profile sends CAN FD frames"),
        ("vcan0", OSError(errno.EAFNOSUPPORT, "x"), "this kernel has no SocketCAN"),
        ("vcan0", OSError(errno.EPERM, "x"), "permission denied"),
        ("vcan0", OSError(errno.ENODEV, "x"), "there is no such device"),
    ],
)
def test_emulated_bus_conditions_are_one_line_for_every_command(
    command: str,
    channel: str,
    raised: BaseException | None,
    fragment: str,
    fake_vcans: None,
    paths: dict[str, str],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(can, "Bus", _bus_raising(raised or AssertionError("not opened")))
    argv = BUS_COMMANDS[command] + ["--interface", "socketcan", "--channel", channel, "--arm"]
    line = one_line(argv, USAGE, fragment, paths, capsys)
    assert f"bus: interface 'socketcan' channel '{channel}': " in line
    assert "sudo" in line or "run as a user" in line or "ip link show" in line  # the fix


def test_an_unexpected_exception_is_one_line_too(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bug (here: a profile loader that raises ZeroDivisionError) is still one line, exit 1,
    and HIL_TRACEBACK=1 lets the traceback through for whoever debugs it."""
    import hil.cli.busload as cli

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(cli, "load_profile", broken)
    assert main(["busload", "--profile", "fd-1M-8M"]) == 1
    assert capsys.readouterr().err.splitlines() == [
        "hil busload: internal error: ZeroDivisionError: division by zero (a bug: please "
        "report it with the command line; HIL_TRACEBACK=1 prints the traceback)"
    ]
    monkeypatch.setenv("HIL_TRACEBACK", "1")
    with pytest.raises(ZeroDivisionError):
        main(["busload", "--profile", "fd-1M-8M"])
