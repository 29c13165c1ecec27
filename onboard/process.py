"""The onboard process: MAVLink bridge + detection node + descent node + mission, in one process.

:class:`OnboardProcess` opens the Zenoh link, starts the nodes and the mission at once (so the ground
station sees the drone and its state even before the autopilot answers), connects the bridge on a
background thread (retrying until the autopilot's heartbeat comes), and ticks the mission at
``tick_rate_hz`` (20 Hz) on the calling thread until stopped. Shutdown closes the mission and the nodes
(their Zenoh handles) before the bridge and the Zenoh session.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from onboard.mavlink_bridge import BridgeSettings, MavlinkBridge
from onboard.mission import Mission, MissionSettings
from sewerdrone.errors import SettingsError, VehicleError, VehicleTimeout
from sewerdrone.messages import CommandName, MissionStateName
from sewerdrone.settings import LinkSettings, check_range

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OnboardSettings:
    """What the onboard process runs: the autopilot's URL, the detector, the mission's tunables.

    ``auto`` takes off at start (once the autopilot answers) and searches; with ``mission.fixed_goal_xy``
    the drone flies to that goal without the detector. ``forward_vio``: the tracking camera's visual
    odometry goes on to the autopilot as ODOMETRY (:class:`onboard.vio.VioForwarder`).
    """

    mavlink_url: str = "udpin:0.0.0.0:14540"
    algorithm: str = "aamed"
    auto: bool = False
    detection: bool = True
    descent: bool = True
    forward_vio: bool = True
    tick_rate_hz: float = 20.0
    connect_retry_s: float = 2.0
    # OpenCV's own thread pool (0: OpenCV's default, one thread a core). The nodes already run one frame
    # each on their own threads; a pool under them spends CPU on hand-offs that the companion computer's
    # other work needs (measured: cv2.remap 1.61 ms of CPU on 2 threads, 1.14 ms on one).
    opencv_threads: int = 1
    mission: MissionSettings = field(default_factory=MissionSettings)
    bridge: BridgeSettings = field(default_factory=BridgeSettings)

    def __post_init__(self) -> None:
        if not isinstance(self.mavlink_url, str) or ":" not in self.mavlink_url and not self.mavlink_url.startswith("/"):
            raise SettingsError("onboard.mavlink_url", f"must be a pymavlink URL like 'udpin:0.0.0.0:14540', got {self.mavlink_url!r}")
        if self.algorithm not in ("aamed", "contour"):
            raise SettingsError("onboard.algorithm", f"must be 'aamed' or 'contour', got {self.algorithm!r}")
        check_range("onboard.tick_rate_hz", self.tick_rate_hz, 5.0, 100.0)
        check_range("onboard.connect_retry_s", self.connect_retry_s, 0.1, 60.0)
        if isinstance(self.opencv_threads, bool) or not isinstance(self.opencv_threads, int) or not 0 <= self.opencv_threads <= 256:
            raise SettingsError("onboard.opencv_threads", f"must be an integer in [0, 256] (0: OpenCV's default), got {self.opencv_threads!r}")


class OnboardProcess:
    """Everything that runs on the companion computer, wired together.

    Parameters
    ----------
    link_settings : LinkSettings
        How to join Zenoh (and the drone id).
    settings : OnboardSettings
    link : Link, optional
        An already open link (tests); by default a :class:`~sewerdrone.link.ZenohLink` is opened and
        closed by this process.
    clock, stamp_clock_ns : callable, optional
        Lockstep runs (``evaluation/evaluate.py``): seconds of a monotonic clock and epoch nanoseconds for
        stamps, given to the bridge and the nodes instead of the wall clock.
    lockstep : bool
        No bridge or node threads: the caller drives :meth:`pump` (MAVLink in and out, the nodes'
        pending frames) and :meth:`step` (the mission) itself, e.g. after every simulator step.
    """

    def __init__(
        self,
        link_settings: LinkSettings,
        settings: OnboardSettings = OnboardSettings(),
        *,
        link: Any = None,
        clock: Any = None,
        stamp_clock_ns: Any = None,
        lockstep: bool = False,
    ) -> None:
        if settings.opencv_threads:
            import cv2

            cv2.setNumThreads(settings.opencv_threads)
        self._clock = clock
        self._stamp_clock_ns = stamp_clock_ns
        self.lockstep = bool(lockstep)
        self.link_settings = link_settings
        self.settings = settings
        self.drone_id = link_settings.drone_id
        self._own_link = link is None
        self.link = link
        self.bridge: MavlinkBridge | None = None
        self.detection: Any = None
        self.descent: Any = None
        self.controller: Any = None
        self.mission: Mission | None = None
        self.vio: Any = None
        self.stop_event = threading.Event()
        self._connector: threading.Thread | None = None
        self._auto_done = False
        self._auto_retry_s = -math.inf  # the next auto take-off attempt (refused ones are retried)
        self._auto_last_reason = ""
        self.ticks = 0
        self.error = ""  # why the process stopped on its own (the link to the autopilot failed)

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> "OnboardProcess":
        """Open the link, start the nodes and the mission, start connecting to the autopilot."""
        s = self.settings
        if self.link is None:
            from sewerdrone.link import ZenohLink

            self.link = ZenohLink(self.link_settings)
        try:
            self.bridge = MavlinkBridge(
                s.mavlink_url, settings=s.bridge, clock=self._clock, stamp_clock_ns=self._stamp_clock_ns, threaded=not self.lockstep
            )
            if s.forward_vio:
                from onboard.vio import VioForwarder

                self.vio = VioForwarder(self.link, self.drone_id, self.bridge, clock=self._clock)
                self.vio.start()
            if s.detection:
                self.detection = self._start_detection()
            if s.descent:
                self.descent, self.controller = self._start_descent()
            self.mission = Mission(
                self.link,
                self.drone_id,
                self.bridge,
                detection=self.detection,
                descent=self.descent,
                controller=self.controller,
                settings=s.mission,
                vio=self.vio,
                clock_ns=self._stamp_clock_ns,
            )
            self.mission.start()
        except BaseException:
            self.close()
            raise
        self._connector = self.bridge.spawn(self._connect_loop, "onboard-connect")
        return self

    def _start_detection(self) -> Any:
        from onboard.detection.node import DetectionNode

        node = DetectionNode(
            self.link,
            self.drone_id,
            algorithm=self.settings.algorithm,
            max_distance_m=self.settings.mission.max_target_distance_m,
            geofence_radius_m=self.settings.mission.geofence_radius_m,
            clock=self._clock,
            clock_ns=self._stamp_clock_ns,
            threaded=not self.lockstep,
        )
        node.start()
        return node

    def _start_descent(self) -> tuple[Any, Any]:
        try:
            from onboard.descent.controller import DescentController
            from onboard.descent.node import DescentNode, DescentNodeParams
        except ImportError as exc:
            log.warning("descent node not available (%s): descending along the target's axis instead", exc)
            return None, None
        params = DescentNodeParams(plan_climb=self.settings.mission.climb_by_top_tof)
        node = DescentNode(self.link, self.drone_id, params=params, clock=self._clock, clock_ns=self._stamp_clock_ns,
                           threaded=not self.lockstep)
        node.start()
        return node, DescentController()  # its ControllerParams defaults (0.3 m/s, 0.5 s plan timeout)

    def _connect_loop(self) -> None:
        bridge = self.bridge
        url = self.settings.mavlink_url
        tries = 0
        while not self.stop_event.is_set():
            try:
                loss = bridge.connect(timeout_s=self.settings.connect_retry_s)
            except VehicleTimeout:
                tries += 1
                if tries == 1 or tries % 15 == 0:
                    log.warning("waiting for the autopilot's heartbeat on %s (%d s so far)", url, int(tries * self.settings.connect_retry_s))
                continue
            except VehicleError as exc:
                log.error("%s", exc)
                self.error = str(exc)
                self.stop_event.set()
                return
            log.info(
                "autopilot ready on %s; offboard loss after %s s: %s; position-loop gains %s; EKF2 %s",
                url, "?" if loss.timeout_s is None else f"{loss.timeout_s:.1f}", loss.action_name, bridge.xy_gains.summary(),
                bridge.ekf2.summary(),
            )
            return

    def run(self, *, duration_s: float | None = None) -> None:
        """Tick the mission at ``tick_rate_hz`` until :attr:`stop_event` is set (or ``duration_s``)."""
        import gc

        gc.collect()
        gc.freeze()  # the start-up's objects (modules, nodes, kernels) out of every later full collection
        period = 1.0 / self.settings.tick_rate_hz
        t_end = math.inf if duration_s is None else time.monotonic() + duration_s
        next_t = time.monotonic()
        while not self.stop_event.is_set() and time.monotonic() < t_end:
            self.step(time.monotonic())
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -1.0:  # a long stall: do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            self.stop_event.wait(max(0.0, delay))

    def pump(self, now_s: float | None = None, *, detection: bool = True) -> None:
        """Lockstep mode: the bridge's MAVLink in and out, then the nodes' newest pending frames (the
        detection node's only with ``detection``; its frame is dropped otherwise)."""
        if self.bridge is not None:
            self.bridge.pump(now_s)
        if self.detection is not None and hasattr(self.detection, "process_pending"):
            if detection:
                self.detection.process_pending()
        if self.descent is not None and hasattr(self.descent, "process_pending"):
            self.descent.process_pending()

    def step(self, now_s: float) -> None:
        """One tick: the mission's step, and the ``auto`` take-off once the autopilot answers."""
        mission = self.mission
        try:
            mission.tick(now_s)
        except Exception:  # one bad tick must not end the flight: log it, keep streaming and ticking
            log.exception("mission tick failed")
        self.ticks += 1
        if self.settings.auto and not self._auto_done and self.bridge is not None and self.bridge.connected:
            if mission.state != MissionStateName.IDLE:
                self._auto_done = True  # someone else started the flight
            elif now_s >= self._auto_retry_s:
                # a take-off refused now (autopilot not ready yet, estimator settling) is asked again
                # every second, as an operator would, instead of leaving the mission in IDLE
                ack = mission.command(CommandName.TAKEOFF, request_id="auto", operator="onboard --auto")
                if ack.accepted:
                    self._auto_done = True
                    log.info("auto take-off: %s", ack.reason)
                else:
                    self._auto_retry_s = now_s + 1.0
                    if ack.reason != self._auto_last_reason:
                        log.warning("auto take-off refused (retrying every second): %s", ack.reason)
                    self._auto_last_reason = ack.reason

    def close(self) -> None:
        """Stop: mission and nodes first (their Zenoh handles), then the bridge, then the session."""
        self.stop_event.set()
        for name in ("vio", "mission", "descent", "detection"):
            obj = getattr(self, name)
            if obj is not None:
                try:
                    obj.close()
                except Exception:
                    log.exception("closing the %s failed", name)
        if self.bridge is not None:
            self.bridge.close()
        if self._connector is not None:
            self._connector.join(timeout=self.settings.connect_retry_s + 1.0)
        if self._own_link and self.link is not None:
            self.link.close()

    def __enter__(self) -> "OnboardProcess":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()
