"""Exception hierarchy of :mod:`hil`: one root, specific subclasses.

Every message names what was wrong (file, message, signal or field), the value and the limit.
"""


class HilError(Exception):
    """Root of every error raised by :mod:`hil`."""


class ConfigError(HilError, ValueError):
    """A profile, a command-line option or a configured rate is invalid or over a budget."""


class ProtocolError(HilError):
    """The DBC cannot be loaded, or does not have the shape the codec relies on."""


class EncodeError(HilError, ValueError):
    """A value to be sent is outside its DBC range, or names no message/signal of the DBC.

    Out-of-range commands are a programming or configuration error: they are refused, never
    saturated silently.
    """


class KernelSyncError(HilError):
    """The SYNC cannot be handed to the kernel's broadcast manager (not SocketCAN, refused)."""


class LogDamagedError(HilError):
    """A log is damaged (or not a log of its format): the message gives the byte offset (or the
    frame), the region and what was read there, and what was read before it. The command line
    exits with status 1."""


class RunError(HilError):
    """The command started and failed on the way: a participant heard nothing for its
    timeout, a frame could not be sent, a child process died. Exit status 1 (the run failed),
    not 2 (a usage or configuration error)."""
