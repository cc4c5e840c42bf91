"""A run's configuration, checked whole before anything is created.

:func:`check_loop_config` validates a :class:`hil.runs.lockstep.LoopConfig`: its own numbers (the
command-line options ``--duration-s``, ``--rate-hz``, ``--substeps``, ``--blend-s`` map to them),
every file it names (bus profile, DBC, parameter file), the ``[monitor]``, ``[safe_stop]`` and
``[faults]`` tables, the controller's settings, and the rules that tie them together:

* ``duration_s >= 1 / rate_hz`` (at least one control cycle; a long run is bounded only by
  ``MAX_DURATION_S``: its memory does not grow with its length, README "Long runs");
* the plant's substep ``1 / (rate_hz x substeps) <= MAX_SUBSTEP_S`` (longer, and a braked
  platform's integration diverges: measured, runs at 6-7 Hz with one substep end in a
  singular constraint system);
* ``drive.force_limit_n`` at most what the DBC's ``force_n`` signal carries, and the stroke
  inside the DBC's ``position_m`` range (the drives must be able to report every length);
* ``monitor.velocity.limit_m_s`` at most the DBC's ``velocity_m_s`` range (a faster leg cannot
  be reported, so the check would never trip), ``monitor.tracking.limit_m`` at most the stroke
  span, ``2 x monitor.stroke.margin_m`` below the stroke span (else no length passes);
* a ``payload`` fault's resulting mass inside ``platform.mass_kg``'s range.

:class:`~hil.runs.lockstep.LoopConfig` calls it on construction (so ``hil demo`` refuses a bad
configuration before it creates its output directory) and :func:`hil.runs.lockstep.prepare` again
(a field may have been changed since). Every refusal is a :class:`~hil.errors.ConfigError` (or
the plant's ``ParameterError``) naming the field, the value and the limit; the ranges are the
README's schema tables.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.errors import ConfigError
from hil.platform.params import MAX_SEED
from hil.protocol.profiles import RANGES as PROFILE_RANGES
from hil.schema import MAX_DURATION_S, MAX_RUN_CYCLES, Field, show

if TYPE_CHECKING:
    from hil.platform.params import PlatformParams
    from hil.protocol.codec import Protocol
    from hil.protocol.profiles import Profile
    from hil.runs.lockstep import LoopConfig

MAX_SUBSTEPS = 100
MAX_SUBSTEP_S = 0.1
"""Longest plant integration substep, s (5 Hz with the default 2 substeps is the limit)."""
MAX_BLEND_S = 10.0

OPTIONS = {
    "duration_s": "--duration-s",
    "rate_hz": "--rate-hz",
    "substeps": "--substeps",
    "blend_s": "--blend-s",
}
"""The command-line option of each field (named in the refusal)."""

FIELDS: dict[str, Field] = {
    "duration_s": Field(
        float, minimum=0.0, maximum=MAX_DURATION_S, exclusive_minimum=True, doc="run length, s"
    ),
    "rate_hz": PROFILE_RANGES["cycle.rate_hz"],
    "substeps": Field(int, minimum=1, maximum=MAX_SUBSTEPS, doc="plant RK4 substeps per period"),
    "blend_s": Field(float, minimum=0.0, maximum=MAX_BLEND_S, doc="corner blend, s"),
    "frame_loss": Field(
        float, minimum=0.0, maximum=1.0, exclusive_maximum=True, doc="probability per frame"
    ),
    "frame_loss_seed": Field(int, minimum=0, maximum=MAX_SEED, doc="seed of the losses"),
    "kill_controller_at_cycle": Field(int, minimum=0, maximum=MAX_RUN_CYCLES, doc="cycle"),
}
"""The plausible range of each number of a :class:`~hil.runs.lockstep.LoopConfig`."""


def _fail(field: str, value: object, limit: str) -> ConfigError:
    option = OPTIONS.get(field)
    label = f"config '{field}'" + (f" ({option})" if option else "")
    return ConfigError(f"{label}: value {show(value)} {limit}")


@dataclass(frozen=True)
class CheckedConfig:
    """What the check loaded (and :func:`hil.runs.lockstep.prepare` reuses)."""

    profile: Profile
    protocol: Protocol
    params: PlatformParams
    plant_params: PlatformParams | None  # with ``plant_overrides``; None: ``params``


def check_fields(cfg: LoopConfig) -> None:
    """The config's own values (no file read): numbers in range, the right types."""
    for name, spec in FIELDS.items():
        value = getattr(cfg, name)
        if value is None and name in ("rate_hz", "kill_controller_at_cycle"):
            continue
        spec.check(name, value, _fail)
    if not isinstance(cfg.controller, str):
        raise _fail("controller", cfg.controller, "must be a controller name (a string)")
    if not isinstance(cfg.controller_config, Mapping):
        raise _fail("controller_config", cfg.controller_config, "must be a mapping")
    for name in ("monitor", "safe_stop", "plant_overrides"):
        if not isinstance(getattr(cfg, name), Mapping):
            raise _fail(name, getattr(cfg, name), "must be a table (a mapping)")
    if cfg.faults is not None and not isinstance(cfg.faults, Mapping):
        raise _fail("faults", cfg.faults, "must be a table (a mapping)")
    if not isinstance(cfg.stop_at_end, bool):
        raise _fail("stop_at_end", cfg.stop_at_end, "must be true or false")
    if cfg.initial_pose is not None:
        from hil.schema import as_number

        pose = cfg.initial_pose
        if (
            isinstance(pose, str | bytes)
            or not isinstance(pose, Sequence | np.ndarray)
            or len(pose) != 6
            or any(as_number(v) is None for v in pose)
        ):
            raise _fail("initial_pose", pose, "must be 6 finite numbers (X Y Z alpha beta gamma)")


def check_loop_config(cfg: LoopConfig) -> CheckedConfig:
    """Validate the whole run configuration (module docstring); returns what it loaded."""
    from hil.controllers.base import MODEL_PARAMS_KEY, is_model_based, make_leg_units
    from hil.node.monitor import SCHEMA as MONITOR_SCHEMA
    from hil.node.safe_stop import load_config
    from hil.platform.params import load_params
    from hil.protocol.busload import check_budget
    from hil.protocol.codec import Protocol
    from hil.protocol.profiles import load_profile
    from hil.schema import validate
    from plant_emulator.faults import FaultPlan, PayloadChange

    check_fields(cfg)
    monitor = validate(cfg.monitor, MONITOR_SCHEMA, "monitor.")
    load_config(cfg.safe_stop)
    profile = load_profile(cfg.profile)
    if cfg.rate_hz is not None:
        profile = profile.replace(rate_hz=cfg.rate_hz)
    cycles = cfg.duration_s * profile.rate_hz
    if cycles < 1.0:
        raise _fail(
            "duration_s",
            cfg.duration_s,
            f"must be >= one control period 1 / rate_hz = {profile.period_s:g} s",
        )
    substep_s = profile.period_s / cfg.substeps
    if substep_s > MAX_SUBSTEP_S:
        raise _fail(
            "substeps",
            cfg.substeps,
            f"at {profile.rate_hz:g} Hz gives a plant substep of {substep_s:.4g} s: "
            f"1 / (rate_hz x substeps) must be <= {MAX_SUBSTEP_S:g} s (use --substeps "
            f"{math.ceil(profile.period_s / MAX_SUBSTEP_S - 1e-9)} or more)",
        )
    protocol = Protocol.load(cfg.dbc_path)
    check_budget(profile, protocol=protocol)
    plan = None
    if cfg.faults:
        plan = FaultPlan.from_config(cfg.faults, period_s=profile.period_s, protocol=protocol)
    params = load_params(cfg.params_path)
    plant_params = None
    if cfg.plant_overrides:
        from hil.runs.lockstep import overridden_params

        plant_params = overridden_params(cfg.params_path, cfg.plant_overrides)
    for p in (params,) if plant_params is None else (params, plant_params):
        check_params_against_dbc(p, protocol, fd=profile.fd)
    check_monitor_against(monitor, params, protocol, fd=profile.fd)
    if plan is not None:
        spec = _platform_mass_range()
        plant = plant_params if plant_params is not None else params
        for fault in plan.faults:
            if isinstance(fault, PayloadChange) and fault.mass_factor is not None:
                mass = plant.platform_mass_kg * fault.mass_factor
                if not spec.minimum <= mass <= spec.maximum:  # type: ignore[operator]
                    raise ConfigError(
                        f"config 'faults.fault[{fault.index}].mass_factor': value "
                        f"{fault.mass_factor!r} x platform.mass_kg {plant.platform_mass_kg:g} = "
                        f"{mass:.6g} kg is outside platform.mass_kg's range {spec.range}"
                    )
    config = dict(cfg.controller_config)
    if is_model_based(cfg.controller) and cfg.params_path is not None:
        config.setdefault(MODEL_PARAMS_KEY, str(cfg.params_path))
    make_leg_units(cfg.controller, config, period_s=profile.period_s)  # refuses bad settings
    return CheckedConfig(profile, protocol, params, plant_params)


def _platform_mass_range() -> Field:
    from hil.platform.params import RANGES

    return RANGES["platform.mass_kg"]


def _signal_range(protocol: Protocol, message: str, signal: str) -> tuple[float, float]:
    sig = protocol.message(message.format(leg=protocol.legs[0])).signal(signal)
    return float(sig.minimum), float(sig.maximum)


def check_params_against_dbc(params: PlatformParams, protocol: Protocol, *, fd: bool) -> None:
    """The drives of ``params`` must fit the wire: force limit and stroke within the DBC's
    ``force_n`` and ``position_m`` ranges (read from the DBC, as the codec does)."""
    from hil.platform.errors import ParameterError
    from hil.protocol.codec import COMMAND, FEEDBACK, FEEDBACK_FD, UNIT

    lo, hi = _signal_range(protocol, UNIT if fd else COMMAND, "force_n")
    carried = min(hi, -lo)
    limit = params.drive.force_limit_n
    if limit > carried:
        raise ParameterError(
            f"{params.source}: parameter 'drive.force_limit_n': value {limit!r} is above what "
            f"the DBC's force_n signal carries ({lo:g} .. {hi:g} N): the limit is {carried:g}"
        )
    lo, hi = _signal_range(protocol, FEEDBACK_FD if fd else FEEDBACK, "position_m")
    smin, smax = params.stroke_min_m, params.stroke_max_m
    if smin < lo or smax > hi:
        raise ParameterError(
            f"{params.source}: parameter 'stroke': value {[smin, smax]!r} is outside the DBC's "
            f"position_m range [{lo:g}, {hi:g}] m: the drives could not report every length"
        )


def check_monitor_against(
    monitor: Mapping[str, Any], params: PlatformParams, protocol: Protocol, *, fd: bool
) -> None:
    """The monitor's thresholds against the stroke and the DBC (module docstring)."""
    from hil.protocol.codec import FEEDBACK, FEEDBACK_FD

    span = params.stroke_max_m - params.stroke_min_m
    margin = monitor["stroke"]["margin_m"]
    if not 2.0 * margin < span:
        raise ConfigError(
            f"config 'monitor.stroke.margin_m': value {margin!r} must be < half the stroke span "
            f"(stroke.max_length_m - stroke.min_length_m = {span:.6g} m): 2 x {margin!r} >= "
            f"{span:.6g}, so no leg length would pass"
        )
    tracking = monitor["tracking"]["limit_m"]
    if tracking > span:
        raise ConfigError(
            f"config 'monitor.tracking.limit_m': value {tracking!r} must be <= the stroke span "
            f"{span:.6g} m (a larger error is impossible: the check would never trip)"
        )
    lo, hi = _signal_range(protocol, FEEDBACK_FD if fd else FEEDBACK, "velocity_m_s")
    carried = min(hi, -lo)
    velocity = monitor["velocity"]["limit_m_s"]
    if velocity > carried:
        raise ConfigError(
            f"config 'monitor.velocity.limit_m_s': value {velocity!r} must be <= {carried:g}, "
            f"what the DBC's velocity_m_s signal carries ({lo:g} .. {hi:g} m/s): a faster leg "
            "cannot be reported, so the check would never trip"
        )
