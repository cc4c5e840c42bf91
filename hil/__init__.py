"""Hardware-in-the-loop controller bridge over CAN for six-legged Stewart platforms."""

from importlib.metadata import PackageNotFoundError, version

from hil.mf4_deferred import can_without_mf4

with can_without_mf4():  # python-can would import asammdf and pandas: see hil.mf4_deferred
    import can  # noqa: F401

from hil.errors import ConfigError, EncodeError, HilError, ProtocolError

try:
    __version__ = version("stewart-hil")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = ["ConfigError", "EncodeError", "HilError", "ProtocolError", "__version__"]
