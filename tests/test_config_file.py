"""A configuration file's bytes: whatever they are, one line naming the file and the problem.

Every loader of a user-named file (parameter file, bus profile, run configuration, trajectory
CSV, A-S's model file) reads through :mod:`hil.config_file`; the commands turn the refusal into
one stderr line and exit status 2, before any output exists.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from hil.cli import main
from hil.config_file import MAX_CONFIG_BYTES, read_text, read_toml
from hil.controllers.base import make_leg_units
from hil.errors import ConfigError, HilError
from hil.node.trajectory import TrajectoryError, load_csv_trajectory
from hil.platform.errors import ParameterError, PlantError
from hil.platform.params import default_params_path, load_params
from hil.protocol.profiles import load_profile
from hil.runs.lockstep import load_run_config

ROOT = Path(__file__).resolve().parents[1]
PARAMS_TEXT = default_params_path().read_text(encoding="utf-8")
PROFILE_TEXT = (ROOT / "hil" / "data" / "profiles" / "fd-1M-8M.toml").read_text(encoding="utf-8")
RUN_TEXT = "[monitor]\ntracking = { limit_m = 0.02 }\n"
CSV_TEXT = "t,X,Y,Z,alpha,beta,gamma\n0,0,0,2.5,0,0,0\n1,0,0,3.0,0,0,0\n"

# (what the file holds) -> (its bytes from a valid text, what the refusal must say)
BAD_BYTES: dict[str, tuple[Callable[[str], bytes], tuple[str, ...]]] = {
    "binary": (lambda t: bytes(range(256)) * 4, ("NUL byte", "binary")),
    "elf": (lambda t: b"\x7fELF\x02\x01\x01" + b"\x00" * 64, ("NUL byte", "line 1, column 8")),
    "utf16-le": (lambda t: t.encode("utf-16"), ("UTF-16 little-endian", "save it as UTF-8")),
    "utf16-be": (
        lambda t: b"\xfe\xff" + t.encode("utf-16-be"),
        ("UTF-16 big-endian", "save it as UTF-8"),
    ),
    "latin-1-comment": (
        lambda t: b"# caf\xe9 au lait\n" + t.encode(),
        ("not UTF-8 text", "byte 0xe9", "line 1, column 6", "save the file as UTF-8"),
    ),
    "bad-byte-late": (
        lambda t: t.encode() + b"# \xff\xfe\n",
        ("not UTF-8 text", "byte 0xff"),
    ),
    "truncated-utf8": (lambda t: t.encode() + "# é".encode()[:-1], ("not UTF-8 text",)),
    "too-large": (
        lambda t: b"#" * (MAX_CONFIG_BYTES + 1),
        (f"larger than {MAX_CONFIG_BYTES} bytes",),
    ),
}
NOT_TOML: dict[str, tuple[bytes, tuple[str, ...]]] = {
    "syntax": (b"this is [ not toml\n", ("not valid TOML", "line 1")),
    "nested-too-deeply": (b"a = " + b"[" * 50_000 + b"]" * 50_000, ("nested too deeply",)),
    "inline-tables-too-deep": (
        b"a = " + b"{b=" * 50_000 + b"1" + b"}" * 50_000,
        ("nested too deeply",),
    ),
    "control-character": (b"a = 1\x07\n", ("not valid TOML",)),
}


def _params(path: Path) -> object:
    return load_params(path)


def _profile(path: Path) -> object:
    return load_profile(path)


def _as_model(path: Path) -> object:
    return make_leg_units("as", {"params_path": str(path)})


LOADERS: dict[str, tuple[Callable[[Path], object], type[Exception], str, str]] = {
    "params": (_params, ParameterError, "parameter file", PARAMS_TEXT),
    "profile": (_profile, ConfigError, "profile file", PROFILE_TEXT),
    "run-config": (load_run_config, ConfigError, "run config", RUN_TEXT),
    "as-model": (_as_model, ParameterError, "parameter file", PARAMS_TEXT),
}


def _one_line(text: str) -> None:
    assert "\n" not in text and "\r" not in text, repr(text)
    assert "Traceback" not in text


@pytest.mark.parametrize("loader", sorted(LOADERS))
@pytest.mark.parametrize("case", sorted(BAD_BYTES))
def test_bad_bytes_are_one_line_naming_the_file(tmp_path: Path, loader: str, case: str) -> None:
    load, error, label, text = LOADERS[loader]
    make, fragments = BAD_BYTES[case]
    path = tmp_path / f"{case}.toml"
    path.write_bytes(make(text))
    with pytest.raises(error) as info:
        load(path)
    message = str(info.value)
    _one_line(message)
    assert f"{label} '{path}'" in message, message
    for fragment in fragments:
        assert fragment in message, message


@pytest.mark.parametrize("loader", sorted(LOADERS))
@pytest.mark.parametrize("case", sorted(NOT_TOML))
def test_not_toml_is_one_line_naming_the_file(tmp_path: Path, loader: str, case: str) -> None:
    load, error, label, _ = LOADERS[loader]
    data, fragments = NOT_TOML[case]
    path = tmp_path / "x.toml"
    path.write_bytes(data)
    with pytest.raises(error) as info:
        load(path)
    message = str(info.value)
    _one_line(message)
    assert f"{label} '{path}'" in message
    for fragment in fragments:
        assert fragment in message, message


@pytest.mark.parametrize("loader", sorted(LOADERS))
def test_a_directory_or_a_missing_file_is_refused(tmp_path: Path, loader: str) -> None:
    load, error, label, _ = LOADERS[loader]
    for path, why in ((tmp_path, "Is a directory"), (tmp_path / "nope.toml", "No such file")):
        with pytest.raises(error) as info:
            load(path)
        message = str(info.value)
        _one_line(message)
        assert f"{label} '{path}': cannot be read ({why}" in message, message


def test_an_endless_device_is_cut_at_the_limit() -> None:
    """/dev/zero would be read forever (and /dev/urandom fill the memory): one read of the
    limit plus a byte, then the refusal."""
    with pytest.raises(ParameterError, match=f"larger than {MAX_CONFIG_BYTES} bytes"):
        load_params("/dev/zero")


def test_empty_files(tmp_path: Path) -> None:
    """Empty is valid TOML: the run configuration is then all defaults; a parameter file or a
    profile lacks its schema_version (the first required key), named."""
    path = tmp_path / "empty.toml"
    path.write_bytes(b"")
    assert load_run_config(path) == {}
    with pytest.raises(ParameterError, match=r"empty\.toml: parameter 'schema_version': missing"):
        load_params(path)
    with pytest.raises(ConfigError, match=r"empty\.toml: profile field 'schema_version': missing"):
        load_profile(path)


def test_a_utf8_byte_order_mark_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + PARAMS_TEXT.encode())
    assert load_params(path).platform_mass_kg == load_params().platform_mass_kg
    assert read_toml(path, "parameter file")["schema_version"] == 1


def test_utf8_text_with_non_ascii_comments_loads(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("# Plattform für den Prüfstand, Ø 3 m\n" + PARAMS_TEXT, encoding="utf-8")
    assert load_params(path).name == "zhao-li-gao-simmechanics-demo"


@pytest.mark.parametrize("case", ["binary", "utf16-le", "latin-1-comment"])
def test_trajectory_csv_bytes(tmp_path: Path, case: str) -> None:
    make, fragments = BAD_BYTES[case]
    path = tmp_path / "t.csv"
    path.write_bytes(make(CSV_TEXT))
    with pytest.raises(TrajectoryError) as info:
        load_csv_trajectory(path)
    message = str(info.value)
    _one_line(message)
    assert f"trajectory file '{path}'" in message
    for fragment in fragments:
        assert fragment in message, message


def test_reader_errors_are_the_callers_class(tmp_path: Path) -> None:
    path = tmp_path / "x.toml"
    path.write_bytes(b"\xff")
    with pytest.raises(ConfigError):
        read_text(path, "thing")
    with pytest.raises(ParameterError):
        read_text(path, "thing", error=ParameterError)
    assert issubclass(ParameterError, PlantError) and issubclass(ConfigError, HilError)


# --- the commands: exit 2, one line, nothing created -----------------------------------------
def _bad(tmp_path: Path, case: str, text: str) -> Path:
    make, _ = BAD_BYTES[case]
    path = tmp_path / f"{case}.toml"
    path.write_bytes(make(text))
    return path


@pytest.mark.parametrize(
    ("option", "case", "text", "label"),
    [
        ("--params", "binary", PARAMS_TEXT, "parameter file"),
        ("--config", "utf16-le", RUN_TEXT, "run config"),
        ("--config", "latin-1-comment", RUN_TEXT, "run config"),
        ("--profile", "latin-1-comment", PROFILE_TEXT, "profile file"),
        ("--trajectory", "utf16-be", CSV_TEXT, "trajectory file"),
    ],
)
def test_demo_refuses_bad_bytes_with_exit_2_and_no_output(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    option: str,
    case: str,
    text: str,
    label: str,
) -> None:
    bad = _bad(tmp_path, case, text)
    out = tmp_path / "out"
    status = main(
        ["demo", "--out", str(out), "--no-plots", "--duration-s", "0.05", option, str(bad)]
    )
    err = capsys.readouterr().err
    assert status == 2
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil demo: error: "), err
    assert f"{label} '{bad}'" in lines[0]
    assert not out.exists()  # no output directory, no run.mcap


def test_run_and_emulate_refuse_bad_bytes_before_the_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _bad(tmp_path, "binary", PARAMS_TEXT)
    for command in ("run", "emulate"):
        record = tmp_path / f"{command}.mcap"
        status = main([command, "--params", str(bad), "--record", str(record)])
        err = capsys.readouterr().err
        assert status == 2 and len(err.splitlines()) == 1, err
        assert err.startswith(f"hil {command}: error: parameter file '{bad}'")
        assert not record.exists()


def test_busload_refuses_a_binary_profile(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _bad(tmp_path, "elf", PROFILE_TEXT)
    assert main(["busload", "--profile", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == [err.strip()] and f"profile file '{bad}'" in err


@pytest.mark.parametrize(
    ("option", "case", "text", "label"),
    [
        ("--params", "utf16-le", PARAMS_TEXT, "parameter file"),
        ("--config", "binary", RUN_TEXT, "run config"),
    ],
)
def test_python_m_hil_gives_one_line_and_exit_2(
    tmp_path: Path, option: str, case: str, text: str, label: str
) -> None:
    """The real process: no traceback reaches the terminal."""
    bad = _bad(tmp_path, case, text)
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "hil", "demo", "--out", str(out), option, str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and f"{label} '{bad}'" in lines[0], done.stderr
    assert "Traceback" not in done.stderr
    assert not out.exists()
