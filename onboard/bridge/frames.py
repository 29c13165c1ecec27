"""Frames: the project's ``map`` (ENU, FLU body) against PX4's local frame (NED, FRD body).

The one place where they are converted (vectors, headings, attitudes, and positions with the bridge's
``map_z_offset_m``); nothing else in ``onboard`` knows about NED.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix

#: Rotation taking NED coordinates to ENU coordinates (a symmetric permutation with a sign: its own inverse).
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Rotation taking FLU body coordinates to FRD body coordinates (its own inverse).
R_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def ned_to_enu(v_ned: Sequence[float]) -> tuple[float, float, float]:
    """A vector (position in m or velocity in m/s) from PX4's local NED to ``map`` ENU: (y, x, −z)."""
    n, e, d = (float(c) for c in v_ned)
    return (e, n, -d)


def enu_to_ned(v_enu: Sequence[float]) -> tuple[float, float, float]:
    """A vector from ``map`` ENU to PX4's local NED: (y, x, −z) (the same swap as :func:`ned_to_enu`)."""
    e, n, u = (float(c) for c in v_enu)
    return (n, e, -u)


def ned_to_map(p_ned: Sequence[float], z_offset_m: float) -> tuple[float, float, float]:
    """A position from PX4's local NED to ``map`` (ENU, minus ``z_offset_m`` in z; m)."""
    x, y, z = ned_to_enu(p_ned)
    return (x, y, z - z_offset_m)


def map_to_ned(p_map: Sequence[float], z_offset_m: float) -> tuple[float, float, float]:
    """A position from ``map`` to PX4's local NED (the inverse of :func:`ned_to_map`; m)."""
    x, y, z = (float(c) for c in p_map)
    return enu_to_ned((x, y, z + z_offset_m))


def wrap_angle(angle_rad: float) -> float:
    """An angle wrapped to (−π, π]."""
    a = math.fmod(float(angle_rad) + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading counter-clockwise from East (ENU) to heading clockwise from North (NED): π/2 − yaw."""
    return wrap_angle(math.pi / 2.0 - float(yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading clockwise from North (NED) to counter-clockwise from East (ENU): π/2 − yaw."""
    return wrap_angle(math.pi / 2.0 - float(yaw_ned_rad))


def yaw_arg_to_ned(yaw_rad: float | None) -> float | None:
    """A caller's ``yaw_rad`` (map, CCW from +x; None keeps the autopilot's) checked and turned to NED.

    Raises ValueError naming ``yaw_rad`` when it is not a finite number or None.
    """
    if yaw_rad is None:
        return None
    if isinstance(yaw_rad, bool) or not isinstance(yaw_rad, (int, float)) or not math.isfinite(yaw_rad):
        raise ValueError(f"yaw_rad must be a finite number or None, got {yaw_rad!r}")
    return yaw_enu_to_ned(yaw_rad)


def quat_ned_frd_to_enu_flu(q_wxyz: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude of the FRD body in NED (PX4, ``wxyz``) → attitude of the FLU body in ENU (``wxyz``).

    ``R_enu_flu = R_ENU_NED · R_ned_frd · R_FRD_FLU``.
    """
    R = R_ENU_NED @ quat_wxyz_to_matrix(q_wxyz) @ R_FRD_FLU
    return tuple(float(c) for c in matrix_to_quat_wxyz(R))  # type: ignore[return-value]


def quat_enu_flu_to_ned_frd(q_wxyz: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude of the FLU body in ENU (``wxyz``) → attitude of the FRD body in NED (PX4, ``wxyz``)."""
    R = R_ENU_NED.T @ quat_wxyz_to_matrix(q_wxyz) @ R_FRD_FLU.T
    return tuple(float(c) for c in matrix_to_quat_wxyz(R))  # type: ignore[return-value]
