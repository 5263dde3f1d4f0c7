"""
Exception tree of poppet_valve_ros.

Every error the package raises on purpose derives from :class:`ValveError`, and each
leaf also subclasses the builtin a caller would expect (``ValueError`` for bad
configuration, ``TimeoutError`` for timeouts), in the manner of ``can.exceptions`` and
``control.exception``.
"""


class ValveError(Exception):
    """Base class of every error raised on purpose by poppet_valve_ros."""


class ValveConfigError(ValveError, ValueError):
    """A parameter, table, file or argument is invalid; the message quotes value and range."""


class ValveCommError(ValveError):
    """A frame or message could not be sent, received or understood."""


class ValveTimeoutError(ValveError, TimeoutError):
    """An expected frame, message or event did not arrive in time."""
