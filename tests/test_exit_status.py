"""Exit status of the commands that close the loop (README "Exit status"): a run that stops on
a trip or never becomes active exits 1 with one stderr line naming the trip, its SYNC cycle
and time, and still writes what it can; a normal end exits 0; a failure on the way (a timeout)
exits 1. Short lock-step runs, in-process through ``main(argv)``."""

from __future__ import annotations

import json
import threading
import uuid
from pathlib import Path
from typing import Any

import pytest

from hil.analysis.metrics import ROWS
from hil.cli import EXIT_OK, EXIT_PROBLEM, main
from hil.logs.replay import read_log
from hil.runs.outcome import Outcome, emulator_outcome, run_outcome

ENABLE_FAULT = """
[faults]
seed = 1
[[faults.fault]]
kind = "drive_fault"
leg = 6
cycle = 1
code = "over_current"
"""
"""The README's fault-table row "drive 6 faults during the enable"."""

TRACKING_1MM = """
[monitor]
tracking = { limit_m = 0.001 }
"""

LATE_DRIVE_FAULT = """
[faults]
seed = 1
[[faults.fault]]
kind = "drive_fault"
leg = 3
cycle = 1100
code = "over_temperature"
"""
"""A trip after t = 1 s: Table 2's rows up to it exist."""

ENABLE_BLOCKED = """
[monitor]
enable = { timeout_cycles = 4 }

[[faults.fault]]
kind = "drop"
messages = ["UNIT_1"]
direction = "rx"
from_cycle = 0
to_cycle = 8
"""
"""Drive 1 hears no command (its controlword) in the first cycles: the enable check (4 cycles,
the handshake's least) stops the enable, no drive faults."""


def _config(tmp_path: Path, text: str) -> str:
    path = tmp_path / f"run-{uuid.uuid4().hex[:8]}.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def _one_stderr_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_demo_that_never_becomes_active_exits_1_and_writes_what_it_can(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    argv = ["demo", "--out", str(out), "--config", _config(tmp_path, ENABLE_FAULT)]
    assert main([*argv, "--duration-s", "0.3"]) == EXIT_PROBLEM
    line = _one_stderr_line(capsys)
    assert line.startswith(
        "hil demo: never became active: stopped at SYNC cycle 1: drive: leg 6: drive in fault"
    ), line
    trip = json.loads((out / "results.json").read_text())["fafs"]["trip"]
    assert trip["never_active"] is True and trip["cycle"] == 1 and trip["t_s"] is None
    assert trip["reason"].startswith("drive: leg 6: ")
    stats = json.loads((out / "stats.json").read_text())
    assert stats["outcome"] == trip and stats["active_cycle"] is None
    log = read_log(out / "run.mcap")  # the log of what ran: handshake and the stop
    assert log.error is None and len(log.frames) == stats["frames_on_bus"] > 0
    assert "did not end normally" in (out / "table2.md").read_text()


def test_demo_that_trips_writes_the_trip_the_log_and_the_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    argv = ["demo", "--out", str(out), "--config", _config(tmp_path, TRACKING_1MM)]
    assert main([*argv, "--duration-s", "0.3"]) == EXIT_PROBLEM
    line = _one_stderr_line(capsys)
    assert line.startswith(
        "hil demo: stopped on a trip at SYNC cycle 6 (t = 0.003 s): tracking: leg 1: "
    ), line
    assert "7 figures" in line
    entry = json.loads((out / "results.json").read_text())["fafs"]
    assert list(entry) == ["trip"]  # shorter than 1 s: no Table 2 rows
    assert entry["trip"]["cycle"] == 6 and entry["trip"]["t_s"] == pytest.approx(0.003)
    assert not entry["trip"]["never_active"]
    figures = sorted(p.name.split("_")[0] for p in out.glob("fig*.png"))
    assert figures == ["fig2", "fig3", "fig4", "fig5", "fig6", "fig7", "fig8"]
    assert read_log(out / "run.mcap").error is None


def test_a_trip_after_one_second_keeps_the_rows_it_reached(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    argv = ["demo", "--out", str(out), "--config", _config(tmp_path, LATE_DRIVE_FAULT)]
    assert main([*argv, "--duration-s", "1.3", "--no-plots"]) == EXIT_PROBLEM
    line = _one_stderr_line(capsys)
    assert "stopped on a trip at SYNC cycle 1100 (t = 1.097 s): drive: leg 3: " in line, line
    entry = json.loads((out / "results.json").read_text())["fafs"]
    assert list(entry) == [*ROWS, "trip"]
    assert all(entry[row] > 0 for row in ROWS)
    assert "The rows cover t >= 1 s up to the stop" in (out / "table2.md").read_text()


def _threads(*argvs: list[str]) -> list[int]:
    """``main(argv)`` of each in its own thread (participant processes on one virtual
    channel); their exit statuses."""
    statuses: list[Any] = [None] * len(argvs)

    def run(i: int) -> None:
        statuses[i] = main(argvs[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(argvs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    return statuses


def _bus(tmp_path: Path) -> list[str]:
    return ["--interface", "virtual", "--channel", f"exit-{uuid.uuid4().hex}"]


def _lines_of(err: str, prog: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith(f"{prog}:")]


def test_run_and_emulate_exit_1_when_a_drive_faults_during_the_enable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """(The master closes the cycle of the fault by its deadline, --timeout-s: the units whose
    feedback came before the trip send no command that cycle.) --stats-out holds the trip."""
    common = [*_bus(tmp_path), "--duration-s", "0.2", "--config", _config(tmp_path, ENABLE_FAULT)]
    run_stats, emulate_stats = tmp_path / "run.json", tmp_path / "emulate.json"
    assert _threads(
        ["emulate", *common, "--timeout-s", "30", "--stats-out", str(emulate_stats)],
        ["run", *common, "--timeout-s", "1", "--stats-out", str(run_stats)],
    ) == [EXIT_PROBLEM, EXIT_PROBLEM]
    (run_entry,) = json.loads(run_stats.read_text())  # one process
    assert run_entry["extra"]["outcome"]["never_active"]
    assert run_entry["extra"]["outcome"]["cycle"] == 1
    (emulate_entry,) = json.loads(emulate_stats.read_text())
    assert emulate_entry["extra"]["outcome"]["reason"].startswith("drive 6 faulted: EMCY 0x2310")
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.splitlines()) == 2, err
    (emulate,) = _lines_of(err, "hil emulate")
    (run,) = _lines_of(err, "hil run")
    assert emulate.startswith(
        "hil emulate: never became active: stopped at SYNC cycle 1: drive 6 faulted: EMCY 0x2310"
    ), emulate
    assert run.startswith("hil run: never became active: stopped at SYNC cycle 1: drive: leg 6")


def test_emulate_exits_1_when_the_drives_were_never_enabled(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(tmp_path, ENABLE_BLOCKED)
    common = [*_bus(tmp_path), "--duration-s", "0.2", "--config", cfg, "--timeout-s", "20"]
    assert _threads(["emulate", *common], ["run", *common]) == [EXIT_PROBLEM, EXIT_PROBLEM]
    err = capsys.readouterr().err
    (emulate,) = _lines_of(err, "hil emulate")
    assert emulate == (
        "hil emulate: never became active: the drives were never all in operation enabled"
    )
    (run,) = _lines_of(err, "hil run")
    assert run.startswith("hil run: never became active: stopped at SYNC cycle 4: enable: ")


def test_a_stop_the_controller_decides_exits_1_from_run_and_0_from_emulate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A monitor trip without a drive fault: the drives see a quick stop and the NMT stop, as at
    the end of a run; only the controller knows (README "Exit status")."""
    cfg = _config(tmp_path, TRACKING_1MM)
    common = [*_bus(tmp_path), "--duration-s", "0.2", "--config", cfg, "--timeout-s", "20"]
    assert _threads(["emulate", *common], ["run", *common]) == [EXIT_OK, EXIT_PROBLEM]
    err = capsys.readouterr().err
    assert _lines_of(err, "hil emulate") == []
    (run,) = _lines_of(err, "hil run")
    assert run.startswith("hil run: stopped on a trip at SYNC cycle 6 (t = 0.003 s): tracking: ")


def test_a_normal_end_exits_0_from_both(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    common = [*_bus(tmp_path), "--duration-s", "0.1", "--timeout-s", "20"]
    assert _threads(["emulate", *common], ["run", *common]) == [EXIT_OK, EXIT_OK]
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("command", ["run", "emulate"])
def test_a_participant_alone_on_the_virtual_bus_exits_1_and_says_why(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([command, "--timeout-s", "0.3"]) == EXIT_PROBLEM
    line = _one_stderr_line(capsys)
    assert line.startswith(f"hil {command}: error: ") and "0.3 s" in line
    assert "python-can's 'virtual' bus does not cross processes" in line
    assert "--interface socketcan --channel vcan0" in line


# --- the outcome from the statistics --------------------------------------------------------
def test_outcome_of_a_normal_end_and_of_runs_that_did_not_end_normally() -> None:
    normal = {
        "phase": "inactive",
        "active_cycle": 3,
        "lifecycle": [
            {"cycle": 3, "from": "inactive", "to": "active", "reason": "every drive enabled"},
            {"cycle": 6004, "from": "active", "to": "stopping", "reason": "end of run"},
            {"cycle": 6035, "from": "stopping", "to": "inactive", "reason": "stop complete"},
        ],
    }
    assert run_outcome(normal, period_s=0.001).ok
    # a trip during the end-of-run stop: the stop completes in fault
    late = {
        **normal,
        "phase": "fault",
        "lifecycle": [
            *normal["lifecycle"][:2],  # type: ignore[misc]
            {
                "cycle": 6040,
                "from": "stopping",
                "to": "fault",
                "reason": "stop complete (drives braked) after: end of run; then tracking: x",
            },
        ],
    }
    o = run_outcome(late, period_s=0.001, start_s=0.5)
    assert not o.ok and o.cycle == 6040 and o.t_s == pytest.approx(0.5 + 6.037)
    assert o.reason is not None and o.reason.endswith("then tracking: x")
    # the run ended while still active (the controller was killed): a failure too
    killed = {"phase": "active", "active_cycle": 3, "lifecycle": normal["lifecycle"][:1]}
    assert str(run_outcome(killed, period_s=0.001)) == "stopped: the run ended in phase active"
    never = {"phase": "inactive", "active_cycle": None, "lifecycle": []}
    assert str(run_outcome(never, period_s=0.001)) == (
        "never became active: the run ended in phase inactive"
    )


def test_emulator_outcome() -> None:
    assert emulator_outcome({"enabled_cycle": 3, "emcy_sent": [[9, 2, 0]]}).ok  # a fault reset
    o = emulator_outcome({"enabled_cycle": 3, "emcy_sent": [[204, 5, 0x8100]]})
    assert str(o) == (
        "stopped on a trip at SYNC cycle 204: drive 5 faulted: EMCY 0x8100 (communication)"
    )
    assert isinstance(o, Outcome) and not o.never_active
