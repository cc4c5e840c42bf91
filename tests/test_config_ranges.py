"""Every numeric key of every configuration has a range, checked at load, named when refused.

One parametrized battery per configuration kind (parameter file, bus profile, ``[monitor]``,
``[safe_stop]``, ``[faults]``, the run's own numbers, the controllers' settings): below the
minimum, above the maximum, NaN, inf, a wrong type; the seeds negative. Each refusal names the
field and the value. The values at the limits load, and the numerics hold there (a plant at
the extremes steps finitely). The README's schema tables state the same ranges as the code.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.controllers.adaptive_sync import AsConfig
from hil.controllers.base import ControllerConfigError, gain_range, make_leg_units
from hil.controllers.ccc import CccConfig
from hil.controllers.fafs import FafsConfig
from hil.controllers.pid import PidConfig
from hil.errors import ConfigError
from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
from hil.node.safe_stop import SCHEMA as SAFE_STOP_SCHEMA
from hil.platform.errors import ParameterError
from hil.platform.params import RANGES as PARAM_RANGES
from hil.platform.params import params_from_dict, read_params_file
from hil.protocol.codec import Protocol
from hil.protocol.profiles import RANGES as PROFILE_RANGES
from hil.protocol.profiles import load_profile, profile_from_dict, shipped_profile_names
from hil.runs.run_config import FIELDS as RUN_FIELDS
from hil.schema import Field, validate
from plant_emulator.faults import KIND_SCHEMAS, PLAN_SCHEMA, FaultPlan
from plant_emulator.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
PROTOCOL = Protocol.load()
RAW_PARAMS = read_params_file()


def _below(spec: Field) -> float:
    lo = spec.minimum
    assert lo is not None
    if spec.kind is int:
        return int(lo) - 1
    return lo - max(abs(lo) * 0.5, 1e-9) if lo != 0 else -1e-9


def _above(spec: Field) -> float:
    hi = spec.maximum
    assert hi is not None and math.isfinite(hi)
    if spec.kind is int:
        return int(hi) + 1
    return hi + max(abs(hi) * 0.5, 1e-9)


def _bad_values(spec: Field) -> list[tuple[str, object, tuple[str, ...]]]:
    """(case, value, what the refusal says) for one numeric field."""
    number = "must be an integer" if spec.kind is int else "must be a number"
    cases: list[tuple[str, object, tuple[str, ...]]] = [
        ("below", _below(spec), ("below the minimum", "must be >")),
        ("string", "1", (number,)),
        ("bool", True, (number,)),
    ]
    if spec.maximum is not None and math.isfinite(spec.maximum):
        cases.append(("above", _above(spec), ("above the maximum", "must be <")))
    if spec.kind is int:
        cases.append(("fraction", 1.5, (number,)))
    else:
        cases += [
            ("nan", math.nan, ("must be finite",)),
            ("inf", math.inf, ("must be finite",)),
            ("-inf", -math.inf, ("must be finite",)),
            ("huge-int", 10**400, ("must be finite",)),
        ]
    return cases


def _assert_refusal(message: str, field: str, value: object, alternatives: tuple[str, ...]) -> None:
    assert f"'{field}'" in message, message
    assert repr(value)[:40] in message or (isinstance(value, float) and math.isnan(value)), message
    assert any(a in message for a in alternatives), message
    assert "\n" not in message


def _set(data: dict[str, Any], dotted: str, value: object) -> None:
    *tables, leaf = dotted.split(".")
    for name in tables:
        data = data[name]
    data[leaf] = value


# --- the parameter file ---------------------------------------------------------------------
_PARAM_SCALARS = [
    key for key in PARAM_RANGES if "[" not in key and not key.endswith(("_joints_m", "_kg_m2"))
]
_PARAM_SCALARS.remove("environment.gravity_m_s2")
_PARAM_CASES = [
    (key, case, value, says)
    for key in _PARAM_SCALARS
    for case, value, says in _bad_values(PARAM_RANGES[key])
]


@pytest.mark.parametrize(
    ("key", "case", "value", "says"),
    _PARAM_CASES,
    ids=[f"{k}-{c}" for k, c, _, _ in _PARAM_CASES],
)
def test_parameter_file_numbers(key: str, case: str, value: object, says: tuple[str, ...]) -> None:
    data = copy.deepcopy(RAW_PARAMS)
    _set(data, key, value)
    with pytest.raises(ParameterError) as info:
        params_from_dict(data)
    _assert_refusal(str(info.value), key, value, says)


def test_the_drive_noise_seed_must_not_be_negative() -> None:
    data = copy.deepcopy(RAW_PARAMS)
    data["drive"]["noise_seed"] = -1  # numpy.random.default_rng(-1) raised a ValueError
    with pytest.raises(
        ParameterError, match=r"'drive\.noise_seed': value -1 is below the minimum 0"
    ):
        params_from_dict(data)


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("environment.gravity_m_s2", [0.0, 0.0, -1e6], "magnitude 1e+06 m/s^2, above the maximum"),
        ("environment.gravity_m_s2", [0.0, math.nan, -9.81], "finite numbers"),
        ("environment.gravity_m_s2", [0.0, 0.0, math.inf], "finite numbers"),
        ("environment.gravity_m_s2", [0.0, "0", -9.81], "finite numbers"),
        (
            "geometry.base_joints_m",
            [[1e3, 0.0, 0.0]] + [[3.0, float(i), 0.0] for i in range(5)],
            "outside [-100, 100]",
        ),
        ("geometry.home_pose", [0.0, 0.0, 200.0, 0.0, 0.0, 0.0], "outside [-100, 100]"),
        ("geometry.home_pose", [0.0, 0.0, 2.0, 4.0, 0.0, 0.0], "outside [-pi, pi]"),
        ("geometry.home_pose", [0.0, 0.0, 2.0, 0.0, 1.3, 0.0], "outside [-1.2, 1.2]"),
        ("geometry.home_pose", [0.0, 0.0, 2.0, 0.0, math.nan, 0.0], "finite numbers"),
        ("platform.inertia_kg_m2", [[1e8, 0, 0], [0, 1e8, 0], [0, 0, 1e8]], "outside [1e-6, 1e7]"),
        ("platform.inertia_kg_m2", [[1e-9, 0, 0], [0, 1e-9, 0], [0, 0, 1e-9]], "outside"),
        ("platform.inertia_kg_m2", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 3.0]], "triangle"),
        ("leg.lower.inertia_kg_m2", [2e6, 2e6, 1.0], "outside (0, 1e6]"),
        ("leg.upper.inertia_kg_m2", [1.0, 1.0, math.inf], "finite numbers"),
    ],
)
def test_parameter_file_arrays(key: str, value: object, says: str) -> None:
    data = copy.deepcopy(RAW_PARAMS)
    _set(data, key, value)
    with pytest.raises(ParameterError) as info:
        params_from_dict(data)
    message = str(info.value)
    assert f"'{key}'" in message and says in message, message


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({"stroke.max_length_m": 2.5}, "must be > stroke.min_length_m: got 2.5 <= 2.9"),
        ({"leg.lower.com_from_joint_m": 3.0}, "exceeds the shortest leg length"),
        ({"drive.position_resolution_m": 0.016}, "above 1% of the stroke span"),
        ({"drive.position_noise_m": 0.016}, "the limit is 0.015"),
        ({"drive.velocity_resolution_m_s": 0.02}, "stroke span per second"),
        ({"drive.velocity_noise_m_s": 0.02}, "stroke span per second"),
        ({"geometry.top_joints_m": [[0.5, 0.0, 0.0]] * 6}, "condition number"),
        ({"geometry.top_joints_m": [[0.0, 0.0, 0.0]] * 6}, "singular platform"),
    ],
)
def test_parameter_file_rules_across_fields(changes: dict[str, object], says: str) -> None:
    data = copy.deepcopy(RAW_PARAMS)
    for key, value in changes.items():
        _set(data, key, value)
    with pytest.raises(ParameterError) as info:
        params_from_dict(data)
    assert says in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("changes"),
    [
        {"platform.mass_kg": 1e-3, "platform.inertia_kg_m2": np.diag([1e-6] * 3).tolist()},
        {"platform.mass_kg": 1e6, "platform.inertia_kg_m2": np.diag([5e6, 5e6, 1e7]).tolist()},
        {"leg.lower.mass_kg": 1e5, "leg.upper.mass_kg": 1e5, "platform.mass_kg": 1e-3},
        {"leg.lower.mass_kg": 1e-3, "leg.upper.mass_kg": 1e-3},
        {"leg.lower.inertia_kg_m2": [1e6, 1e6, 1e6], "leg.upper.inertia_kg_m2": [1e-9] * 3},
        {"environment.gravity_m_s2": [0.0, 0.0, -100.0]},
        {"environment.gravity_m_s2": [0.0, 0.0, 0.0]},
        {"drive.force_limit_n": 1.0, "drive.brake_hold_n": 1e7, "drive.force_lag_s": 1.0},
        {"drive.position_resolution_m": 0.015, "drive.velocity_resolution_m_s": 0.015},
        {"drive.noise_seed": 2**32 - 1, "drive.quick_stop_decel_m_s2": 0.01},
        {"drive.command_timeout_periods": 1000, "drive.sync_timeout_periods": 1},
    ],
)
def test_the_limits_load_and_the_plant_steps_finitely(changes: dict[str, object]) -> None:
    """The ranges keep the numerics sound: at the limits the plant holds its equilibrium."""
    data = copy.deepcopy(RAW_PARAMS)
    for key, value in changes.items():
        _set(data, key, value)
    params = params_from_dict(data)
    plant = Plant(params, substeps=2)
    forces = plant.equilibrium_forces()
    for _ in range(50):
        plant.step(forces, 1e-3)
    assert np.all(np.isfinite(plant.pose)) and np.all(np.isfinite(forces))
    assert np.allclose(plant.pose, params.home_pose, atol=1e-6)


# --- bus profiles -----------------------------------------------------------------------------
def _profile_dict() -> dict[str, Any]:
    import tomllib

    path = ROOT / "hil" / "data" / "profiles" / "fd-1M-8M.toml"
    return tomllib.loads(path.read_text(encoding="utf-8"))


_PROFILE_CASES = [
    (key, case, value, says)
    for key, spec in PROFILE_RANGES.items()
    for case, value, says in _bad_values(spec)
]


@pytest.mark.parametrize(
    ("key", "case", "value", "says"),
    _PROFILE_CASES,
    ids=[f"{k}-{c}" for k, c, _, _ in _PROFILE_CASES],
)
def test_profile_numbers(key: str, case: str, value: object, says: tuple[str, ...]) -> None:
    data = _profile_dict()
    _set(data, key, value)
    if key == "bus.data_bitrate_bit_s" and case == "below":
        says = (*says, "must be >= bus.bitrate_bit_s")  # the cross rule comes first
    with pytest.raises(ConfigError) as info:
        profile_from_dict(data)
    _assert_refusal(str(info.value), key, value, says)


@pytest.mark.parametrize("rate", [4.9, 0.001, 1e5, math.nan, math.inf, -1.0])
def test_a_command_line_rate_goes_through_the_same_range(rate: float) -> None:
    with pytest.raises(ConfigError, match=r"'cycle\.rate_hz'"):
        load_profile("fd-1M-8M").replace(rate_hz=rate)


def test_shipped_profiles_and_parameter_file_load() -> None:
    for name in shipped_profile_names():
        profile = load_profile(name)
        assert PROFILE_RANGES["cycle.rate_hz"].minimum <= profile.rate_hz  # type: ignore[operator]
    params_from_dict(copy.deepcopy(RAW_PARAMS))


# --- [monitor], [safe_stop], [faults] ---------------------------------------------------------
def _numeric_fields(schema: dict[str, Any], prefix: str = "") -> list[tuple[str, Field]]:
    out: list[tuple[str, Field]] = []
    for key, spec in schema.items():
        if isinstance(spec, Field):
            if spec.kind in (int, float):
                out.append((f"{prefix}{key}", spec))
        else:
            out.extend(_numeric_fields(spec, f"{prefix}{key}."))
    return out


def _nest(dotted: str, value: object) -> dict[str, Any]:
    *tables, leaf = dotted.split(".")
    table: dict[str, Any] = {leaf: value}
    for name in reversed(tables):
        table = {name: table}
    return table


_TABLE_CASES = [
    (prefix, schema, key, case, value, says)
    for prefix, schema in (("monitor.", MONITOR_SCHEMA), ("safe_stop.", SAFE_STOP_SCHEMA))
    for key, spec in _numeric_fields(schema)
    for case, value, says in _bad_values(spec)
]


@pytest.mark.parametrize(
    ("prefix", "schema", "key", "case", "value", "says"),
    _TABLE_CASES,
    ids=[f"{p}{k}-{c}" for p, _, k, c, _, _ in _TABLE_CASES],
)
def test_monitor_and_safe_stop_numbers(
    prefix: str, schema: dict[str, Any], key: str, case: str, value: object, says: tuple[str, ...]
) -> None:
    with pytest.raises(ConfigError) as info:
        validate(_nest(key, value), schema, prefix)
    _assert_refusal(str(info.value), prefix + key, value, says)


def test_every_monitor_and_safe_stop_number_has_both_bounds() -> None:
    for key, spec in _numeric_fields(MONITOR_SCHEMA) + _numeric_fields(SAFE_STOP_SCHEMA):
        assert spec.minimum is not None and spec.maximum is not None, key


_FAULT_BASE: dict[str, dict[str, Any]] = {
    "drop": {"kind": "drop", "messages": ["FEEDBACK_FD_1"], "direction": "tx"},
    "delay": {"kind": "delay", "messages": ["UNIT_1"], "direction": "rx", "delay_periods": 2},
    "sensor_noise": {"kind": "sensor_noise", "leg": 1, "sigma_m": 1e-4},
    "payload": {"kind": "payload", "cycle": 3, "mass_factor": 1.5},
    "kill": {"kind": "kill", "cycle": 3},
}
_FAULT_CASES = [
    (kind, key, case, value, says)
    for kind, base in _FAULT_BASE.items()
    for key, spec in KIND_SCHEMAS[kind].items()
    if spec.kind in (int, float) and key != "leg"
    for case, value, says in _bad_values(spec)
]


@pytest.mark.parametrize(
    ("kind", "key", "case", "value", "says"),
    _FAULT_CASES,
    ids=[f"{k}.{key}-{c}" for k, key, c, _, _ in _FAULT_CASES],
)
def test_fault_numbers(
    kind: str, key: str, case: str, value: object, says: tuple[str, ...]
) -> None:
    fault = {**_FAULT_BASE[kind], key: value}
    if key == "mass_kg":
        fault.pop("mass_factor")
    with pytest.raises(ConfigError) as info:
        FaultPlan.from_config({"fault": [fault]}, period_s=1e-3, protocol=PROTOCOL)
    _assert_refusal(str(info.value), f"faults.fault[0].{key}", value, says)


@pytest.mark.parametrize("case", _bad_values(PLAN_SCHEMA["seed"]), ids=lambda c: c[0])
def test_the_fault_seed(case: tuple[str, object, tuple[str, ...]]) -> None:
    _, value, says = case
    with pytest.raises(ConfigError) as info:
        FaultPlan.from_config({"seed": value}, period_s=1e-3, protocol=PROTOCOL)
    _assert_refusal(str(info.value), "faults.seed", value, says)


def test_too_many_faults() -> None:
    with pytest.raises(ConfigError, match=r"'faults\.fault'.*more than 1000"):
        FaultPlan.from_config(
            {"fault": [_FAULT_BASE["kill"]] * 1001}, period_s=1e-3, protocol=PROTOCOL
        )


def test_every_fault_number_has_both_bounds() -> None:
    for kind, schema in KIND_SCHEMAS.items():
        for key, spec in schema.items():
            if spec.kind in (int, float) and key != "leg":  # leg: one of the DBC's legs
                assert spec.minimum is not None and spec.maximum is not None, (kind, key)


# --- the controllers' settings ----------------------------------------------------------------
_CONTROLLERS = {"fafs": FafsConfig, "ccc": CccConfig, "pid": PidConfig, "as": AsConfig}
_GAIN_CASES = [
    (name, f.name, case, value, says)
    for name, cls in _CONTROLLERS.items()
    for f in dataclasses.fields(cls)
    if "maximum" in f.metadata
    for case, value, says in _bad_values(
        Field(
            float,
            minimum=f.metadata.get("minimum", 0.0),
            maximum=f.metadata["maximum"],
            exclusive_minimum="minimum" not in f.metadata
            and f.metadata.get("check") != "nonnegative",
        )
    )
]


@pytest.mark.parametrize(
    ("name", "key", "case", "value", "says"),
    _GAIN_CASES,
    ids=[f"{n}.{k}-{c}" for n, k, c, _, _ in _GAIN_CASES],
)
def test_controller_settings(
    name: str, key: str, case: str, value: object, says: tuple[str, ...]
) -> None:
    says = (*says, "at or below the limit 0", "below the limit 0")
    config: dict[str, object] = {key: value}
    if key == "q0_m":
        config["coupling"] = "normalized"
    with pytest.raises(ControllerConfigError) as info:
        make_leg_units(name, config)
    _assert_refusal(str(info.value), key, value, says)


def test_controller_defaults_are_inside_their_ranges() -> None:
    for name, cls in _CONTROLLERS.items():
        make_leg_units(name, {})
        for f in dataclasses.fields(cls):
            if "maximum" in f.metadata and f.default is not None:
                assert 0 <= f.default <= f.metadata["maximum"], (name, f.name)


# --- the README states the same ranges ---------------------------------------------------------
def _section(title: str) -> str:
    start = README.index(title)
    end = README.find("\n### ", start + len(title))
    return README[start:end]


def _row(section: str, key: str) -> str:
    """The table row whose first cell names ``key`` (in backticks)."""
    for line in section.splitlines():
        if line.startswith("|"):
            first = line.split("|")[1]
            if re.search(rf"`{re.escape(key)}`", first):
                return line
    raise AssertionError(f"README: no table row for {key!r}")


def test_readme_parameter_table_states_the_code_ranges() -> None:
    section = _section("### Parameter file")
    for key, spec in PARAM_RANGES.items():
        row = _row(section, key.split("[")[0])
        expected = "1 % of the stroke span" if spec.maximum == math.inf else spec.range
        assert expected in row, (key, expected, row)


def test_readme_run_configuration_tables_state_the_code_ranges() -> None:
    section = _section("### The run configuration file")
    for key, spec in RUN_FIELDS.items():
        assert spec.range in _row(section, key), key
    for key, spec in _numeric_fields(MONITOR_SCHEMA):
        assert spec.range in _row(section, key), key
    for key, spec in _numeric_fields(SAFE_STOP_SCHEMA):
        assert spec.range in _row(section, key), key
    for kind, schema in KIND_SCHEMAS.items():
        for key, spec in schema.items():
            if spec.kind in (int, float) and key != "leg":
                assert spec.range in _row(section, key), (kind, key)
    assert f"`seed` int {PLAN_SCHEMA['seed'].range}" in section
    for key, spec in PROFILE_RANGES.items():
        assert spec.range in _row(section, key), key


def test_readme_controller_table_states_the_code_ranges() -> None:
    section = _section("### The run configuration file")
    for name, cls in _CONTROLLERS.items():
        row = _row(section, name)
        ranges: dict[str, str] = {}
        for part in row.split("|")[2].split(";"):
            keys = re.findall(r"`([A-Za-z_0-9]+)`", part)
            interval = re.search(r"[\[(][^\])]*[\])]", part)
            assert interval is not None, part
            ranges.update(dict.fromkeys(keys, interval.group(0)))
        for f in dataclasses.fields(cls):
            if "maximum" in f.metadata:
                assert ranges.get(f.name) == gain_range(f), (name, f.name, ranges.get(f.name))


def test_readme_run_configuration_example_loads(tmp_path: Path) -> None:
    from hil.runs.lockstep import LoopConfig, load_run_config

    section = _section("### The run configuration file")
    example = section.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "run.toml"
    path.write_text(example, encoding="utf-8")
    tables = load_run_config(path)
    LoopConfig(monitor=tables["monitor"], safe_stop=tables["safe_stop"], faults=tables["faults"])
