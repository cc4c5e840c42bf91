"""The platform parameter file: loading and validation.

One TOML file is the single source of truth for a platform (geometry, masses, inertias, stroke,
drive limits, gravity). :func:`load_params` refuses a file with an unknown key, a wrong type or an
out-of-range value, naming the field, the value and the limit. Every number has a plausible range
(:data:`RANGES`, the README's table; resolutions and noise relative to the stroke,
:data:`MEASUREMENT_MAX_FRACTION`), and a geometry whose legs are singular at the home pose
(Jacobian condition number above ``FK_MAX_CONDITION``) is refused: values the numerics would
choke on later (a singular matrix, a division by zero) never get past the loader. What the
file's bytes may be is :func:`hil.config_file.read_toml`'s (UTF-8 TOML, at most 1 MiB).

``[drive]`` holds the drive model (force limit, lag, measurement) and the CiA 402 behaviour of the
emulated drives: holding brake (engaged in every state but operation enabled; ``brake_hold_n``,
``brake_release_s``), the quick-stop / fault-reaction ramp (``quick_stop_decel_m_s2``) and the
watchdogs of operation enabled (``command_timeout_periods``, ``sync_timeout_periods``,
``abort_connection``). Those six keys are optional (defaults in :class:`DriveParams`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.config_file import read_toml
from hil.platform.errors import ParameterError
from hil.schema import Field, as_number, format_number, show, walk_tables

SCHEMA_VERSION = 1
DEFAULT_PARAMS_NAME = "paper_platform.toml"
MAX_SEED = 2**32 - 1
"""Largest seed of a random generator in a configuration (every seed is an integer >= 0)."""
MEASUREMENT_MAX_FRACTION = 0.01
"""A feedback resolution or noise (std) is at most this fraction of the stroke span
(``stroke.max_length_m - stroke.min_length_m``; per second for the velocity): coarser, and the
drive would report positions outside the stroke it measures."""
MAX_TILT_RAD = 1.2
"""|beta| beyond this is refused (a pose, the home pose): the fixed-axis angles are singular at
beta = +/- pi/2."""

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
    return ParameterError(f"parameter '{field}': value {show(value, 200)} {limit}")


def _between(lo: float, hi: float, doc: str, *, above: bool = False, kind: type = float) -> Field:
    return Field(kind, minimum=lo, maximum=hi, exclusive_minimum=above, doc=doc)


# --- ranges -------------------------------------------------------------------------------
# The plausible range of every number (README "Parameter file"): wide enough for any rig from a
# bench model to a flight simulator, narrow enough that the numerics stay well conditioned.
# Arrays: per element, except gravity (its magnitude) and the inertias (principal moments).
RANGES: dict[str, Field] = {
    "environment.gravity_m_s2": _between(0.0, 100.0, "magnitude |g|, m/s^2"),
    "geometry.base_joints_m": _between(-100.0, 100.0, "each coordinate, m"),
    "geometry.top_joints_m": _between(-100.0, 100.0, "each coordinate, m"),
    "geometry.home_pose[X,Y,Z]": _between(-100.0, 100.0, "m"),
    "geometry.home_pose[alpha,gamma]": _between(-math.pi, math.pi, "rad"),
    "geometry.home_pose[beta]": _between(-MAX_TILT_RAD, MAX_TILT_RAD, "rad"),
    "platform.mass_kg": _between(1e-3, 1e6, "kg"),
    "platform.inertia_kg_m2": _between(1e-6, 1e7, "each principal moment, kg m^2"),
    "leg.lower.mass_kg": _between(1e-3, 1e5, "kg"),
    "leg.upper.mass_kg": _between(1e-3, 1e5, "kg"),
    "leg.lower.inertia_kg_m2": _between(0.0, 1e6, "each moment, kg m^2", above=True),
    "leg.upper.inertia_kg_m2": _between(0.0, 1e6, "each moment, kg m^2", above=True),
    "leg.lower.com_from_joint_m": _between(0.0, 100.0, "m; <= stroke.min_length_m"),
    "leg.upper.com_from_joint_m": _between(0.0, 100.0, "m; <= stroke.min_length_m"),
    "stroke.min_length_m": _between(0.0, 100.0, "m", above=True),
    "stroke.max_length_m": _between(0.0, 100.0, "m; > stroke.min_length_m", above=True),
    "drive.force_limit_n": _between(1.0, 1e7, "N; <= the DBC's force_n range"),
    "drive.force_lag_s": _between(0.0, 1.0, "s"),
    "drive.position_resolution_m": _between(0.0, math.inf, "m; <= 1 % of the stroke span"),
    "drive.velocity_resolution_m_s": _between(0.0, math.inf, "m/s; <= 1 % of the span per s"),
    "drive.position_noise_m": _between(0.0, math.inf, "m; <= 1 % of the stroke span"),
    "drive.velocity_noise_m_s": _between(0.0, math.inf, "m/s; <= 1 % of the span per s"),
    "drive.noise_seed": _between(0, MAX_SEED, "seed", kind=int),
    "drive.brake_hold_n": _between(1.0, 1e7, "N"),
    "drive.brake_release_s": _between(0.0, 1.0, "s"),
    "drive.quick_stop_decel_m_s2": _between(0.01, 1000.0, "m/s^2"),
    "drive.command_timeout_periods": _between(1, 1000, "periods", kind=int),
    "drive.sync_timeout_periods": _between(1, 1000, "periods", kind=int),
}
_RELATIVE = (
    "drive.position_resolution_m",
    "drive.velocity_resolution_m_s",
    "drive.position_noise_m",
    "drive.velocity_noise_m_s",
)


def _in_range(field: str, value: Any, key: str | None = None) -> Any:
    """``value`` checked against ``RANGES[key or field]`` (the message names ``field``)."""
    return RANGES[key or field].check(field, value, _fail)


def _elements_in_range(field: str, values: NDArray[Any], key: str | None = None) -> None:
    spec = RANGES[key or field]
    for x in np.asarray(values, dtype=float).ravel():
        if not spec.minimum <= x <= spec.maximum:  # type: ignore[operator]
            raise _fail(
                field, np.asarray(values).tolist(), f"has {float(x)!r} outside {spec.range}"
            )


def _check_value(field: str, kind: Any, value: Any) -> None:
    """One value of the platform file against its kind (a type, or an array's shape name)."""
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(field, value, "must be a number")
        if as_number(value) is None:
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


def _missing(field: str) -> ParameterError:
    return ParameterError(f"parameter '{field}': missing (required)")


def _array(field: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    def ok(v: object, dims: tuple[int, ...]) -> bool:
        if not dims:
            return as_number(v) is not None
        return isinstance(v, list) and len(v) == dims[0] and all(ok(x, dims[1:]) for x in v)

    if not ok(value, shape):
        dims = " x ".join(str(d) for d in shape)
        raise _fail(field, value, f"must be an array of {dims} finite numbers")
    return np.asarray(value, dtype=np.float64)


def _leg_body(field: str, table: dict[str, Any]) -> LegBody:
    mass = _in_range(f"{field}.mass_kg", table["mass_kg"])
    inertia = _array(f"{field}.inertia_kg_m2", table["inertia_kg_m2"], (3,))
    ixx, iyy, izz = (float(x) for x in inertia)
    if min(ixx, iyy, izz) <= 0:
        raise _fail(f"{field}.inertia_kg_m2", inertia.tolist(), "must be positive definite")
    _elements_in_range(f"{field}.inertia_kg_m2", inertia)
    if not math.isclose(ixx, iyy, rel_tol=1e-9):
        raise _fail(
            f"{field}.inertia_kg_m2",
            inertia.tolist(),
            "must be axisymmetric (Ixx == Iyy): the leg model neglects spin about the leg axis",
        )
    if ixx + iyy < izz or izz + ixx < iyy:
        raise _fail(f"{field}.inertia_kg_m2", inertia.tolist(), "violates the triangle inequality")
    com = _in_range(f"{field}.com_from_joint_m", table["com_from_joint_m"])
    return LegBody(mass, ixx, izz, com)


def _drive_behaviour(d: dict[str, Any]) -> dict[str, Any]:
    """The optional CiA 402 behaviour keys of ``[drive]`` (present ones validated)."""
    out: dict[str, Any] = {}
    for key in (
        "brake_hold_n",
        "brake_release_s",
        "quick_stop_decel_m_s2",
        "command_timeout_periods",
        "sync_timeout_periods",
    ):
        if key in d:
            out[key] = _in_range(f"drive.{key}", d[key])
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
    from hil.platform.kinematics import leg_lengths  # local: kinematics imports params types

    walk_tables(
        data, _SCHEMA, "", leaf=_check_value, fail=_fail, missing=_missing, optional=_OPTIONAL
    )
    if data["schema_version"] != SCHEMA_VERSION:
        raise _fail("schema_version", data["schema_version"], f"must be {SCHEMA_VERSION}")
    gravity = _array("environment.gravity_m_s2", data["environment"]["gravity_m_s2"], (3,))
    with np.errstate(over="ignore"):  # 1e308 components: an inf magnitude, refused below
        g = float(np.linalg.norm(gravity))
    g_max = float(RANGES["environment.gravity_m_s2"].maximum)  # type: ignore[arg-type]
    if g > g_max:
        raise _fail(
            "environment.gravity_m_s2",
            gravity.tolist(),
            f"has the magnitude {g:.6g} m/s^2, above the maximum {format_number(g_max)}",
        )
    geo = data["geometry"]
    base = _array("geometry.base_joints_m", geo["base_joints_m"], (6, 3))
    top = _array("geometry.top_joints_m", geo["top_joints_m"], (6, 3))
    home = _array("geometry.home_pose", geo["home_pose"], (6,))
    _elements_in_range("geometry.base_joints_m", base)
    _elements_in_range("geometry.top_joints_m", top)
    _elements_in_range("geometry.home_pose", home[:3], "geometry.home_pose[X,Y,Z]")
    _elements_in_range("geometry.home_pose", home[[3, 5]], "geometry.home_pose[alpha,gamma]")
    _elements_in_range("geometry.home_pose", home[4:5], "geometry.home_pose[beta]")
    plat = data["platform"]
    mass = _in_range("platform.mass_kg", plat["mass_kg"])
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
    _elements_in_range("platform.inertia_kg_m2", eig)
    if eig.max() > eig.sum() - eig.max() + 1e-9 * eig.max():
        raise _fail(
            "platform.inertia_kg_m2",
            inertia.tolist(),
            "violates the triangle inequality of its principal moments "
            f"{np.round(eig, 6).tolist()} (largest <= sum of the other two)",
        )
    lower = _leg_body("leg.lower", data["leg"]["lower"])
    upper = _leg_body("leg.upper", data["leg"]["upper"])
    stroke = data["stroke"]
    smin = _in_range("stroke.min_length_m", stroke["min_length_m"])
    smax = _in_range("stroke.max_length_m", stroke["max_length_m"])
    if smax <= smin:
        raise _fail(
            "stroke.max_length_m", smax, f"must be > stroke.min_length_m: got {smax} <= {smin}"
        )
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
    _check_geometry(base, top, home)
    d = data["drive"]
    measurement = {key: _in_range(key, d[key.removeprefix("drive.")]) for key in _RELATIVE}
    span = smax - smin
    for key, value in measurement.items():
        limit = MEASUREMENT_MAX_FRACTION * span
        if value > limit:
            per = " per second" if key.endswith("_m_s") else ""
            raise _fail(
                key,
                value,
                f"is above {MEASUREMENT_MAX_FRACTION:.0%} of the stroke span{per} "
                f"(stroke.max_length_m - stroke.min_length_m = {span:.6g} m): the limit is "
                f"{limit:.6g}",
            )
    drive = DriveParams(
        force_limit_n=_in_range("drive.force_limit_n", d["force_limit_n"]),
        force_lag_s=_in_range("drive.force_lag_s", d["force_lag_s"]),
        position_resolution_m=measurement["drive.position_resolution_m"],
        velocity_resolution_m_s=measurement["drive.velocity_resolution_m_s"],
        position_noise_m=measurement["drive.position_noise_m"],
        velocity_noise_m_s=measurement["drive.velocity_noise_m_s"],
        noise_seed=_in_range("drive.noise_seed", d["noise_seed"]),
        **_drive_behaviour(d),
    )
    return PlatformParams(
        name=data["name"],
        gravity_m_s2=gravity,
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


def _check_geometry(base: FloatArray, top: FloatArray, home: FloatArray) -> None:
    """The legs' Jacobian at the home pose must be regular: a singular geometry (coincident
    joints, a flat or collapsed platform) would make every solve of the dynamics singular."""
    from hil.platform.kinematics import FK_MAX_CONDITION, Kinematics

    jac = Kinematics(base, top).jacobian(home)
    with np.errstate(all="ignore"):
        cond = float(np.linalg.cond(jac))
    if not math.isfinite(cond) or cond > FK_MAX_CONDITION:
        raise ParameterError(
            f"parameter 'geometry': the legs' Jacobian at geometry.home_pose has the condition "
            f"number {cond:.3g}, above the limit {FK_MAX_CONDITION:.0e}: the joints make a "
            "singular platform (coincident joints, or a flat or collapsed one)"
        )


def read_params_file(path: str | Path | None = None) -> dict[str, Any]:
    """The parsed TOML of a parameter file (``None``: the shipped one), not yet validated;
    bytes that are not UTF-8 TOML are refused with a :class:`ParameterError`."""
    p = Path(path) if path is not None else default_params_path()
    return read_toml(p, "parameter file", error=ParameterError)


def load_params(path: str | Path | None = None) -> PlatformParams:
    """Load and validate a parameter file; ``None`` loads the shipped paper platform."""
    p = Path(path) if path is not None else default_params_path()
    data = read_params_file(p)
    try:
        return params_from_dict(data, source=str(p))
    except ParameterError as exc:
        raise ParameterError(f"{p}: {exc}") from None
