"""Stewart platform plant: parameters, kinematics, coupled rigid-body dynamics, drive model.

Independent of CAN; the emulator node adds the bus around :class:`plant_emulator.plant.Plant`.
"""

from hil.platform.errors import KinematicsError, ParameterError, PlantError, StateError
from hil.platform.params import PlatformParams, default_params_path, load_params

__all__ = [
    "KinematicsError",
    "ParameterError",
    "PlantError",
    "PlatformParams",
    "StateError",
    "default_params_path",
    "load_params",
]
