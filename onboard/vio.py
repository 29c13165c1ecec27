"""The VIO forwarder: the tracking camera's visual odometry to the autopilot as MAVLink ODOMETRY.

:class:`VioForwarder` subscribes to ``Keys.ODOMETRY`` (:class:`~sewerdrone.messages.VisualOdometry`, the
VIO's pose in ``odom`` = ``map``) and sends every message on through the bridge
(:meth:`onboard.mavlink_bridge.MavlinkBridge.send_odometry`) as it comes (the VIO's rate: 30 Hz from the
simulator), so PX4's EKF2 flies on it (``onboard --tune-ekf2`` sets EKF2 up for it).

**The shaft localizer's correction, as a reset.** The VIO drifts over featureless ground; inside a shaft
the ToF camera sees where the shaft's axis is. :meth:`VioForwarder.correct` adds an offset to every pose
from then on and counts it as a *reset* (the ODOMETRY ``reset_counter`` grows by one): PX4 then moves its
estimate onto the corrected pose at once instead of treating the jump as motion through its innovation
gate. The correction is the one the mission measures (the goal, where the shaft must be, minus the axis
as the ToF sees it in the autopilot's ``map``); the mission shifts everything it keeps in ``map`` by the
same amount when it asks for one. A reset of the VIO itself (its own counter changes) is passed on as a
reset too. Every correction is logged with its reason.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Sequence

import numpy as np

from sewerdrone import messages
from sewerdrone.errors import LinkNotOpen
from sewerdrone.messages import Keys, key

log = logging.getLogger(__name__)


class VioForwarder:
    """Forwards VisualOdometry to the autopilot (see the module docstring).

    Parameters
    ----------
    link : Link
    drone_id : str
    bridge : object
        ``send_odometry(odom, reset_counter=, offset_map_m=)`` (:class:`~onboard.mavlink_bridge.MavlinkBridge`).
    clock : callable, optional
        Seconds of a monotonic clock for the rate (default ``time.monotonic``).
    """

    def __init__(self, link: Any, drone_id: str, bridge: Any, *, clock: Any = None) -> None:
        import time

        self.link = link
        self.drone_id = drone_id
        self.bridge = bridge
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._handle: Any = None
        self._offset = np.zeros(3)
        self._resets = 0  # our resets (corrections) on top of the VIO's own counter
        self._vio_reset: int | None = None
        self.forwarded = 0
        self.max_gap_s = 0.0  # the longest time between two forwarded messages (a starved VIO or link)
        self.errors = 0
        self.before_link = 0  # odometry that came before the autopilot's link was open (not sent, not an error)
        self.last_error = ""
        self._times: list[float] = []
        self.corrections: list[tuple[float, tuple[float, float, float], str]] = []

    def start(self) -> None:
        self._handle = self.link.subscribe(key(self.drone_id, Keys.ODOMETRY), self._on_odometry)

    def close(self) -> None:
        if self.forwarded:
            log.info("odometry: %d forwarded (%.1f Hz lately), longest gap %.2f s, %d corrections, %d errors"
                     " (%d before the autopilot's link opened)", self.forwarded, self.rate_hz(), self.max_gap_s,
                     len(self.corrections), self.errors, self.before_link)
        h, self._handle = self._handle, None
        if h is not None:
            try:
                h.close()
            except Exception:
                log.exception("closing the odometry subscription failed")

    @property
    def offset_m(self) -> tuple[float, float, float]:
        """The correction added to every pose (map ENU, m)."""
        with self._lock:
            return tuple(float(c) for c in self._offset)  # type: ignore[return-value]

    @property
    def reset_counter(self) -> int:
        with self._lock:
            return self._resets

    def rate_hz(self) -> float:
        """Messages forwarded per second over the last two seconds."""
        now = self._clock()
        with self._lock:
            ts = [t for t in self._times if now - t <= 2.0]
        if len(ts) < 2:
            return 0.0
        return (len(ts) - 1) / max(ts[-1] - ts[0], 1e-6)

    def correct(self, delta_xy_m: Sequence[float], reason: str) -> None:
        """Shift every pose from now on by ``delta_xy_m`` more (map x, y, m), as a reset."""
        d = np.asarray(delta_xy_m, dtype=float).reshape(-1)
        if d.shape != (2,) or not np.all(np.isfinite(d)):
            raise ValueError(f"delta_xy_m must be 2 finite numbers (map x, y, m), got {delta_xy_m!r}")
        with self._lock:
            self._offset[:2] += d
            self._resets += 1
            total = tuple(float(c) for c in self._offset)
            self.corrections.append((self._clock(), total, reason))
        log.info("VIO correction %+.3f, %+.3f m (total %+.3f, %+.3f; reset %d): %s", d[0], d[1], total[0], total[1], self._resets, reason)

    def _on_odometry(self, _key: str, msg: Any) -> None:
        if not isinstance(msg, messages.VisualOdometry):
            return
        with self._lock:
            if self._vio_reset is not None and msg.reset_counter != self._vio_reset:
                log.info("the VIO reset itself (counter %d → %d): passed on as a reset", self._vio_reset, msg.reset_counter)
            self._vio_reset = int(msg.reset_counter)
            rc = (int(msg.reset_counter) + self._resets) & 0xFF
            offset = self._offset.copy()
        try:
            self.bridge.send_odometry(msg, reset_counter=rc, offset_map_m=offset)
        except LinkNotOpen:  # the VIO runs before the autopilot's link opens: nothing to send to yet
            self.before_link += 1
            return
        except Exception as exc:  # a bad message, a broken link: counted, never raised into the link
            self.errors += 1
            if str(exc) != self.last_error:
                log.warning("forwarding odometry failed: %s", exc)
            self.last_error = str(exc)
            return
        now = self._clock()
        with self._lock:
            self.forwarded += 1
            if self._times:
                self.max_gap_s = max(self.max_gap_s, now - self._times[-1])
            self._times.append(now)
            if len(self._times) > 400:
                del self._times[:200]

    def stat(self) -> messages.StreamStat:
        """The forwarding rate for a Health report."""
        return messages.StreamStat("odometry", round(self.rate_hz(), 2), 0.0)
