"""The setpoint stream: what the vehicle is told to do, sent as SET_POSITION_TARGET_LOCAL_NED at
``setpoint_rate_hz`` from connect on (PX4 leaves OFFBOARD ``COM_OF_LOSS_T`` after the stream stops).

A position goal with a max speed is flown as a jerk-limited trajectory (:mod:`onboard.trajectory`) moved
one step a send and sent with its velocity and acceleration as feed-forward; a plain position goes with
the feed-forward given; a velocity goes alone. Before any setpoint the stream holds the reported
position (or zero velocity before the first position).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sewerdrone.settings import check_range
from onboard.bridge.frames import enu_to_ned, map_to_ned, ned_to_enu, ned_to_map, yaw_arg_to_ned
from onboard.bridge.link import MavlinkLink
from onboard.bridge.px4 import IGNORE_ACC, IGNORE_POS, IGNORE_YAW, IGNORE_YAW_RATE, MAV_FRAME_LOCAL_NED
from onboard.bridge.telemetry import TelemetryTracker
from onboard.trajectory import TrajectoryState, jerk_limited_step

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Setpoint:
    """What the stream sends: a position (NED; with a max speed: the goal of a jerk-limited trajectory;
    else as it is, with the given velocity / acceleration feed-forward) or a velocity (NED), plus a yaw."""

    kind: str  # "position" | "velocity"
    vector_ned: tuple[float, float, float]
    yaw_ned_rad: float | None
    max_speed_m_s: float | None = None
    vel_ff_ned: tuple[float, float, float] | None = None
    acc_ff_ned: tuple[float, float, float] | None = None


def _vector3(name: str, value: Sequence[float], what: str) -> np.ndarray:
    """``value`` as 3 finite floats; ValueError naming ``name`` otherwise."""
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers ({what}), got {value!r}")
    return a


class SetpointStreamer:
    """The current setpoint of one link and its sending (called by the link's transmit loop or pump)."""

    def __init__(self, link: MavlinkLink, telemetry: TelemetryTracker) -> None:
        self._link = link
        self._telemetry = telemetry
        self._setpoint: Setpoint | None = None
        self._traj: TrajectoryState | None = None  # the jerk-limited carrot (NED) while a max speed is given
        self.streaming = True
        self.sent = 0
        self._last_sent: tuple[str, tuple, tuple] | None = None  # (kind, position NED, velocity NED) as sent

    # -- what to fly --------------------------------------------------------------------------

    def set_position_target(
        self, position_map_m: Sequence[float], yaw_rad: float | None = None, *, max_speed_m_s: float | None = None,
        velocity_map_m_s: Sequence[float] | None = None, acceleration_map_m_s2: Sequence[float] | None = None,
    ) -> None:
        """A position goal (map ENU, m) as :meth:`onboard.mavlink_bridge.MavlinkBridge.set_position_target`."""
        p = _vector3("position_map_m", position_map_m, "x, y, z in map, m")
        yaw_ned = yaw_arg_to_ned(yaw_rad)
        if max_speed_m_s is not None:
            check_range("max_speed_m_s", max_speed_m_s, 0.01, 20.0)
        ff = [None if vec is None else enu_to_ned(_vector3(name, vec, "map"))
              for name, vec in (("velocity_map_m_s", velocity_map_m_s), ("acceleration_map_m_s2", acceleration_map_m_s2))]
        z_off = self._link.settings.map_z_offset_m
        sp = Setpoint("position", map_to_ned(p, z_off), yaw_ned, None if max_speed_m_s is None else float(max_speed_m_s), ff[0], ff[1])
        with self._link.lock:
            prev = self._setpoint
            carrot_active = prev is not None and prev.kind == "position" and prev.max_speed_m_s is not None
            if sp.max_speed_m_s is not None and not carrot_active:
                # the trajectory starts at the last commanded point (with its feed-forward velocity), or (None)
                # where the vehicle is
                self._traj = None if prev is None or prev.kind != "position" else TrajectoryState(
                    prev.vector_ned, prev.vel_ff_ned or (0.0, 0.0, 0.0))
            self._setpoint = sp

    def set_velocity_target(self, vel_map_m_s: Sequence[float], yaw_rad: float | None = None) -> None:
        """A velocity (map ENU, m/s) with heading ``yaw_rad`` (None keeps the autopilot's)."""
        v = _vector3("vel_map_m_s", vel_map_m_s, "m/s in map")
        yaw_ned = yaw_arg_to_ned(yaw_rad)
        with self._link.lock:
            self._setpoint = Setpoint("velocity", enu_to_ned(v), yaw_ned)
            self._traj = None

    def current_setpoint_map(self) -> tuple[str, tuple[float, float, float]] | None:
        """The commanded (kind, vector in map ENU), or None before the first one."""
        with self._link.lock:
            sp = self._setpoint
        if sp is None:
            return None
        if sp.kind == "position":
            return (sp.kind, ned_to_map(sp.vector_ned, self._link.settings.map_z_offset_m))
        return (sp.kind, ned_to_enu(sp.vector_ned))

    def last_sent_map(self) -> tuple[str, tuple[float, float, float], tuple[float, float, float]] | None:
        """What the stream sent last (kind, position in map ENU — NaN for a velocity —, velocity in map
        ENU: the trajectory's feed-forward, or the commanded velocity), or None before the first send."""
        with self._link.lock:
            last = self._last_sent
        if last is None:
            return None
        kind, pos, vel = last
        p = ned_to_map(pos, self._link.settings.map_z_offset_m) if kind == "position" else (float("nan"),) * 3
        return kind, tuple(float(c) for c in p), tuple(float(c) for c in ned_to_enu(vel))

    # -- sending ------------------------------------------------------------------------------

    def send(self, dt_s: float) -> None:
        """Send the current setpoint, ``dt_s`` (s) after the last: a position goal with a max speed moves
        the jerk-limited trajectory one step and sends its position, velocity and acceleration (type
        mask: all three used); a plain position goes with its feed-forward (velocity 0 and no
        acceleration when none was given)."""
        link = self._link
        with link.lock:
            sp = self._setpoint
            pos = self._telemetry.data.position_ned
            if sp is None:
                if pos is None:
                    sp = Setpoint("velocity", (0.0, 0.0, 0.0), None)
                else:  # hold where we are until told otherwise
                    sp = Setpoint("position", pos, None)
            vel_ff = sp.vel_ff_ned or (0.0, 0.0, 0.0)
            acc_ff = sp.acc_ff_ned
            target = sp.vector_ned
            if sp.kind == "position" and sp.max_speed_m_s is not None:
                if self._traj is None:
                    self._traj = TrajectoryState(tuple(float(c) for c in (pos if pos is not None else sp.vector_ned)))
                self._traj = jerk_limited_step(self._traj, np.asarray(sp.vector_ned, dtype=float), max(min(dt_s, 0.2), 0.0),
                                               sp.max_speed_m_s, link.settings.trajectory)
                target, vel_ff, acc_ff = self._traj.p, self._traj.v, self._traj.a
            self.sent += 1
        yaw = sp.yaw_ned_rad
        mask = IGNORE_YAW_RATE | (IGNORE_YAW if yaw is None else 0) | (IGNORE_ACC if acc_ff is None else 0)
        ax, ay, az = acc_ff if acc_ff is not None else (0.0, 0.0, 0.0)
        if sp.kind == "position":
            x, y, z = target
            vx, vy, vz = vel_ff
        else:
            mask |= IGNORE_POS | IGNORE_ACC
            x = y = z = 0.0
            ax = ay = az = 0.0
            vx, vy, vz = target
        with link.lock:
            self._last_sent = (sp.kind, (x, y, z), (vx, vy, vz))
        t_boot_ms = int(link.clock() * 1000) & 0xFFFFFFFF
        link.send(
            "set_position_target_local_ned_send",
            t_boot_ms,
            link.target_system,
            link.target_component,
            MAV_FRAME_LOCAL_NED,
            mask,
            x, y, z,
            vx, vy, vz,
            ax, ay, az,
            0.0 if yaw is None else float(yaw),
            0.0,
        )
