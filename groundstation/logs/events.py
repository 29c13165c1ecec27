"""Mission events for the replay timeline and the report, from the logged messages.

Kinds (the operator jumps to them): ``target_selected``, ``descent_started``, ``hold``, ``abort``,
``collision``; plus ``state`` for every other mission-state transition and ``error`` for log events
at error level. Sources: :class:`~sewerdrone.messages.MissionState` transitions,
:class:`~sewerdrone.messages.LogEvent` (its ``event`` name when it is one of the kinds),
accepted :class:`~sewerdrone.messages.CommandAck` and :class:`~sewerdrone.messages.TargetReply`, and
the rising collision count of :class:`~sewerdrone.messages.SimTruth`. The same event reported by two
sources within :data:`DEDUP_S` is kept once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

from sewerdrone import messages as m

KINDS = ("target_selected", "descent_started", "hold", "abort", "collision", "state", "error")
DEDUP_S = 2.0
#: Message types that carry events (the replayer only decodes these to build the timeline).
EVENT_TYPES = ("MissionState", "LogEvent", "CommandAck", "TargetReply", "SimTruth")

_STATE_KIND = {
    m.MissionStateName.DESCEND: "descent_started",
    m.MissionStateName.HOLD: "hold",
    m.MissionStateName.ABORT: "abort",
}
_COMMAND_KIND = {
    m.CommandName.START_DESCENT: "descent_started",
    m.CommandName.HOLD: "hold",
    m.CommandName.ABORT: "abort",
}


@dataclass(frozen=True)
class Event:
    """One event: log time (ns), kind (one of :data:`KINDS`), a line of text, the drone."""

    t_ns: int
    kind: str
    text: str
    drone_id: str = ""

    def as_dict(self) -> dict:
        return {"t_ns": self.t_ns, "kind": self.kind, "text": self.text, "drone_id": self.drone_id}


class EventExtractor:
    """Feed ``(t_ns, key, message)`` in time order; collects :attr:`events`."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self._state: dict[str, m.MissionStateName] = {}
        self._target: dict[str, int] = {}
        self._collisions: dict[str, int] = {}
        self._last: dict[tuple[str, str], int] = {}

    def _emit(self, t_ns: int, kind: str, text: str, drone: str) -> Event | None:
        last = self._last.get((drone, kind))
        if last is not None and abs(t_ns - last) < DEDUP_S * 1e9 and kind != "state":
            return None
        self._last[(drone, kind)] = t_ns
        ev = Event(int(t_ns), kind, text, drone)
        self.events.append(ev)
        return ev

    def feed(self, t_ns: int, key: str, msg: Any) -> list[Event]:
        """Events this message adds (possibly none)."""
        try:
            drone = m.drone_id_of(key)
        except ValueError:
            drone = ""
        out = []

        def emit(kind: str, text: str) -> None:
            ev = self._emit(t_ns, kind, text, drone)
            if ev is not None:
                out.append(ev)

        if isinstance(msg, m.MissionState):
            prev = self._state.get(drone)
            if prev != msg.state:
                self._state[drone] = msg.state
                if prev is not None or msg.state != m.MissionStateName.IDLE:
                    kind = _STATE_KIND.get(msg.state, "state")
                    why = f": {msg.reason}" if msg.reason else ""
                    emit(kind, f"{(prev or msg.previous).value} → {msg.state.value}{why}")
            tid = msg.target_track_id
            if tid and self._target.get(drone) != tid:
                self._target[drone] = tid
                emit("target_selected", f"target #{tid}")
        elif isinstance(msg, m.TargetReply):
            if msg.accepted:
                self._target[drone] = msg.track_id or self._target.get(drone, 0)
                emit("target_selected", f"target #{msg.track_id} accepted")
        elif isinstance(msg, m.CommandAck):
            kind = _COMMAND_KIND.get(msg.command)
            if kind and msg.accepted:
                emit(kind, f"command {msg.command.value} accepted")
        elif isinstance(msg, m.LogEvent):
            if msg.event in KINDS and msg.event not in ("state", "error"):
                emit(msg.event, msg.message or msg.event)
            elif msg.level == m.LogLevel.ERROR:
                emit("error", f"{msg.node}: {msg.message}")
        elif isinstance(msg, m.SimTruth):
            before = self._collisions.get(drone, 0)
            if msg.collisions > before:
                emit("collision", msg.last_collision or f"collision #{msg.collisions}")
            self._collisions[drone] = max(before, msg.collisions)
        return out


def extract_events(items: Iterable[tuple[int, str, Any]]) -> list[Event]:
    """Events of ``(t_ns, key, message)`` items given in time order."""
    ex = EventExtractor()
    for t, k, msg in items:
        ex.feed(t, k, msg)
    return ex.events
