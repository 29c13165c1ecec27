"""The simulated quadrotor's attitude: not a separate control loop, but where the thrust points.

The body's z axis is the direction of the control acceleration plus gravity (the thrust), its x axis
the heading projected onto the plane normal to it; on the ground, disarmed, or with no upward thrust
the body is level. :func:`quat_wxyz` is a plain-float quaternion of a rotation matrix for the
per-step path.
"""

from __future__ import annotations

import math

import numpy as np

from sewerdrone.geometry import rot_z
from sim.multicopter.params import GRAVITY_M_S2

__all__ = ["body_orientation", "quat_wxyz"]


_GRAVITY_UP = np.array([0.0, 0.0, GRAVITY_M_S2])


def body_orientation(acc_ctrl_m_s2: np.ndarray, yaw_rad: float, *, level: bool) -> np.ndarray:
    """Rotation body FLU → map (3, 3): z along the thrust of ``acc_ctrl_m_s2`` (ENU, without gravity),
    x towards the heading ``yaw_rad``; ``level``: the body sits level (on the ground, disarmed)."""
    if level:
        return rot_z(yaw_rad)
    f = acc_ctrl_m_s2 + _GRAVITY_UP
    n = math.sqrt(f.dot(f))  # np.linalg.norm of a vector without its checks: sqrt(f · f)
    fx, fy, fz = f.tolist()
    if n < 1e-6 or fz <= 0:
        return rot_z(yaw_rad)
    zx, zy, zz = fx / n, fy / n, fz / n
    cx, cy = math.cos(yaw_rad), math.sin(yaw_rad)
    # y_b = z_b × x_c (x_c = heading in the horizontal plane), x_b = y_b × z_b
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
    ny = math.sqrt(yx * yx + yy * yy + yz * yz)
    yx, yy, yz = yx / ny, yy / ny, yz / ny
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


def quat_wxyz(R) -> tuple[float, float, float, float]:
    """Unit quaternion (w ≥ 0) of a rotation matrix given as nested sequences (Shepperd's method);
    plain floats (the per-step hot path)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    sign = -1.0 if q[0] < 0 else 1.0
    return (sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n)
