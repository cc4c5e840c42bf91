"""hil.mf4_deferred: `import hil` does not load asammdf (python-can would, with pandas, on every
process start), and MF4 still works in the same process once asked for."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=240
    )


def test_import_hil_then_can_leaves_asammdf_and_pandas_unloaded() -> None:
    done = _run(
        "import sys, hil, can, hil.cli\n"
        "print(sorted(m for m in ('asammdf', 'pandas') if m in sys.modules))\n"
        "print(can.io.mf4.asammdf is None)\n"
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["[]", "True"]


def test_plain_import_can_does_load_asammdf_where_installed() -> None:
    """What the deferral avoids (so the test above can fail): without hil first, python-can
    imports asammdf."""
    pytest.importorskip("asammdf")  # the MF4 round trip needs it as well: test extra
    done = _run("import sys, can\nprint('asammdf' in sys.modules)\n")
    assert done.stdout.strip() == "True", done.stderr


def test_mf4_loads_on_demand_and_round_trips(tmp_path: Path) -> None:
    out = tmp_path / "frames.mf4"
    done = _run(
        "import hil, can\n"
        "from hil.logs.log_formats import export_log\n"
        "assert can.io.mf4.asammdf is None\n"
        "m = can.Message(timestamp=1.5, arbitration_id=0x123, data=bytes(range(8)))\n"
        f"n = export_log([('ctl', m)], {str(out)!r})\n"
        f"got = list(can.LogReader({str(out)!r}))\n"
        "print(n, len(got), hex(got[0].arbitration_id), got[0].data.hex(), got[0].timestamp)\n"
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["1", "1", "0x123", "0001020304050607", "1.5"]


def test_without_asammdf_mf4_is_refused_with_the_fix() -> None:
    """A finder that hides asammdf for good: load_mf4 says False, format_problem names the
    package and the install line."""
    done = _run(
        "import sys\n"
        "from hil.mf4_deferred import _HideAsammdf\n"
        "sys.meta_path.insert(0, _HideAsammdf())\n"
        "from hil.mf4_deferred import load_mf4\n"
        "from hil.logs.log_formats import format_problem, EXPORT_SUFFIXES\n"
        "print(load_mf4())\n"
        "print(format_problem('x.mf4', '--export', EXPORT_SUFFIXES))\n"
    )
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.splitlines()[:2]
    assert first == "False"
    assert "asammdf" in second and "pip install" in second
