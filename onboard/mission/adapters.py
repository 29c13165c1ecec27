"""The mission's link adapters: what it declares on the link (queryables, subscriptions, liveliness) and
turns into plain inputs, and the outbox through which everything it publishes leaves.

Callbacks run on the link's threads: they validate and record, never block. Messages are queued under
the adapter's lock and published by :meth:`MissionLink.flush` (from the tick, or after a command), so
the state machine never waits on the network and a link failure never stops it.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any, Callable

import numpy as np

from sewerdrone import messages
from sewerdrone.messages import Header, Keys, LogEvent, LogLevel, key

log = logging.getLogger(__name__)


class TrackingWatch:
    """Watches the tracking camera cheaply (a sparse subsample): a black or flat frame is no frame for
    the detector and the visual odometry."""

    def __init__(self) -> None:
        self.seen = False
        self.ok_s = -math.inf  # mission time of the last usable frame
        self.bad = ""  # why the last frame was unusable

    def reset(self) -> None:
        self.__init__()

    def on_image(self, msg: Any, now_s: float) -> None:
        if not isinstance(msg, messages.Image):
            return
        try:
            arr = messages.image_to_array(msg)
        except Exception as exc:  # a bad frame is an unusable frame, not a crash
            self.bad = f"undecodable tracking frame: {exc}"
            self.seen = True
            return
        sub = np.asarray(arr[::16, ::16], dtype=float)
        self.seen = True
        if sub.size == 0 or not np.all(np.isfinite(sub)):
            self.bad = "tracking frame empty or not finite"
        elif float(sub.std()) < 2.0 and float(sub.mean()) < 20.0:
            self.bad = "tracking camera blacked out"
        elif float(sub.std()) < 1.0:
            self.bad = "tracking frames are flat (no texture)"
        else:
            self.bad = ""
            self.ok_s = now_s


class CameraStandby:
    """Asks the cameras for their standby rate while the mission's state does not need their frames: the
    bottom ToF camera until the approach and after landing, the tracking camera on the ground and inside
    the shaft. A liveliness token under ``Keys.TOF_STANDBY`` / ``Keys.TRACKING_STANDBY`` per camera while
    it may rest; no token (no mission, a crash, any state not listed): full rate. Fewer frames where
    nobody reads them save the drone's power (a ToF's illumination is its largest draw), its CPU, the
    link and the mission log (a ToF frame over the street is ~30 kB after compression, a tracking frame
    ~20 kB).

    ``sync(state)`` declares or undeclares the tokens from the mission's tick (never from a link callback).
    """

    #: states in which each camera may rest (mission state names)
    RESTS = {
        Keys.TOF_STANDBY: frozenset({"IDLE", "ARMING", "TAKEOFF", "SEARCH", "AWAIT_TARGET", "LANDED"}),
        Keys.TRACKING_STANDBY: frozenset({"IDLE", "ARMING", "LANDED", "DESCEND", "AT_BOTTOM", "ASCEND"}),
    }

    def __init__(self, link: Any, drone_id: str, holder: str = "mission") -> None:
        self.link = link
        self.drone_id = drone_id
        self.holder = holder
        self._tokens: dict[str, Any] = {}

    @property
    def resting(self) -> frozenset:
        """The standby keys now held."""
        return frozenset(self._tokens)

    def sync(self, state: Any) -> None:
        name = getattr(state, "value", state)
        for suffix, rests in self.RESTS.items():
            want = name in rests
            if want and suffix not in self._tokens:
                try:
                    self._tokens[suffix] = self.link.declare_token(key(self.drone_id, suffix) + "/" + self.holder)
                except Exception:
                    log.exception("declaring %s failed (the camera stays at full rate)", suffix)
            elif not want and suffix in self._tokens:
                self._close(suffix)

    def close(self) -> None:
        for suffix in list(self._tokens):
            self._close(suffix)

    def _close(self, suffix: str) -> None:
        tok = self._tokens.pop(suffix)
        try:
            tok.close()
        except Exception:
            log.exception("undeclaring %s failed", suffix)


class MissionLink:
    """The mission's side of the link.

    Parameters
    ----------
    link : Link
        Zenoh (product) or in-memory (tests).
    drone_id : str
    node : str
        The name events are logged under.
    clock : callable
        The mission's time (seconds) for the freshness of what arrives.
    on_command, on_target : callable
        ``(msg) -> reply`` for the command and target queryables (the reply is sent back).
    """

    def __init__(self, link: Any, drone_id: str, node: str, clock: Callable[[], float],
                 on_command: Callable[[Any], Any], on_target: Callable[[Any], Any],
                 clock_ns: Callable[[], int] | None = None) -> None:
        self.link = link
        # stamps of what the mission publishes: the process's capture clock (the simulated epoch clock in
        # lockstep runs), so a log holds one time base
        self.clock_ns = clock_ns or messages.now_ns
        self.drone_id = drone_id
        self.node = node
        self._clock = clock
        self._on_command_fn = on_command
        self._on_target_fn = on_target
        self._lock = threading.Lock()
        self._outbox: list[tuple[str, Any]] = []
        self._handles: list[Any] = []
        self._token: Any = None
        self.detections: Any = None
        self.detections_seen_s: float | None = None
        self.tracking = TrackingWatch()
        self.gs_seen = False
        self.gs_alive = False
        self._vs_count = 0
        self._rate_window: tuple[float, int] | None = None
        self._vs_rate_hz = 0.0
        self.standby = CameraStandby(link, drone_id)

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Declare the queryables, the liveliness token, and subscribe to detections, tracking frames and
        the ground station's liveliness."""
        d, ln = self.drone_id, self.link
        self._handles.append(ln.declare_queryable(key(d, Keys.COMMAND), lambda _k, m: self._reply(self._on_command_fn, m)))
        self._handles.append(ln.declare_queryable(key(d, Keys.TARGET), lambda _k, m: self._reply(self._on_target_fn, m)))
        self._handles.append(ln.subscribe(key(d, Keys.DETECTIONS), self._on_detections))
        self._handles.append(ln.subscribe(key(d, Keys.TRACKING_IMAGE), lambda _k, m: self.tracking.on_image(m, self._clock())))
        self._handles.append(ln.watch_liveliness(key(d, Keys.ALIVE + "/groundstation"), self._on_gs_liveliness))
        self._token = ln.declare_token(key(d, Keys.ALIVE + "/onboard"))

    def close(self) -> None:
        """Undeclare everything (before the link's session is closed)."""
        self.standby.close()
        handles, self._handles = self._handles, []
        if self._token is not None:
            handles.append(self._token)
            self._token = None
        for h in reversed(handles):
            try:
                h.close()
            except Exception:
                log.exception("closing a link handle failed")

    # -- link callbacks -----------------------------------------------------------------------

    def _reply(self, fn: Callable[[Any], Any], msg: Any) -> Any:
        try:
            return fn(msg)
        finally:
            self.flush()

    def _on_detections(self, _key: str, msg: Any) -> None:
        if isinstance(msg, messages.Detections):
            self.detections = msg
            self.detections_seen_s = self._clock()

    def _on_gs_liveliness(self, _key: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self.gs_seen = True
            self.gs_alive = bool(alive)

    # -- outbox -------------------------------------------------------------------------------

    def queue(self, suffix: str, msg: Any) -> None:
        """Queue ``msg`` for ``sewerdrone/<drone>/<suffix>``."""
        with self._lock:
            self._outbox.append((key(self.drone_id, suffix), msg))

    def log(self, level: LogLevel, event: str, message: str, node: str = "") -> None:
        self.queue(Keys.LOG, LogEvent(Header(self.clock_ns()), level, node or self.node, event, message))

    def flush(self) -> None:
        with self._lock:
            out, self._outbox = self._outbox, []
        for k, msg in out:
            try:
                self.link.publish(k, msg)
            except Exception:  # the link's failure must not stop the state machine
                log.exception("publishing on %s failed", k)

    @property
    def decode_errors(self) -> int:
        return int(getattr(self.link, "decode_errors", 0))

    # -- what the tick publishes besides the mission state --------------------------------------

    def vehicle_state(self, vs: messages.VehicleState, now_s: float) -> None:
        """Queue the autopilot's state (one per tick) and keep its rate for the health report."""
        self._vs_count += 1
        self.queue(Keys.VEHICLE_STATE, vs)
        if self._rate_window is None:
            self._rate_window = (now_s, self._vs_count)
            return
        t0, n0 = self._rate_window
        if now_s - t0 >= 2.0:
            self._vs_rate_hz = (self._vs_count - n0) / (now_s - t0)
            self._rate_window = (now_s, self._vs_count)

    def pump_status_texts(self, bridge: Any) -> None:
        """The autopilot's STATUSTEXTs as log events (node ``autopilot``)."""
        pop = getattr(bridge, "pop_status_texts", None)
        if pop is None:
            return
        for t in pop():
            level = LogLevel.ERROR if t.severity <= 3 else LogLevel.WARNING if t.severity == 4 else LogLevel.INFO
            self.log(level, "statustext", t.text, node="autopilot")

    def health(self, vs: messages.VehicleState, state: messages.MissionStateName, reason: str, *, ok: bool) -> None:
        """Queue the mission's Health."""
        detail = f"{state.value}: {reason}; autopilot {vs.mode or '?'}" + (
            "" if vs.connected else f", no heartbeat for {vs.heartbeat_age_s:.1f} s")
        if self.gs_seen and not self.gs_alive:
            detail += "; ground station link lost"
        self.queue(Keys.HEALTH + "/" + self.node, messages.Health(
            Header(self.clock_ns()), self.node, bool(ok), detail,
            (messages.StreamStat("vehicle_state", round(self._vs_rate_hz, 2), 0.0),), self.decode_errors))
