"""PX4's conventions on the wire: custom modes, frames, and pymavlink set up for MAVLink 2.

``map`` (ENU, body FLU) ↔ PX4 local NED (body FRD) is converted here and only here
(:func:`ned_enu`, :func:`yaw_ned_enu`, :func:`quat_enu_flu_to_ned_frd`).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix

# no __all__ here: sim.autopilot re-exports the public names (its __all__ lists them)

# ---------------------------------------------------------------------------------------------
# PX4 custom modes (px4_custom_mode.h)
# ---------------------------------------------------------------------------------------------

#: PX4 main modes (``custom_mode`` bits 16–23).
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
#: PX4 AUTO sub-modes (``custom_mode`` bits 24–31).
PX4_SUB_AUTO = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8, "PRECLAND": 9}

MANUAL, ALTCTL, POSCTL, AUTO, OFFBOARD = 1, 2, 3, 4, 6
SUB_TAKEOFF, SUB_LOITER, SUB_RTL, SUB_LAND = 2, 3, 5, 6

MODE_NAMES = {
    (MANUAL, 0): "MANUAL",
    (ALTCTL, 0): "ALTCTL",
    (POSCTL, 0): "POSCTL",
    (AUTO, SUB_TAKEOFF): "AUTO.TAKEOFF",
    (AUTO, SUB_LOITER): "AUTO.LOITER",
    (AUTO, SUB_RTL): "AUTO.RTL",
    (AUTO, SUB_LAND): "AUTO.LAND",
    (OFFBOARD, 0): "OFFBOARD",
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT ``custom_mode``: ``main_mode << 16 | sub_mode << 24``."""
    return (int(main_mode) & 0xFF) << 16 | (int(sub_mode) & 0xFF) << 24


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 HEARTBEAT ``custom_mode``."""
    c = int(custom_mode)
    return (c >> 16) & 0xFF, (c >> 24) & 0xFF


def px4_mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """A readable name (``"OFFBOARD"``, ``"AUTO.LAND"``) of a PX4 mode."""
    return MODE_NAMES.get((main_mode, sub_mode if main_mode == AUTO else 0), f"MODE({main_mode}.{sub_mode})")


# ---------------------------------------------------------------------------------------------
# ENU/FLU ↔ NED/FRD: the one place of the simulator where frames are converted
# ---------------------------------------------------------------------------------------------

_R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def ned_enu(v) -> np.ndarray:
    """Convert a vector between ENU and NED (the map is its own inverse): ``(x, y, z) → (y, x, -z)``."""
    a = np.asarray(v, dtype=float).reshape(3)
    return np.array([a[1], a[0], -a[2]])


def yaw_ned_enu(yaw_rad: float) -> float:
    """Convert a heading between ENU (from +x/east, counter-clockwise) and NED (from north, clockwise);
    its own inverse."""
    return math.atan2(math.cos(yaw_rad), math.sin(yaw_rad))  # = wrap(π/2 − yaw)


def quat_enu_flu_to_ned_frd(wxyz) -> np.ndarray:
    """Attitude of body FLU in ENU → attitude of body FRD in NED (``wxyz``), as PX4 reports it."""
    R = _R_NED_ENU @ quat_wxyz_to_matrix(wxyz) @ _R_FLU_FRD
    return matrix_to_quat_wxyz(R)


def quat_ned_frd_to_enu_flu(wxyz) -> np.ndarray:
    """Attitude of body FRD in NED (PX4) → attitude of body FLU in ENU (``map``), ``wxyz``: the same change
    of both frames as :func:`quat_enu_flu_to_ned_frd` (each frame map is its own inverse)."""
    return quat_enu_flu_to_ned_frd(wxyz)


def mavlink_module() -> Any:
    """pymavlink's ``mavutil`` set up for MAVLink 2 with the ``common`` dialect."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    mavutil.set_dialect("common")
    return mavutil
