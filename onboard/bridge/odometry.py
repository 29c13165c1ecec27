"""The tracking camera's visual odometry to the autopilot, as MAVLink ODOMETRY, and the TIMESYNC answers
that let PX4 place each one at its capture time.

Pose in ``MAV_FRAME_LOCAL_NED`` (the VIO's ``odom`` is ``map``: both start at the take-off point), body
FRD, velocity in ``MAV_FRAME_LOCAL_NED``, the variances on the covariances' diagonals (x, y swapped into
NED), ``estimator_type`` VIO: the way ModalAI's vision hub and MAVROS's ``vision_pose`` send it.
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Sequence

import numpy as np

from sewerdrone import messages
from onboard.bridge.frames import R_FRD_FLU, enu_to_ned, map_to_ned, quat_enu_flu_to_ned_frd
from onboard.bridge.link import MavlinkLink
from onboard.bridge.px4 import MAV_ESTIMATOR_TYPE_VIO, MAV_FRAME_LOCAL_NED

log = logging.getLogger(__name__)


class OdometryForwarder:
    """ODOMETRY out over one link; ``stamp_clock_ns`` is the clock of the odometry's ``time_usec``."""

    def __init__(self, link: MavlinkLink, stamp_clock_ns: Callable[[], int]) -> None:
        self._link = link
        self._stamp_clock_ns = stamp_clock_ns
        self.sent = 0

    def on_timesync(self, msg: Any) -> None:
        """Answer PX4's TIMESYNC request (``tc1`` 0) with the stamp clock: once PX4's estimate of the offset
        converges it places each ODOMETRY at its capture time instead of its arrival (EKF2's delay
        compensation then sees the true latency)."""
        if int(msg.tc1) != 0 or not self._link.settings.answer_timesync:
            return
        try:
            self._link.send("timesync_send", int(self._stamp_clock_ns()), int(msg.ts1))
        except Exception as exc:  # the link may be closing
            log.debug("TIMESYNC reply failed: %s", exc)

    def send(self, odom: messages.VisualOdometry, *, reset_counter: int | None = None,
             offset_map_m: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """One ODOMETRY: ``offset_map_m`` (map ENU, m) added to the position, ``reset_counter`` instead of
        the VIO's when given. ValueError for anything but a VisualOdometry with a finite position."""
        if not isinstance(odom, messages.VisualOdometry):
            raise ValueError(f"odom must be a VisualOdometry, got {type(odom).__name__}")
        pos = np.asarray(odom.position_m, dtype=float) + np.asarray(offset_map_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(pos)):
            raise ValueError(f"odometry position must be finite, got {odom.position_m!r}")
        x, y, z = map_to_ned(pos, self._link.settings.map_z_offset_m)
        q = quat_enu_flu_to_ned_frd(odom.orientation_wxyz)
        vx, vy, vz = enu_to_ned(odom.velocity_m_s)
        wx, wy, wz = (float(c) for c in R_FRD_FLU @ np.asarray(odom.angular_velocity_rad_s, dtype=float))
        pv = [float(c) for c in odom.position_variance_m2]
        vv = [float(c) for c in odom.velocity_variance_m2_s2]
        pose_cov = [0.0] * 21  # the cross terms: 0 (the diagonal is what PX4 reads)
        vel_cov = [0.0] * 21
        pose_cov[0], pose_cov[6], pose_cov[11] = pv[1], pv[0], pv[2]  # NED x = map y
        pose_cov[15] = pose_cov[18] = pose_cov[20] = float(odom.yaw_variance_rad2)
        vel_cov[0], vel_cov[6], vel_cov[11] = vv[1], vv[0], vv[2]
        rc = int(odom.reset_counter if reset_counter is None else reset_counter) & 0xFF
        self._link.send(
            "odometry_send",
            int(odom.header.stamp_ns // 1000),
            MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_NED,
            float(x), float(y), float(z), [float(c) for c in q],
            float(vx), float(vy), float(vz), wx, wy, wz,
            pose_cov, vel_cov, rc, MAV_ESTIMATOR_TYPE_VIO, int(max(0, min(100, odom.quality_pct))),
        )
        self.sent += 1
