"""Exceptions of the servo controller.

Configuration and input problems (rig file, design file) raise :class:`ValueError`. Problems on
the bus raise a :class:`ServoError` subclass that names the servo. A signal during playback
raises :class:`PlaybackInterrupted`, a :class:`BaseException` so that no ``except Exception``
on the way swallows it before the servos are switched off.
"""

from __future__ import annotations

import signal

__all__ = [
    "ConfigMismatch",
    "DesignRefused",
    "PlaybackInterrupted",
    "ServoAlarm",
    "ServoCommError",
    "ServoError",
    "ServoPacketError",
    "ServoStateError",
]


class ServoError(Exception):
    """Base class of bus and servo failures."""

    torque_unconfirmed: tuple[int, ...] = ()
    """Servos whose torque could not be confirmed off while this error propagated (set by
    :class:`~.controller.ServoSession`); non-empty means: switch the servo power off."""

    torque_off_sent: bool = False
    """Whether torque off was sent to every servo while this error propagated (set by
    :class:`~.controller.ServoSession`); False: the error came before any session (a port
    that did not open, a scan), and this command switched no torque on."""

    no_answer: bool = False
    """Whether the error is a servo that did not answer its ping (at a session's start)."""
    none_confirmed: bool = False
    """Whether no servo at all confirmed torque off (set with ``torque_unconfirmed``)."""
    before_torque_on: bool = False
    """Whether the error came while a session was starting (checks, configuration), before it
    switched any torque on."""

    def __init__(self, message: str, servo_id: int | None = None) -> None:
        super().__init__(message)
        self.servo_id = servo_id
        """The servo concerned, if one."""


class ServoCommError(ServoError):
    """No valid reply (timeout or corrupt packet) after all retries, or the port failed."""

    def __init__(self, message: str, servo_id: int | None = None, result: int | None = None,
                 attempts: int = 0) -> None:
        super().__init__(message, servo_id)
        self.result = result
        """dynamixel-sdk communication result code (e.g. -3001 timeout, -3002 corrupt)."""
        self.attempts = attempts
        """How many times the transaction was tried."""


class ServoPacketError(ServoError):
    """The servo answered with an error in its status packet (e.g. access or data limit error)."""

    def __init__(self, message: str, servo_id: int | None = None, error: int = 0) -> None:
        super().__init__(message, servo_id)
        self.error = error
        """The status packet's error byte."""


class ServoAlarm(ServoError):
    """A servo raised its hardware alert (error byte bit 7); ``status`` is register 70."""

    def __init__(self, message: str, servo_id: int | None = None, status: int = 0) -> None:
        super().__init__(message, servo_id)
        self.status = status
        """Hardware Error Status (address 70) as read after the alert; -1 if it could not be read."""


class ConfigMismatch(ServoError):
    """A value written to a servo did not read back as written."""


class ServoStateError(ServoError):
    """A servo is in a state that forbids starting or going on (wrong model, hardware error, out
    of travel, too far from rest, not holding or not following its goal)."""


class DesignRefused(ValueError):
    """The design asks for more than the rig allows; nothing was sent to the servos.

    ``violations`` lists one message per (pose, string, limit).
    """

    def __init__(self, violations: list[str], source: str = "") -> None:
        head = f"{source}: " if source else ""
        shown = violations[:20]
        more = f"\n  ... and {len(violations) - 20} more" if len(violations) > 20 else ""
        super().__init__(
            f"{head}design refused, {len(violations)} limit violation(s), nothing was moved:\n  "
            + "\n  ".join(shown) + more)
        self.violations = list(violations)


class PlaybackInterrupted(BaseException):
    """Playback stopped by a signal (SIGINT / SIGTERM); the servos were switched off.

    ``torque_unconfirmed`` lists the servos whose torque could not be confirmed off.
    """

    torque_unconfirmed: tuple[int, ...] = ()
    """Servos whose torque could not be confirmed off (set by :class:`~.controller.ServoSession`)."""

    def __init__(self, signum: int) -> None:
        try:
            name = signal.Signals(signum).name
        except ValueError:
            name = str(signum)
        super().__init__(f"interrupted by {name}")
        self.signum = signum
        """The signal number."""
