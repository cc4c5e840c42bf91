"""The run's configuration is checked whole before anything is created (hil/runs/run_config.py).

The run's own numbers (``--duration-s``, ``--rate-hz``, ``--substeps``, ``--blend-s``, the
frame-loss experiment), the rules across the files (DBC, stroke, monitor), and the commands: a
refused configuration is one stderr line, exit status 2, and no output directory, no
``run.mcap``, no ``--record`` file.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.platform.errors import ParameterError
from hil.platform.params import default_params_path
from hil.runs.lockstep import LoopConfig, prepare
from hil.runs.run_config import FIELDS, MAX_RUN_CYCLES

ROOT = Path(__file__).resolve().parents[1]
PARAMS_TEXT = default_params_path().read_text(encoding="utf-8")

_BAD: list[tuple[str, object, str]] = [
    ("duration_s", 0.0, "must be > 0"),
    ("duration_s", -6.0, "must be > 0"),
    ("duration_s", 1e9, "above the maximum 86400"),
    ("duration_s", math.nan, "must be finite"),
    ("duration_s", math.inf, "must be finite"),
    ("duration_s", "6", "must be a number"),
    ("rate_hz", 4.0, "below the minimum 5"),
    ("rate_hz", 1e5, "above the maximum 10000"),
    ("rate_hz", math.nan, "must be finite"),
    ("rate_hz", -1000.0, "below the minimum 5"),
    ("substeps", 0, "below the minimum 1"),
    ("substeps", 101, "above the maximum 100"),
    ("substeps", 2.0, "must be an integer"),
    ("substeps", True, "must be an integer"),
    ("blend_s", -0.01, "below the minimum 0"),
    ("blend_s", 11.0, "above the maximum 10"),
    ("blend_s", math.nan, "must be finite"),
    ("frame_loss", 1.0, "must be < 1"),
    ("frame_loss", -0.1, "below the minimum 0"),
    ("frame_loss_seed", -1, "below the minimum 0"),
    ("frame_loss_seed", 2**32, "above the maximum 4294967295"),
    ("kill_controller_at_cycle", -1, "below the minimum 0"),
    ("kill_controller_at_cycle", MAX_RUN_CYCLES + 1, "above the maximum 8.64e8"),
]


@pytest.mark.parametrize(("field", "value", "says"), _BAD, ids=[f"{f}={v!r}" for f, v, _ in _BAD])
def test_the_runs_own_numbers(field: str, value: object, says: str) -> None:
    with pytest.raises(ConfigError) as info:
        LoopConfig(**{field: value})  # type: ignore[arg-type]
    message = str(info.value)
    assert message.startswith(f"config '{field}'") and says in message, message


def test_every_number_of_the_run_has_both_bounds() -> None:
    for name, spec in FIELDS.items():
        assert spec.minimum is not None and spec.maximum is not None, name


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"duration_s": 1e-4}, "must be >= one control period 1 / rate_hz = 0.001 s"),
        ({"rate_hz": 6.0, "substeps": 1}, "1 / (rate_hz x substeps) must be <= 0.1 s"),
        ({"rate_hz": 5.0, "substeps": 1}, "use --substeps 2 or more"),
        (
            {"monitor": {"stroke": {"margin_m": 0.76}}},
            "'monitor.stroke.margin_m': value 0.76 must be < half the stroke span",
        ),
        (
            {"monitor": {"tracking": {"limit_m": 2.0}}},
            "'monitor.tracking.limit_m': value 2.0 must be <= the stroke span 1.5 m",
        ),
        (
            {"monitor": {"velocity": {"limit_m_s": 5.0}}},
            "'monitor.velocity.limit_m_s': value 5.0 must be <= 4, what the DBC's velocity_m_s",
        ),
        (
            {"faults": {"fault": [{"kind": "payload", "cycle": 3, "mass_factor": 1000.0}]}},
            "mass_factor': value 1000.0 x platform.mass_kg 1216.9 = 1.2169e+06 kg is outside",
        ),
        ({"controller": "pid", "controller_config": {"Kd": -1.0}}, "pid config 'Kd'"),
        ({"controller": "nope"}, "controller 'nope' is not known"),
        ({"initial_pose": [0.0, 0.0, math.nan, 0.0, 0.0, 0.0]}, "6 finite numbers"),
    ],
)
def test_rules_across_fields_are_named(kwargs: dict[str, object], says: str) -> None:
    with pytest.raises(ConfigError) as info:
        LoopConfig(**kwargs)  # type: ignore[arg-type]
    assert says in str(info.value), str(info.value)


def test_a_day_long_run_is_accepted_and_a_longer_one_refused() -> None:
    LoopConfig(duration_s=86_400.0)  # 8.64e7 cycles at 1 kHz: memory is flat ("Long runs")
    with pytest.raises(ConfigError, match=r"above the maximum 86400"):
        LoopConfig(duration_s=86_400.1, rate_hz=250.0, profile="classical-1M")


@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        ({"drive.force_limit_n": 70000.0}, "above what the DBC's force_n signal carries"),
        ({"stroke.max_length_m": 6.5}, "outside the DBC's position_m range [2, 6] m"),
    ],
)
def test_the_drives_must_fit_the_dbc(overrides: dict[str, object], says: str) -> None:
    """Read from the DBC (force_n +/-60 kN, position_m 2..6 m): a drive the wire cannot carry
    was clamped silently (force) or never reported (position) before."""
    with pytest.raises(ParameterError) as info:
        LoopConfig(plant_overrides=overrides)
    assert says in str(info.value), str(info.value)


def test_a_parameter_file_beyond_the_dbc_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "big.toml"
    path.write_text(PARAMS_TEXT.replace("force_limit_n = 50000.0", "force_limit_n = 1e6"))
    with pytest.raises(ParameterError, match=r"big\.toml: parameter 'drive\.force_limit_n'"):
        LoopConfig(params_path=path)


def test_a_field_changed_after_construction_is_checked_by_prepare() -> None:
    cfg = LoopConfig(duration_s=0.05)
    cfg.duration_s = 1e9
    with pytest.raises(ConfigError, match=r"'duration_s' \(--duration-s\)"):
        prepare(cfg)


def test_the_minimum_rate_runs() -> None:
    """The lower limits are not absurd: 5 Hz with 2 substeps (the SocketCAN tier's rate)
    prepares and gives the expected number of cycles."""
    setup = prepare(LoopConfig(rate_hz=5.0, substeps=2, duration_s=2.0))
    assert setup.cycles == 11


# --- the commands -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--duration-s", "1e9"], "config 'duration_s' (--duration-s): value 1000000000.0"),
        (["--rate-hz", "4"], "config 'rate_hz' (--rate-hz): value 4.0 is below the minimum 5"),
        (["--substeps", "0"], "config 'substeps' (--substeps): value 0 is below the minimum 1"),
        (["--substeps", "1000"], "is above the maximum 100"),
        (["--blend-s", "nan"], "config 'blend_s' (--blend-s): value nan must be finite"),
        (["--controller", "pid", "--set", "Kp=1e300"], "pid config 'Kp': value 1e+300"),
        (["--set", "mu=1e999"], "fafs config 'mu': value inf must be finite"),
    ],
)
def test_demo_options_refused_with_exit_2_and_nothing_created(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], says: str
) -> None:
    out = tmp_path / "out"
    status = main(["demo", "--out", str(out), "--no-plots", *args])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and err.startswith("hil demo: error: ") and says in err, err
    assert not out.exists()


def test_a_run_config_breaking_a_cross_rule_creates_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "run.toml"
    config.write_text("[monitor]\nstroke = { margin_m = 0.8 }\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["demo", "--out", str(out), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "2 x 0.8 >= 1.5, so no leg length would pass" in err and err.count("\n") == 1
    assert not out.exists()


def test_a_negative_noise_seed_is_refused_before_the_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Was a ValueError traceback from numpy once the emulator started."""
    params = tmp_path / "p.toml"
    params.write_text(PARAMS_TEXT.replace("noise_seed = 0", "noise_seed = -1"), encoding="utf-8")
    for command in ("emulate", "run"):
        record = tmp_path / f"{command}.mcap"
        status = main([command, "--params", str(params), "--record", str(record)])
        err = capsys.readouterr().err
        assert status == 2, err
        assert "parameter 'drive.noise_seed': value -1 is below the minimum 0" in err
        assert err.count("\n") == 1 and not record.exists()


def test_compare_refuses_a_controller_setting_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    status = main(["compare", "--out", str(out), "--record", "--set", "pid.Kd=1e30"])
    err = capsys.readouterr().err
    assert status == 2 and "pid config 'Kd': value 1e+30 is above the maximum 1e9" in err, err
    assert not out.exists()


def test_python_m_hil_duration_cap_is_one_line(tmp_path: Path) -> None:
    """``--duration-s 1e9`` allocated terabytes before; now the real process says one line."""
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "hil", "demo", "--out", str(out), "--duration-s", "1e9"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "hil demo: error: config 'duration_s' (--duration-s): value 1000000000.0 is above the "
        "maximum 86400"
    ]
    assert not out.exists()
