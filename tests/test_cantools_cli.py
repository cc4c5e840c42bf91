"""The shipped DBC in the tools CAN people use: cantools' own command line (``python -m
cantools dump / decode / plot``) on ``dbc/stewart_hil.dbc`` and a candump log exported by
``hil replay --export``, as README "Watching the bus with cantools" shows them."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import EXIT_OK, main
from hil.logs.log_read import read_log

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "stewart_hil.dbc"
LOG = ROOT / "tests" / "data" / "demo-fafs-0.2s.mcap"


def cantools(*args: str, stdin: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MPLBACKEND": "Agg"}  # cantools plot: no window
    with open(stdin or os.devnull, encoding="utf-8") as feed:
        return subprocess.run(
            [sys.executable, "-m", "cantools", *args],
            stdin=feed,
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
            check=False,
        )


@pytest.fixture(scope="module")
def candump_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The committed run as a `candump -L` log (FD frames as ``##<flags>``)."""
    path = tmp_path_factory.mktemp("cantools") / "run.log"
    assert main(["replay", str(LOG), "--export", str(path)]) == EXIT_OK
    return path


def test_cantools_dump_lists_every_message_of_the_dbc() -> None:
    done = cantools("dump", str(DBC))
    assert done.returncode == 0, done.stderr
    names = re.findall(r"^BO_ \d+ (\w+):", DBC.read_text(), flags=re.MULTILINE)
    assert len(names) > 40
    dumped = re.findall(r"^\s+Name:\s+(\w+)$", done.stdout, flags=re.MULTILINE)
    assert sorted(dumped) == sorted(names)


def test_cantools_decode_reads_every_frame_of_the_log(candump_log: Path) -> None:
    done = cantools("decode", "--single-line", str(DBC), stdin=candump_log)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == len(read_log(LOG).frames)
    undecoded = [line for line in lines if not re.search(r" :: [A-Z][A-Z_0-9]*\(", line)]
    assert undecoded == []
    assert any(" :: FEEDBACK_FD_1(" in line and "position_m: 3." in line for line in lines)


def test_cantools_plot_draws_a_signal_of_the_log(candump_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "position.png"
    done = cantools(
        "plot", str(DBC), "FEEDBACK_FD_*.position_m", "--output-file", str(out), stdin=candump_log
    )
    assert done.returncode == 0, done.stderr
    assert "Result written to" in done.stdout
    assert "Failed to parse line" not in done.stdout + done.stderr
    assert "Unknown frame id" not in done.stdout + done.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
