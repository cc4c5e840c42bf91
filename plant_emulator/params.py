"""The platform parameter file: loading and validation.

One TOML file is the single source of truth for a platform (geometry, masses, inertias, stroke,
drive limits, gravity). :func:`load_params` refuses a file with an unknown key, a wrong type or an
out-of-range value, naming the field, the value and the limit.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from plant_emulator.errors import ParameterError

SCHEMA_VERSION = 1
DEFAULT_PARAMS_NAME = "paper_platform.toml"

FloatArray = NDArray[np.float64]


def default_params_path() -> Path:
    """Path of the shipped parameter file of the platform the paper simulated."""
    return Path(__file__).resolve().parent / "data" / DEFAULT_PARAMS_NAME


@dataclass(frozen=True)
class LegBody:
    """One of a leg's two rigid bodies (lower cylinder or upper piston)."""

    mass_kg: float
    inertia_transverse_kg_m2: float
    inertia_axial_kg_m2: float
    com_from_joint_m: float


@dataclass(frozen=True)
class DriveParams:
    force_limit_n: float
    force_lag_s: float
    position_resolution_m: float
    velocity_resolution_m_s: float
    position_noise_m: float
    velocity_noise_m_s: float
    noise_seed: int


@dataclass(frozen=True)
class PlatformParams:
    """Validated platform parameters (SI units throughout)."""

    name: str
    gravity_m_s2: FloatArray
    base_joints_m: FloatArray  # (6, 3) world frame
    top_joints_m: FloatArray  # (6, 3) platform frame, origin at the platform's centre of mass
    home_pose: FloatArray  # (6,) X Y Z alpha beta gamma
    platform_mass_kg: float
    platform_inertia_kg_m2: FloatArray  # (3, 3) about the centre of mass, platform frame
    lower: LegBody
    upper: LegBody
    stroke_min_m: float
    stroke_max_m: float
    drive: DriveParams
    source: str = "<memory>"


# --- schema -------------------------------------------------------------------------------
# Each table's allowed keys; a key outside these is refused (a typo must not pass silently).
_SCHEMA: dict[str, Any] = {
    "schema_version": int,
    "name": str,
    "environment": {"gravity_m_s2": "vec3"},
    "geometry": {"base_joints_m": "joints", "top_joints_m": "joints", "home_pose": "vec6"},
    "platform": {"mass_kg": float, "inertia_kg_m2": "mat3"},
    "leg": {
        "lower": {"mass_kg": float, "inertia_kg_m2": "vec3", "com_from_joint_m": float},
        "upper": {"mass_kg": float, "inertia_kg_m2": "vec3", "com_from_joint_m": float},
    },
    "stroke": {"min_length_m": float, "max_length_m": float},
    "drive": {
        "force_limit_n": float,
        "force_lag_s": float,
        "position_resolution_m": float,
        "velocity_resolution_m_s": float,
        "position_noise_m": float,
        "velocity_noise_m_s": float,
        "noise_seed": int,
    },
}


def _fail(field: str, value: object, limit: str) -> ParameterError:
    return ParameterError(f"parameter '{field}': value {value!r} {limit}")


def _check_types(data: dict[str, Any], schema: dict[str, Any], prefix: str) -> None:
    for key in data:
        if key not in schema:
            allowed = ", ".join(sorted(schema))
            raise _fail(f"{prefix}{key}", data[key], f"is not a known key (allowed: {allowed})")
    for key, kind in schema.items():
        field = f"{prefix}{key}"
        if key not in data:
            raise ParameterError(f"parameter '{field}': missing (required)")
        value = data[key]
        if isinstance(kind, dict):
            if not isinstance(value, dict):
                raise _fail(field, value, "must be a table")
            _check_types(value, kind, field + ".")
        elif kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise _fail(field, value, "must be a number")
            if not math.isfinite(float(value)):
                raise _fail(field, value, "must be finite")
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise _fail(field, value, "must be an integer")
        elif kind is str:
            if not isinstance(value, str):
                raise _fail(field, value, "must be a string")
        else:
            shape = {"vec3": (3,), "vec6": (6,), "mat3": (3, 3), "joints": (6, 3)}[kind]
            _array(field, value, shape)


def _array(field: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    def ok(v: object, dims: tuple[int, ...]) -> bool:
        if not dims:
            return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
        return isinstance(v, list) and len(v) == dims[0] and all(ok(x, dims[1:]) for x in v)

    if not ok(value, shape):
        dims = " x ".join(str(d) for d in shape)
        raise _fail(field, value, f"must be an array of {dims} finite numbers")
    return np.asarray(value, dtype=np.float64)


def _positive(field: str, value: float, *, allow_zero: bool = False) -> float:
    if value < 0 or (value == 0 and not allow_zero):
        limit = "is below the limit 0 (must be >= 0)" if allow_zero else "must be > 0"
        raise _fail(field, value, limit)
    return float(value)


def _leg_body(field: str, table: dict[str, Any]) -> LegBody:
    mass = _positive(f"{field}.mass_kg", table["mass_kg"])
    inertia = _array(f"{field}.inertia_kg_m2", table["inertia_kg_m2"], (3,))
    ixx, iyy, izz = (float(x) for x in inertia)
    if min(ixx, iyy, izz) <= 0:
        raise _fail(f"{field}.inertia_kg_m2", inertia.tolist(), "must be positive definite")
    if not math.isclose(ixx, iyy, rel_tol=1e-9):
        raise _fail(
            f"{field}.inertia_kg_m2",
            inertia.tolist(),
            "must be axisymmetric (Ixx == Iyy): the leg model neglects spin about the leg axis",
        )
    if ixx + iyy < izz or izz + ixx < iyy:
        raise _fail(f"{field}.inertia_kg_m2", inertia.tolist(), "violates the triangle inequality")
    com = _positive(f"{field}.com_from_joint_m", table["com_from_joint_m"], allow_zero=True)
    return LegBody(mass, ixx, izz, com)


def params_from_dict(data: dict[str, Any], source: str = "<memory>") -> PlatformParams:
    """Validate a parsed parameter table and build :class:`PlatformParams`."""
    from plant_emulator.kinematics import leg_lengths  # local: kinematics imports params types

    _check_types(data, _SCHEMA, "")
    if data["schema_version"] != SCHEMA_VERSION:
        raise _fail("schema_version", data["schema_version"], f"must be {SCHEMA_VERSION}")
    geo = data["geometry"]
    base = _array("geometry.base_joints_m", geo["base_joints_m"], (6, 3))
    top = _array("geometry.top_joints_m", geo["top_joints_m"], (6, 3))
    home = _array("geometry.home_pose", geo["home_pose"], (6,))
    plat = data["platform"]
    mass = _positive("platform.mass_kg", plat["mass_kg"])
    inertia = _array("platform.inertia_kg_m2", plat["inertia_kg_m2"], (3, 3))
    if not np.allclose(inertia, inertia.T, rtol=0, atol=1e-12 * max(1.0, np.abs(inertia).max())):
        raise _fail("platform.inertia_kg_m2", inertia.tolist(), "must be symmetric")
    eig = np.linalg.eigvalsh(inertia)
    if eig.min() <= 0:
        raise _fail(
            "platform.inertia_kg_m2",
            inertia.tolist(),
            f"must be positive definite (smallest eigenvalue {eig.min():.6g} <= 0)",
        )
    lower = _leg_body("leg.lower", data["leg"]["lower"])
    upper = _leg_body("leg.upper", data["leg"]["upper"])
    stroke = data["stroke"]
    smin = _positive("stroke.min_length_m", stroke["min_length_m"])
    smax = float(stroke["max_length_m"])
    if smax <= smin:
        raise _fail("stroke.max_length_m", smax, f"must be > stroke.min_length_m ({smin})")
    home_lengths = leg_lengths(base, top, home)
    for i, length in enumerate(home_lengths):
        if not smin <= length <= smax:
            raise _fail(
                "stroke",
                [smin, smax],
                f"does not contain the home pose: leg {i + 1} is {length:.6f} m long at home",
            )
    for name, body in (("leg.lower", lower), ("leg.upper", upper)):
        if body.com_from_joint_m > smin:
            raise _fail(
                f"{name}.com_from_joint_m",
                body.com_from_joint_m,
                f"exceeds the shortest leg length stroke.min_length_m = {smin}",
            )
    d = data["drive"]
    drive = DriveParams(
        force_limit_n=_positive("drive.force_limit_n", d["force_limit_n"]),
        force_lag_s=_positive("drive.force_lag_s", d["force_lag_s"], allow_zero=True),
        position_resolution_m=_positive(
            "drive.position_resolution_m", d["position_resolution_m"], allow_zero=True
        ),
        velocity_resolution_m_s=_positive(
            "drive.velocity_resolution_m_s", d["velocity_resolution_m_s"], allow_zero=True
        ),
        position_noise_m=_positive(
            "drive.position_noise_m", d["position_noise_m"], allow_zero=True
        ),
        velocity_noise_m_s=_positive(
            "drive.velocity_noise_m_s", d["velocity_noise_m_s"], allow_zero=True
        ),
        noise_seed=int(d["noise_seed"]),
    )
    return PlatformParams(
        name=data["name"],
        gravity_m_s2=_array("environment.gravity_m_s2", data["environment"]["gravity_m_s2"], (3,)),
        base_joints_m=base,
        top_joints_m=top,
        home_pose=home,
        platform_mass_kg=mass,
        platform_inertia_kg_m2=inertia,
        lower=lower,
        upper=upper,
        stroke_min_m=smin,
        stroke_max_m=smax,
        drive=drive,
        source=source,
    )


def load_params(path: str | Path | None = None) -> PlatformParams:
    """Load and validate a parameter file; ``None`` loads the shipped paper platform."""
    p = Path(path) if path is not None else default_params_path()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ParameterError(f"parameter file '{p}': cannot be read ({exc.strerror})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"parameter file '{p}': not valid TOML ({exc})") from exc
    try:
        return params_from_dict(data, source=str(p))
    except ParameterError as exc:
        raise ParameterError(f"{p}: {exc}") from None
