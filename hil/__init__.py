"""Hardware-in-the-loop controller bridge over CAN for six-legged Stewart platforms."""

from hil.errors import ConfigError, EncodeError, HilError, ProtocolError

__all__ = ["ConfigError", "EncodeError", "HilError", "ProtocolError"]
