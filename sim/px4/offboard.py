"""The PX4 stand-in's offboard input: SET_POSITION_TARGET_LOCAL_NED and the health of its stream.

Only ``MAV_FRAME_LOCAL_NED`` is accepted. Per axis a position and/or a velocity (and an acceleration as
feed-forward, unless the ``type_mask`` marks it ignored or as a force, which PX4 does not support),
a yaw or a yaw rate; everything is stored in ``map`` (ENU). The stream is *ok* (OFFBOARD and arming
in OFFBOARD allowed) once setpoints have come for ``min_s`` with no gap above ``max_gap_s`` and the
latest is within ``max_gap_s``; it is *lost* (the offboard-loss failsafe) after ``COM_OF_LOSS_T``
without one.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from sim.px4.clock import Clock
from sim.px4.conventions import ned_enu, yaw_ned_enu

log = logging.getLogger(__name__)

__all__ = ["OffboardSetpoints"]


class OffboardSetpoints:
    """The latest offboard setpoint (``pos``, ``vel``, ``acc`` ENU with NaN for axes not given;
    ``yaw``, ``yaw_rate`` ENU or None; ``have``: one has come) and when the stream started.

    Parameters
    ----------
    clock : Clock
        The simulated clock.
    min_s, max_gap_s : float
        The stream is ok after setpoints for ``min_s`` with no gap above ``max_gap_s`` (s).
    """

    def __init__(self, clock: Clock, *, min_s: float, max_gap_s: float) -> None:
        self._clock = clock
        self._min_s = min_s
        self._max_gap_s = max_gap_s
        self.pos = np.full(3, np.nan)
        self.vel = np.full(3, np.nan)
        self.acc = np.full(3, np.nan)
        self.yaw: float | None = None
        self.yaw_rate: float | None = None
        self.have = False
        self._last_s: float | None = None
        self._start_s: float | None = None
        self._warned: set[str] = set()

    def on_setpoint(self, msg: Any, ml: Any) -> None:
        """Store a SET_POSITION_TARGET_LOCAL_NED (``ml``: pymavlink's ``mavlink`` module)."""
        if msg.coordinate_frame != ml.MAV_FRAME_LOCAL_NED:
            if "frame" not in self._warned:
                self._warned.add("frame")
                log.warning("ignoring SET_POSITION_TARGET_LOCAL_NED in frame %d: only MAV_FRAME_LOCAL_NED (1) is supported", msg.coordinate_frame)
            return
        m = int(msg.type_mask)
        nan = math.nan
        # plain floats (NaN where the mask ignores an axis), then the one NED → ENU conversion
        pos_ned = (nan if m & 1 else float(msg.x), nan if m & 2 else float(msg.y), nan if m & 4 else float(msg.z))
        vel_ned = (nan if m & 8 else float(msg.vx), nan if m & 16 else float(msg.vy), nan if m & 32 else float(msg.vz))
        forces = m & 512  # 512: the afx..afz are forces, which PX4 does not support
        acc_ned = (nan if m & 64 or forces else float(msg.afx), nan if m & 128 or forces else float(msg.afy),
                   nan if m & 256 or forces else float(msg.afz))
        if "accel" not in self._warned and all(map(math.isnan, pos_ned)) and all(map(math.isnan, vel_ned)):
            self._warned.add("accel")
            log.warning("SET_POSITION_TARGET_LOCAL_NED with neither position nor velocity (type_mask %#x): holding", m)
        self.pos = ned_enu(pos_ned)
        self.vel = ned_enu(vel_ned)
        self.acc = ned_enu(acc_ned)
        self.yaw = None if (m & 1024) or not math.isfinite(msg.yaw) else yaw_ned_enu(msg.yaw)
        # NED yaw rate is clockwise-positive; ENU counter-clockwise
        self.yaw_rate = None if (m & 2048) or not math.isfinite(msg.yaw_rate) else -float(msg.yaw_rate)
        self.have = True
        now = self._clock.now_s
        if self._last_s is None or now - self._last_s > self._max_gap_s:
            self._start_s = now
        self._last_s = now

    def stream_ok(self) -> bool:
        """Setpoints stream steadily enough for OFFBOARD."""
        if self._last_s is None or self._start_s is None:
            return False
        return (self._clock.now_s - self._last_s) <= self._max_gap_s and (self._last_s - self._start_s) >= self._min_s

    def lost(self, loss_timeout_s: float) -> bool:
        """No setpoint within ``loss_timeout_s`` (PX4's ``COM_OF_LOSS_T``)."""
        return self._last_s is None or (self._clock.now_s - self._last_s) > loss_timeout_s
