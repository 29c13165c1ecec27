"""The project's exceptions. Third-party errors are translated into these at the boundary.

::

    SewerdroneError
    ├── DecodeError          a payload on the link is malformed, truncated, of the wrong version or type
    ├── SettingsError        a settings, scenario or calibration value is wrong (names the field)
    ├── LinkError            the Zenoh link failed
    │   └── LinkTimeout      a request got no reply in time
    │       └── NoReply      it ended early with none: nothing answers there, or a router refused it
    └── VehicleError         the autopilot refused or did not answer
        ├── CommandDenied    a MAVLink command was refused (which command and why)
        └── VehicleTimeout   no heartbeat / no ack in time
"""

from __future__ import annotations


class SewerdroneError(Exception):
    """Base of every exception the project raises on purpose."""


class DecodeError(SewerdroneError, ValueError):
    """A payload could not be decoded into a message; the text says what was wrong."""


class SettingsError(SewerdroneError, ValueError):
    """A settings, scenario or calibration value is invalid.

    Attributes
    ----------
    field : str
        Dotted name of the offending field (``"shaft.depth_m"``).
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class LinkError(SewerdroneError):
    """The Zenoh link failed (open, publish, query)."""


class LinkTimeout(LinkError, TimeoutError):
    """A request/reply got no reply within its timeout."""


class NoReply(LinkTimeout):
    """A request ended before its timeout without a reply: nothing answers on that key, or a router's
    access control refused the query (a fleet's ground station commanding a drone it may not)."""


class VehicleError(SewerdroneError):
    """The autopilot did something unexpected."""


class LinkNotOpen(VehicleError):
    """The MAVLink link is not open yet (or no longer): nothing was sent."""


class CommandDenied(VehicleError):
    """A MAVLink command was refused: ``CommandDenied(result, "arm", "reason")``."""

    def __init__(self, result: int | str, command: str, reason: str = "") -> None:
        text = f"{command} denied (result {result})" + (f": {reason}" if reason else "")
        super().__init__(text)
        self.result = result
        self.command = command
        self.reason = reason


class VehicleTimeout(VehicleError, TimeoutError):
    """No heartbeat or acknowledgement from the autopilot in time."""
