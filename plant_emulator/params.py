"""The platform parameter file: loading and validation.

One TOML file is the single source of truth for a platform (geometry, masses, inertias, stroke,
drive limits, gravity). :func:`load_params` refuses a file with an unknown key, a wrong type or an
out-of-range value, naming the field, the value and the limit.

``[drive]`` holds the drive model (force limit, lag, measurement) and the CiA 402 behaviour of the
emulated drives: holding brake (engaged in every state but operation enabled; ``brake_hold_n``,
``brake_release_s``), the quick-stop / fault-reaction ramp (``quick_stop_decel_m_s2``) and the
watchdogs of operation enabled (``command_timeout_periods``, ``sync_timeout_periods``,
``abort_connection``). Those six keys are optional (defaults in :class:`DriveParams`).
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


ABORT_CONNECTION_OPTIONS: tuple[str, ...] = ("fault", "quick_stop")
"""What a drive does when its command or SYNC watchdog trips (CiA 402 0x6007 style)."""


@dataclass(frozen=True)
class DriveParams:
    """The drive model (:mod:`plant_emulator.drive`) and the CiA 402 drive behaviour
    (:mod:`plant_emulator.drive_state`, :mod:`plant_emulator.brake`). The fields after
    ``noise_seed`` are optional in the file; their defaults are the values below."""

    force_limit_n: float
    force_lag_s: float
    position_resolution_m: float
    velocity_resolution_m_s: float
    position_noise_m: float
    velocity_noise_m_s: float
    noise_seed: int
    brake_hold_n: float = 20000.0  # holding brake: largest force it holds before it slips
    brake_release_s: float = 0.002  # brake stays engaged this long after entering OE
    quick_stop_decel_m_s2: float = 2.0  # leg deceleration of the quick stop / fault reaction
    command_timeout_periods: int = 3  # consecutive SYNCs without a command -> abort
    sync_timeout_periods: int = 2  # consecutive periods without SYNC -> fault
    abort_connection: str = "fault"  # "fault" or "quick_stop" on a command timeout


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
        "brake_hold_n": float,
        "brake_release_s": float,
        "quick_stop_decel_m_s2": float,
        "command_timeout_periods": int,
        "sync_timeout_periods": int,
        "abort_connection": str,
    },
}
# Keys that may be left out: the default is the dataclass field's (files written before the
# CiA 402 drive behaviour keep loading).
_OPTIONAL: frozenset[str] = frozenset(
    {
        "drive.brake_hold_n",
        "drive.brake_release_s",
        "drive.quick_stop_decel_m_s2",
        "drive.command_timeout_periods",
        "drive.sync_timeout_periods",
        "drive.abort_connection",
    }
)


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
            if field in _OPTIONAL:
                continue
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


def _drive_behaviour(d: dict[str, Any]) -> dict[str, Any]:
    """The optional CiA 402 behaviour keys of ``[drive]`` (present ones validated)."""
    out: dict[str, Any] = {}
    if "brake_hold_n" in d:
        out["brake_hold_n"] = _positive("drive.brake_hold_n", d["brake_hold_n"])
    if "brake_release_s" in d:
        out["brake_release_s"] = _positive(
            "drive.brake_release_s", d["brake_release_s"], allow_zero=True
        )
    if "quick_stop_decel_m_s2" in d:
        out["quick_stop_decel_m_s2"] = _positive(
            "drive.quick_stop_decel_m_s2", d["quick_stop_decel_m_s2"]
        )
    for key in ("command_timeout_periods", "sync_timeout_periods"):
        if key in d:
            if d[key] < 1:
                raise _fail(f"drive.{key}", d[key], "is below the limit 1 (must be >= 1)")
            out[key] = int(d[key])
    if "abort_connection" in d:
        value = d["abort_connection"]
        if value not in ABORT_CONNECTION_OPTIONS:
            raise _fail(
                "drive.abort_connection", value, f"is not one of {list(ABORT_CONNECTION_OPTIONS)}"
            )
        out["abort_connection"] = value
    return out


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
        **_drive_behaviour(d),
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
