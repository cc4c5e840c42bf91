"""Per-leg controllers: the paper's fully adaptive synchronized law ("fafs") and the PID baseline.

``make_leg_units(name, config, leg_count, period_s)`` builds one independent unit per leg; see
:mod:`hil.controllers.base` for the two-call cycle (``prepare`` then ``update``).
"""

from hil.controllers.base import (
    DEFAULT_PERIOD_S,
    ControllerConfigError,
    ControllerError,
    ControllerInputError,
    ControllerStateError,
    Desired,
    Exchange,
    LegUnit,
    Measurement,
    controller_names,
    make_leg_units,
    register_controller,
)

__all__ = [
    "DEFAULT_PERIOD_S",
    "ControllerConfigError",
    "ControllerError",
    "ControllerInputError",
    "ControllerStateError",
    "Desired",
    "Exchange",
    "LegUnit",
    "Measurement",
    "controller_names",
    "make_leg_units",
    "register_controller",
]
