"""The parameter file: the shipped platform loads; every kind of bad value is refused."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.platform.errors import ParameterError
from hil.platform.params import default_params_path, load_params, params_from_dict


def _raw() -> dict[str, Any]:
    return tomllib.loads(default_params_path().read_text())


def test_shipped_file_is_the_paper_platform() -> None:
    p = load_params()
    assert p.platform_mass_kg == 1216.9
    assert p.lower.mass_kg == 92.11 and p.upper.mass_kg == 51.81
    assert np.allclose(np.diag(p.platform_inertia_kg_m2), [304.48, 304.48, 608.46])
    # base joints on radius 3, top joints on radius 1 (platform frame)
    assert np.allclose(np.linalg.norm(p.base_joints_m[:, :2], axis=1), 3.0)
    assert np.allclose(np.linalg.norm(p.top_joints_m[:, :2], axis=1), 1.0)


def _refused(mutate: Any, *fragments: str) -> None:
    data = copy.deepcopy(_raw())
    mutate(data)
    with pytest.raises(ParameterError) as info:
        params_from_dict(data)
    for frag in fragments:
        assert frag in str(info.value), str(info.value)


def test_unknown_key_is_refused() -> None:
    _refused(lambda d: d["platform"].update(masss_kg=1.0), "platform.masss_kg", "not a known key")


def test_wrong_type_is_refused() -> None:
    _refused(
        lambda d: d["platform"].update(mass_kg="heavy"), "platform.mass_kg", "'heavy'", "number"
    )
    _refused(lambda d: d["geometry"].update(home_pose=[0, 0, 2]), "geometry.home_pose", "6")


def test_negative_mass_is_refused() -> None:
    _refused(
        lambda d: d["leg"]["lower"].update(mass_kg=-92.11),
        "leg.lower.mass_kg",
        "-92.11",
        "minimum 0.001",
    )


def test_non_positive_definite_inertia_is_refused() -> None:
    bad = [[304.48, 400.0, 0.0], [400.0, 304.48, 0.0], [0.0, 0.0, 608.46]]
    _refused(
        lambda d: d["platform"].update(inertia_kg_m2=bad),
        "platform.inertia_kg_m2",
        "positive definite",
    )
    _refused(lambda d: d["leg"]["upper"].update(inertia_kg_m2=[24.17, 24.17, -1.0]), "leg.upper")


def test_stroke_not_containing_home_is_refused() -> None:
    _refused(lambda d: d["stroke"].update(min_length_m=3.2), "stroke", "home pose", "3.153801")


def test_missing_key_is_refused() -> None:
    _refused(lambda d: d["drive"].pop("force_limit_n"), "drive.force_limit_n", "missing")


def test_another_file_can_be_used(tmp_path: Path) -> None:
    text = default_params_path().read_text().replace("mass_kg = 1216.9", "mass_kg = 500.0")
    path = tmp_path / "rig.toml"
    path.write_text(text)
    assert load_params(path).platform_mass_kg == 500.0


def test_unreadable_or_invalid_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match=r"nope\.toml"):
        load_params(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("this is [ not toml")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_params(bad)


_DRIVE_BEHAVIOUR = {
    "brake_hold_n": 20000.0,
    "brake_release_s": 0.002,
    "quick_stop_decel_m_s2": 2.0,
    "command_timeout_periods": 3,
    "sync_timeout_periods": 2,
    "abort_connection": "fault",
}


def test_drive_behaviour_keys_are_in_the_shipped_file() -> None:
    raw = _raw()["drive"]
    drive = load_params().drive
    for key, default in _DRIVE_BEHAVIOUR.items():
        assert raw[key] == default, key
        assert getattr(drive, key) == default, key


def test_drive_behaviour_keys_are_optional_with_their_defaults() -> None:
    data = copy.deepcopy(_raw())
    for key in _DRIVE_BEHAVIOUR:
        data["drive"].pop(key)
    data["drive"]["brake_hold_n"] = 1234.5  # one given, the others default
    drive = params_from_dict(data).drive
    assert drive.brake_hold_n == 1234.5
    for key, default in _DRIVE_BEHAVIOUR.items():
        if key != "brake_hold_n":
            assert getattr(drive, key) == default, key


@pytest.mark.parametrize(
    ("key", "value", "fragments"),
    [
        ("brake_hold_n", 0.0, ("minimum 1",)),
        ("brake_hold_n", "strong", ("'strong'", "number")),
        ("brake_release_s", -0.001, ("-0.001", "minimum 0")),
        ("quick_stop_decel_m_s2", -2.0, ("-2.0", "minimum 0.01")),
        ("command_timeout_periods", 0, ("0", "minimum 1")),
        ("command_timeout_periods", 2.5, ("2.5", "integer")),
        ("sync_timeout_periods", True, ("True", "integer")),
        ("sync_timeout_periods", -1, ("-1", "minimum 1")),
        ("abort_connection", "halt", ("'halt'", "fault", "quick_stop")),
        ("abort_connection", 1, ("1", "string")),
    ],
)
def test_bad_drive_behaviour_values_are_refused(
    key: str, value: object, fragments: tuple[str, ...]
) -> None:
    _refused(lambda d: d["drive"].update({key: value}), f"drive.{key}", *fragments)


def test_unknown_drive_key_is_still_refused() -> None:
    _refused(lambda d: d["drive"].update(brake_hold=1.0), "drive.brake_hold", "not a known key")
