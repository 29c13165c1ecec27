"""What the ground station needs from a mission-log replay (the log helper implements it).

The app only calls these methods; it never reads a log itself. In replay the ``link`` given to
:func:`groundstation.api.app.create_app` is a Link-like object fed by the replay (subscribe and
watch_liveliness only), and commands and targets are refused with 409.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

MIN_SPEED = 0.25
MAX_SPEED = 16.0


@runtime_checkable
class ReplayControl(Protocol):
    """Transport controls of a replay.

    ``status()`` returns a dict with ``position_ns``, ``start_ns``, ``end_ns`` (int ns since the epoch),
    ``playing`` (bool), ``speed`` (float) and ``live`` (bool: False for a log); ``events()`` a list of
    dicts ``{t_ns, kind, text}`` for the timeline (transitions, faults, operator actions).
    ``set_speed`` accepts [0.25, 16]; ``seek`` a time within [start_ns, end_ns]; ``step`` a number of
    tracking frames (negative = backwards). Bad values raise ValueError naming the argument.
    """

    def play(self) -> None: ...

    def pause(self) -> None: ...

    def set_speed(self, x: float) -> None: ...

    def seek(self, t_ns: int) -> None: ...

    def step(self, n_frames: int) -> None: ...

    def status(self) -> dict[str, Any]: ...

    def events(self) -> list[dict[str, Any]]: ...
