"""Exception hierarchy of the platform model and the plant emulator: one root, specific
subclasses (the model raises ``ParameterError`` and ``KinematicsError``, the emulator
``StateError``)."""


class PlantError(Exception):
    """Root of every error raised by :mod:`hil.platform` and :mod:`plant_emulator`."""


class ParameterError(PlantError, ValueError):
    """A parameter file or value is invalid; the message names field, value and limit."""


class KinematicsError(PlantError):
    """Forward kinematics did not converge, or a pose is at/near a singularity."""


class StateError(PlantError, ValueError):
    """A state or input given to the plant is malformed (shape, NaN, outside the stroke)."""
