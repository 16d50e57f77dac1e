"""The project's one error root, split by the phase in which a failure happens.

Every error raised on purpose by opspace-hil is an :class:`OpspaceError`; catch the phase you
can handle. Wrap lower-level exceptions with ``raise ... from exc`` so the cause stays visible.

* :class:`ConfigError`    - a configuration value is wrong (names the option and what is allowed)
* :class:`InitError`      - something could not be set up (bus, session, drive configuration)
* :class:`OperationError` - a running component failed (send failed, drive fault, lost peer)
* :class:`TimeoutError_`  - an expected answer did not come in time
* :class:`DecodeError`    - bytes from the wire or a message did not match the schema
"""

from __future__ import annotations


class OpspaceError(Exception):
    """Root of every deliberate opspace-hil error."""


class ConfigError(OpspaceError, ValueError):
    """A configuration value (file, option, argument) is invalid."""


class InitError(OpspaceError):
    """A component could not be initialised."""


class OperationError(OpspaceError):
    """A running component failed."""


class TimeoutError_(OpspaceError, TimeoutError):
    """An expected frame, message or state did not arrive in time."""


class DecodeError(OpspaceError, ValueError):
    """Bytes did not match the schema they claim; ``where`` says which frame or message."""

    def __init__(self, where: str, reason: str) -> None:
        super().__init__(f"{where}: {reason}")
        self.where = where
        self.reason = reason


class EncodeError(OpspaceError, ValueError):
    """A value cannot be put on the wire (NaN, wrong shape); nothing was sent."""
