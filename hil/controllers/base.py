"""Per-leg controller units, their bus exchange, configuration checks and the registry.

One :class:`LegUnit` per leg holds only its own state. A control cycle has two calls, in the
order the bus carries them (the exchange frame goes out before the force command):

1. ``exchange = unit.prepare(t_s, measurement, desired)``: the unit's own drive measurement
   ``(q_i, q_dot_i)`` and desired ``(q_i^d, q_dot_i^d, q_ddot_i^d)`` in, the unit's exchange
   values ``(c_i dq_i, d/dt(c_i dq_i))`` out, to be published for its two neighbours;
2. ``force_n = unit.update(neighbour_prev, neighbour_next)``: the exchanges of leg ``i-1`` and
   leg ``i+1`` (cyclic, as the paper's eq. (9) wraps ``n -> 1``) as received from the bus in,
   the leg force ``tau_i`` out (N, along the leg, positive extends the leg).

``q`` is the leg *length* in metres (the paper: "q is length of legs"; Assumption 2 needs
``q_i^d != 0``), not the extension from home.

The public methods own the checks (finite inputs, positive desired length, call order, finite
output); subclasses implement the private hooks :meth:`LegUnit._prepare` and
:meth:`LegUnit._update` only. Call order: ``prepare`` then ``update``; calling ``prepare`` again
before ``update`` abandons the pending cycle (nothing is integrated for it), ``update`` without
a pending ``prepare`` is refused. ``t_s`` must increase from one completed cycle to the next;
integration uses the fixed ``period_s`` (deterministic), not differences of ``t_s``.

Optional capability, for laws that are not decentralized (A-S control needs the whole
platform's state for its regressor): a unit class with ``needs_all_feedback = True`` is also
given every other leg's feedback of the cycle. Before ``prepare`` the node calls
``unit.observe(leg, measurement, desired)`` once for each other leg (1-based, in leg order),
with that leg's decoded FEEDBACK frame of the cycle (``None`` if it did not arrive) and its
desired values; and, first, ``unit.observe_command(leg, force_n)`` for every leg (its own
included) with the force commanded in the previous cycle as the bus carried it (``None`` if
the frame was not seen: the drive holds its last command). The unit keeps what it needs.
Other units never receive either call.

Controllers are looked up by name in a registry (:func:`make_leg_units`). Built-ins are
resolved lazily from :data:`_BUILTIN` (``"module:function"``) so importing this module has no
side effects; a plug-in may call :func:`register_controller` instead.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, TypeVar

from hil.errors import ConfigError, HilError
from hil.schema import as_number, format_number, show

DEFAULT_PERIOD_S = 0.001
"""Control period used when none is given: the 1 kHz cycle of the bridge."""


# --- errors -----------------------------------------------------------------------------------
class ControllerError(HilError):
    """Root of every error raised by :mod:`hil.controllers` (under the package root HilError)."""


class ControllerConfigError(ControllerError, ConfigError):
    """A controller name, configuration key or value is invalid (names field, value, limit)."""


class ControllerInputError(ControllerError, ValueError):
    """A measurement, desired value or neighbour exchange given to a unit is not usable."""


class ControllerStateError(ControllerError, RuntimeError):
    """Calls out of order, or the law produced a non-finite force (a fault to act on)."""


# --- per-cycle values -----------------------------------------------------------------------------
class Measurement(NamedTuple):
    """One drive's measurement: leg length (m) and leg velocity (m/s)."""

    q_m: float
    q_dot_m_s: float


class Desired(NamedTuple):
    """One leg's desired length q_i^d (m) and its first two time derivatives."""

    q_m: float
    q_dot_m_s: float
    q_ddot_m_s2: float


class Exchange(NamedTuple):
    """What a unit publishes for its neighbours each cycle.

    ``c_dq = c_i dq_i`` (the term of eq. (9); m when c_i is dimensionless) and
    ``c_dq_dot = d/dt (c_i dq_i) = c_dot_i dq_i + c_i dq_dot_i`` (m/s), the latter so that
    ``eps_dot`` and hence ``u_dot`` can be formed analytically rather than by differencing.
    """

    c_dq: float
    c_dq_dot: float


# --- the unit -----------------------------------------------------------------------------------
class LegUnit(ABC):
    """Controller of one leg. Holds only its own state; never sees another unit."""

    __slots__ = ("_leg_count", "_leg_index", "_pending", "_period_s", "_t_last_s", "_t_pending_s")

    controller_name: str = ""
    """Registry name (an immutable class constant, not state)."""

    needs_all_feedback: bool = False
    """True: the node also passes every other leg's feedback via :meth:`observe` (a constant)."""

    def __init__(self, leg_index: int, leg_count: int, period_s: float) -> None:
        if not 0 <= leg_index < leg_count:
            raise ControllerConfigError(
                f"leg_index: value {leg_index!r} outside 0 .. {leg_count - 1} (leg_count)"
            )
        self._leg_index = leg_index
        self._leg_count = leg_count
        self._period_s = _check_period(period_s)
        self._pending = False
        self._t_last_s = -math.inf
        self._t_pending_s = -math.inf

    @property
    def leg_index(self) -> int:
        """0-based leg index (the paper's leg ``i`` is ``leg_index + 1``)."""
        return self._leg_index

    @property
    def leg_count(self) -> int:
        return self._leg_count

    @property
    def period_s(self) -> float:
        return self._period_s

    def prepare(self, t_s: float, measurement: Measurement, desired: Desired) -> Exchange:
        """Take this cycle's measurement and desired values; return this unit's exchange."""
        try:
            q_m, q_dot_m_s = measurement
            qd_m, qd_dot_m_s, qd_ddot_m_s2 = desired
            # One finiteness test for all (a NaN or inf anywhere makes the sum non-finite).
            finite = math.isfinite(t_s + q_m + q_dot_m_s + qd_m + qd_dot_m_s + qd_ddot_m_s2)
        except (TypeError, ValueError) as exc:
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: measurement {measurement!r} / desired {desired!r} "
                "must be (q_m, q_dot_m_s) / (q_m, q_dot_m_s, q_ddot_m_s2) numbers"
            ) from exc
        if not finite:
            raise ControllerInputError(
                self._non_finite(
                    t_s=t_s,
                    q_m=q_m,
                    q_dot_m_s=q_dot_m_s,
                    qd_m=qd_m,
                    qd_dot_m_s=qd_dot_m_s,
                    qd_ddot_m_s2=qd_ddot_m_s2,
                )
            )
        if qd_m <= 0.0:
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: desired length q^d = {qd_m!r} m must be > 0 "
                "(Assumption 2: q^d nonzero; q is a leg length)"
            )
        if t_s <= self._t_last_s:
            raise ControllerStateError(
                f"leg {self._leg_index + 1}: t_s = {t_s!r} s does not advance past the last "
                f"completed cycle at {self._t_last_s!r} s"
            )
        exchange = self._prepare(q_m, q_dot_m_s, qd_m, qd_dot_m_s, qd_ddot_m_s2)
        self._t_pending_s = t_s
        self._pending = True
        return exchange

    def update(self, neighbour_prev: Exchange, neighbour_next: Exchange) -> float:
        """Take the exchanges of leg i-1 and leg i+1; return the force tau_i (N)."""
        if not self._pending:
            raise ControllerStateError(
                f"leg {self._leg_index + 1}: update() called without a pending prepare()"
            )
        try:
            p_dq, p_dq_dot = neighbour_prev
            n_dq, n_dq_dot = neighbour_next
            finite = math.isfinite(p_dq + p_dq_dot + n_dq + n_dq_dot)
        except (TypeError, ValueError) as exc:
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: neighbour exchanges {neighbour_prev!r}, "
                f"{neighbour_next!r} must be (c_dq, c_dq_dot) numbers"
            ) from exc
        if not finite:
            raise ControllerInputError(
                self._non_finite(
                    prev_c_dq=p_dq, prev_c_dq_dot=p_dq_dot, next_c_dq=n_dq, next_c_dq_dot=n_dq_dot
                )
            )
        force_n = self._update(p_dq, p_dq_dot, n_dq, n_dq_dot)
        self._pending = False
        self._t_last_s = self._t_pending_s
        if not math.isfinite(force_n):
            raise ControllerStateError(
                f"leg {self._leg_index + 1}: {self.controller_name} produced a non-finite force "
                f"{force_n!r} N at t = {self._t_pending_s!r} s; state {self.state()}"
            )
        return force_n

    def observe(self, leg: int, measurement: Measurement | None, desired: Desired) -> None:
        """Another leg's feedback of this cycle (``None``: its frame is missing) and desired
        values; only for units with ``needs_all_feedback`` (called before :meth:`prepare`)."""
        if not self.needs_all_feedback:
            raise ControllerStateError(
                f"leg {self._leg_index + 1}: {self.controller_name} does not take other legs' "
                "feedback (needs_all_feedback is False)"
            )
        if isinstance(leg, bool) or not isinstance(leg, int) or not 1 <= leg <= self._leg_count:
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: observed leg {leg!r} outside 1 .. {self._leg_count}"
            )
        if leg == self._leg_index + 1:
            raise ControllerInputError(
                f"leg {leg}: its own measurement comes through prepare(), not observe()"
            )
        try:
            qd_m, qd_dot_m_s, qd_ddot_m_s2 = desired
            wanted = Desired(float(qd_m), float(qd_dot_m_s), float(qd_ddot_m_s2))
            measured = (
                None if measurement is None else Measurement(*(float(v) for v in measurement))
            )
        except (TypeError, ValueError) as exc:
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: observed leg {leg}: measurement {measurement!r} / "
                f"desired {desired!r} must be (q_m, q_dot_m_s) / (q_m, q_dot_m_s, q_ddot_m_s2)"
            ) from exc
        if not all(math.isfinite(v) for v in (*wanted, *(measured or ()))):
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: observed leg {leg}: non-finite value in "
                f"measurement {measurement!r} / desired {desired!r}"
            )
        self._observe(leg, measured, wanted)

    def observe_command(self, leg: int, force_n: float | None) -> None:
        """The force leg ``leg`` was commanded in the previous cycle, as the bus carried it
        (``None``: not seen); only for units with ``needs_all_feedback``."""
        if not self.needs_all_feedback:
            raise ControllerStateError(
                f"leg {self._leg_index + 1}: {self.controller_name} does not take the legs' "
                "commands (needs_all_feedback is False)"
            )
        if isinstance(leg, bool) or not isinstance(leg, int) or not 1 <= leg <= self._leg_count:
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: commanded leg {leg!r} outside 1 .. {self._leg_count}"
            )
        if force_n is not None and not (
            isinstance(force_n, int | float) and math.isfinite(force_n)
        ):
            raise ControllerInputError(
                f"leg {self._leg_index + 1}: command of leg {leg}: force {force_n!r} must be a "
                "finite number or None"
            )
        self._observe_command(leg, None if force_n is None else float(force_n))

    def _observe_command(  # noqa: B027 - optional hook, as _observe
        self, leg: int, force_n: float | None
    ) -> None:
        """Keep a leg's last command (units with ``needs_all_feedback`` override this)."""

    def _observe(  # noqa: B027 - an optional hook: only needs_all_feedback units override it
        self, leg: int, measurement: Measurement | None, desired: Desired
    ) -> None:
        """Keep another leg's values (units with ``needs_all_feedback`` override this)."""

    def state(self) -> dict[str, float]:
        """Named internal values for logging (a fresh dict; mutating it changes nothing)."""
        return {"t_s": self._t_last_s, **self._state()}

    def adaptive_gains(self) -> Mapping[str, float]:
        """The adaptive gains the monitor bounds (``K_r_hat``, ``D_M_hat``, ``D_C_hat``,
        ``D_G_hat`` of eq. (22), those the unit has), with the values :meth:`state` gives.
        Default: :meth:`state` itself; a unit overrides it to skip building the whole dict."""
        return self.state()

    @abstractmethod
    def _prepare(
        self,
        q_m: float,
        q_dot_m_s: float,
        qd_m: float,
        qd_dot_m_s: float,
        qd_ddot_m_s2: float,
    ) -> Exchange:
        """Compute and keep this cycle's own quantities; return the exchange."""

    @abstractmethod
    def _update(
        self, prev_c_dq: float, prev_c_dq_dot: float, next_c_dq: float, next_c_dq_dot: float
    ) -> float:
        """Compute the force from the pending cycle and the neighbours; advance the state."""

    @abstractmethod
    def _state(self) -> dict[str, float]:
        """Values to log (in addition to ``t_s``)."""

    def _non_finite(self, **values: float) -> str:
        bad = ", ".join(f"{k} = {v!r}" for k, v in values.items() if not math.isfinite(v))
        return f"leg {self._leg_index + 1}: non-finite input ({bad}); every value must be finite"


def _check_period(period_s: float) -> float:
    if isinstance(period_s, bool) or not isinstance(period_s, int | float):
        raise ControllerConfigError(f"period_s: value {period_s!r} must be a number")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ControllerConfigError(f"period_s: value {period_s!r} must be finite and > 0")
    return float(period_s)


# --- configuration --------------------------------------------------------------------------
POSITIVE = "positive"
NONNEGATIVE = "nonnegative"


def gain(
    default: float | None,
    check: str = POSITIVE,
    *,
    maximum: float,
    minimum: float | None = None,
) -> Any:
    """Dataclass field for a numeric gain: ``check`` is :data:`POSITIVE` (range
    ``(0, maximum]``) or :data:`NONNEGATIVE` (``[0, maximum]``); every gain has a plausible
    ``maximum`` (the README's controller settings table), and a gain that is divided by (or
    inverted) a ``minimum`` > 0 instead (range ``[minimum, maximum]``).

    ``default=None`` makes the field optional (``None`` until given).
    """
    metadata: dict[str, Any] = {"check": check, "maximum": maximum}
    if minimum is not None:
        metadata["minimum"] = minimum
    return dataclasses.field(default=default, metadata=metadata)


def gain_range(f: dataclasses.Field[Any]) -> str:
    """The documented range of a :func:`gain` field, e.g. ``(0, 1e4]``."""
    from hil.schema import range_text

    if "minimum" in f.metadata:
        return range_text(f.metadata["minimum"], f.metadata["maximum"])
    positive = f.metadata.get("check", POSITIVE) == POSITIVE
    return range_text(0.0, f.metadata["maximum"], exclusive_minimum=positive)


def choice(default: str, *choices: str) -> Any:
    """Dataclass field that must be one of ``choices``."""
    return dataclasses.field(default=default, metadata={"choices": (default, *choices)})


def text(default: str) -> Any:
    """Dataclass field holding free text (e.g. a file path); must be a string."""
    return dataclasses.field(default=default, metadata={"text": True})


ConfigT = TypeVar("ConfigT")


def build_config(cls: type[ConfigT], controller: str, config: Mapping[str, object]) -> ConfigT:
    """Build the frozen config dataclass ``cls`` from a mapping, refusing bad input.

    Unknown keys, non-numbers, non-finite numbers and values outside the field's range are
    refused with a :class:`ControllerConfigError` naming the field, the value and the limit.
    Missing keys take the field's default.
    """
    if not isinstance(config, Mapping):
        raise ControllerConfigError(f"{controller} config: {config!r} must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in config:
        if key not in fields:
            raise ControllerConfigError(
                f"{controller} config '{key}': value {config[key]!r} is not a known key "
                f"(allowed: {', '.join(fields)})"
            )
    values: dict[str, object] = {}
    for name, f in fields.items():
        if name not in config:
            continue
        value = config[name]
        if f.metadata.get("text"):
            if not isinstance(value, str):
                raise ControllerConfigError(
                    f"{controller} config '{name}': value {show(value)} must be a string"
                )
            values[name] = value
            continue
        if "choices" in f.metadata:
            allowed = f.metadata["choices"]
            if value not in allowed:
                raise ControllerConfigError(
                    f"{controller} config '{name}': value {show(value)} is not one of {allowed}"
                )
            values[name] = value
            continue
        check = f.metadata.get("check", POSITIVE)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ControllerConfigError(
                f"{controller} config '{name}': value {show(value)} must be a number"
            )
        if as_number(value) is None:
            raise ControllerConfigError(
                f"{controller} config '{name}': value {show(value)} must be finite"
            )
        if check == POSITIVE and value <= 0:
            raise ControllerConfigError(
                f"{controller} config '{name}': value {show(value)} is at or below the limit 0 "
                "(must be > 0)"
            )
        if check == NONNEGATIVE and value < 0:
            raise ControllerConfigError(
                f"{controller} config '{name}': value {show(value)} is below the limit 0 "
                "(must be >= 0)"
            )
        minimum = f.metadata.get("minimum")
        if minimum is not None and value < minimum:
            raise ControllerConfigError(
                f"{controller} config '{name}': value {show(value)} is below the minimum "
                f"{format_number(minimum)}"
            )
        maximum = f.metadata.get("maximum")
        if maximum is not None and value > maximum:
            raise ControllerConfigError(
                f"{controller} config '{name}': value {show(value)} is above the maximum "
                f"{format_number(maximum)}"
            )
        values[name] = float(value)
    return cls(**values)


# --- registry -------------------------------------------------------------------------------------
UnitFactory = Callable[[Mapping[str, object], int, float], list[LegUnit]]
"""``factory(config, leg_count, period_s) -> units``; validates ``config`` itself."""

_BUILTIN: dict[str, str] = {
    "fafs": "hil.controllers.fafs:make_units",
    "pid": "hil.controllers.pid:make_units",
    "ccc": "hil.controllers.ccc:make_units",
    "as": "hil.controllers.adaptive_sync:make_units",
}
MODEL_PARAMS_KEY = "params_path"
"""Config key through which a model-based controller gets the parameter file of its model."""
_MODEL_BASED: frozenset[str] = frozenset({"as"})
"""Built-ins whose config takes :data:`MODEL_PARAMS_KEY` (loop commands pass ``--params``)."""
_registered: dict[str, UnitFactory] = {}


def register_controller(name: str, factory: UnitFactory) -> None:
    """Add a controller under ``name`` (refuses a name already taken)."""
    if not name or name in _BUILTIN or name in _registered:
        raise ControllerConfigError(f"controller name {name!r} is empty or already registered")
    _registered[name] = factory


def controller_names() -> tuple[str, ...]:
    """Names :func:`make_leg_units` accepts."""
    return tuple(sorted({*_BUILTIN, *_registered}))


def is_model_based(name: str) -> bool:
    """True if controller ``name`` takes its model's parameter file as ``params_path``."""
    return name in _MODEL_BASED


def _factory(name: str) -> UnitFactory:
    if name in _registered:
        return _registered[name]
    if name in _BUILTIN:
        module, _, attr = _BUILTIN[name].partition(":")
        factory: UnitFactory = getattr(importlib.import_module(module), attr)
        return factory
    raise ControllerConfigError(
        f"controller {name!r} is not known (known: {', '.join(controller_names())})"
    )


def make_leg_units(
    name: str,
    config: Mapping[str, object] | None = None,
    leg_count: int = 6,
    period_s: float = DEFAULT_PERIOD_S,
) -> list[LegUnit]:
    """One independent unit per leg of controller ``name`` ("fafs", "as", "ccc", "pid", ...).

    ``config`` holds the controller's settings (see its config dataclass; missing keys take the
    paper's defaults). Each unit gets its own copy of everything; no two share a mutable object.
    """
    factory = _factory(name)
    if isinstance(leg_count, bool) or not isinstance(leg_count, int) or leg_count < 1:
        raise ControllerConfigError(f"leg_count: value {leg_count!r} must be an integer >= 1")
    period = _check_period(period_s)
    return factory({} if config is None else config, leg_count, period)
