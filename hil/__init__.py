"""Hardware-in-the-loop controller bridge over CAN for six-legged Stewart platforms."""

from importlib.metadata import PackageNotFoundError, version

from hil.errors import ConfigError, EncodeError, HilError, ProtocolError

try:
    __version__ = version("stewart-hil")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = ["ConfigError", "EncodeError", "HilError", "ProtocolError", "__version__"]
