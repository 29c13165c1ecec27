"""Frames: the project's ``map`` (ENU, FLU body) against PX4's local frame (NED, FRD body), for the bridge.

The conversions are :mod:`sewerdrone.px4`'s (shared with the simulator's PX4 stand-in); this module gives
them to the bridge as tuples of floats (vectors, headings, attitudes, and positions with the bridge's
``map_z_offset_m``) and checks a caller's yaw argument. Nothing else in ``onboard`` knows about NED.
"""

from __future__ import annotations

import math
from typing import Sequence

from sewerdrone import px4
from sewerdrone.px4 import R_ENU_NED, R_FRD_FLU, wrap_angle, yaw_enu_to_ned, yaw_ned_to_enu

__all__ = [
    "R_ENU_NED", "R_FRD_FLU", "enu_to_ned", "map_to_ned", "ned_to_enu", "ned_to_map", "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu", "wrap_angle", "yaw_arg_to_ned", "yaw_enu_to_ned", "yaw_ned_to_enu",
]


def ned_to_enu(v_ned: Sequence[float]) -> tuple[float, float, float]:
    """A vector (position in m or velocity in m/s) from PX4's local NED to ``map`` ENU: (y, x, −z)."""
    return tuple(px4.ned_to_enu(v_ned).tolist())  # type: ignore[return-value]


def enu_to_ned(v_enu: Sequence[float]) -> tuple[float, float, float]:
    """A vector from ``map`` ENU to PX4's local NED: (y, x, −z) (the same swap as :func:`ned_to_enu`)."""
    return tuple(px4.enu_to_ned(v_enu).tolist())  # type: ignore[return-value]


def ned_to_map(p_ned: Sequence[float], z_offset_m: float) -> tuple[float, float, float]:
    """A position from PX4's local NED to ``map`` (ENU, minus ``z_offset_m`` in z; m)."""
    return tuple(px4.ned_to_map(p_ned, z_offset_m).tolist())  # type: ignore[return-value]


def map_to_ned(p_map: Sequence[float], z_offset_m: float) -> tuple[float, float, float]:
    """A position from ``map`` to PX4's local NED (the inverse of :func:`ned_to_map`; m)."""
    return tuple(px4.map_to_ned(p_map, z_offset_m).tolist())  # type: ignore[return-value]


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
    """Attitude of the FRD body in NED (PX4, ``wxyz``) → attitude of the FLU body in ENU (``wxyz``)."""
    return tuple(px4.quat_ned_frd_to_enu_flu(q_wxyz).tolist())  # type: ignore[return-value]


def quat_enu_flu_to_ned_frd(q_wxyz: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude of the FLU body in ENU (``wxyz``) → attitude of the FRD body in NED (PX4, ``wxyz``)."""
    return tuple(px4.quat_enu_flu_to_ned_frd(q_wxyz).tolist())  # type: ignore[return-value]
