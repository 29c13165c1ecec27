"""PX4's conventions on MAVLink, written once for every side (the bridge and the simulator's PX4 stand-in).

* Flight modes: PX4's main and AUTO sub-mode numbers (``px4_custom_mode.h``), their names, and
  ``HEARTBEAT.custom_mode`` (main mode in bits 16–23, sub-mode in bits 24–31).
* Frames: the project's ``map`` (ENU, body FLU) against PX4's local frame (NED, body FRD): vectors,
  positions with a z offset between the two origins, headings and attitudes (docs/conventions.md).
* Parameters: PX4 sends and wants integer parameters *bytewise* (the int32's bits in PARAM_VALUE's
  float field, ``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``).
* pymavlink loaded for MAVLink 2 (:func:`import_mavutil`).

Pure data and pure functions (no I/O, no logging); numpy arrays where a vector or an attitude is returned.
"""

from __future__ import annotations

import math
import os
import struct
from typing import Any, Sequence

import numpy as np


__all__ = [
    "AUTO_SUB_MODES", "AUTO_SUB_MODE_NUMBERS", "MAIN_MODES", "MAIN_MODE_NUMBERS", "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_REAL32", "R_ENU_NED", "R_FRD_FLU", "custom_mode_name", "decode_int_bytewise",
    "decode_param_value", "decode_px4_custom_mode", "encode_int_bytewise", "enu_to_ned", "import_mavutil",
    "map_to_ned", "mode_name", "ned_enu", "ned_to_enu", "ned_to_map", "px4_custom_mode",
    "quat_enu_flu_to_ned_frd", "quat_ned_frd_to_enu_flu", "wrap_angle", "yaw_enu_to_ned", "yaw_ned_enu",
    "yaw_ned_to_enu",
]

# ---------------------------------------------------------------------------------------------
# Flight modes (PX4's px4_custom_mode.h)
# ---------------------------------------------------------------------------------------------

MAIN_MODE_MANUAL = 1
MAIN_MODE_ALTCTL = 2
MAIN_MODE_POSCTL = 3
MAIN_MODE_AUTO = 4
MAIN_MODE_ACRO = 5
MAIN_MODE_OFFBOARD = 6
MAIN_MODE_STABILIZED = 7

SUB_MODE_AUTO_READY = 1
SUB_MODE_AUTO_TAKEOFF = 2
SUB_MODE_AUTO_LOITER = 3
SUB_MODE_AUTO_MISSION = 4
SUB_MODE_AUTO_RTL = 5
SUB_MODE_AUTO_LAND = 6
SUB_MODE_AUTO_FOLLOW_TARGET = 8
SUB_MODE_AUTO_PRECLAND = 9
SUB_MODE_AUTO_VTOL_TAKEOFF = 10

#: PX4 main modes: number (``custom_mode`` bits 16–23) → name.
MAIN_MODES: dict[int, str] = {
    MAIN_MODE_MANUAL: "MANUAL",
    MAIN_MODE_ALTCTL: "ALTCTL",
    MAIN_MODE_POSCTL: "POSCTL",
    MAIN_MODE_AUTO: "AUTO",
    MAIN_MODE_ACRO: "ACRO",
    MAIN_MODE_OFFBOARD: "OFFBOARD",
    MAIN_MODE_STABILIZED: "STABILIZED",
    8: "RATTITUDE",
    9: "SIMPLE",
    10: "TERMINATION",
}
#: PX4 AUTO sub-modes: number (``custom_mode`` bits 24–31) → name (7 is reserved by PX4).
AUTO_SUB_MODES: dict[int, str] = {
    SUB_MODE_AUTO_READY: "READY",
    SUB_MODE_AUTO_TAKEOFF: "TAKEOFF",
    SUB_MODE_AUTO_LOITER: "LOITER",
    SUB_MODE_AUTO_MISSION: "MISSION",
    SUB_MODE_AUTO_RTL: "RTL",
    SUB_MODE_AUTO_LAND: "LAND",
    SUB_MODE_AUTO_FOLLOW_TARGET: "FOLLOW_TARGET",
    SUB_MODE_AUTO_PRECLAND: "PRECLAND",
    SUB_MODE_AUTO_VTOL_TAKEOFF: "VTOL_TAKEOFF",
}
#: name → number, the inverse of :data:`MAIN_MODES`.
MAIN_MODE_NUMBERS: dict[str, int] = {name: n for n, name in MAIN_MODES.items()}
#: name → number, the inverse of :data:`AUTO_SUB_MODES`.
AUTO_SUB_MODE_NUMBERS: dict[str, int] = {name: n for n, name in AUTO_SUB_MODES.items()}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """``HEARTBEAT.custom_mode`` of a PX4 mode.

    Parameters
    ----------
    main_mode : int
        PX4 main mode (:data:`MAIN_MODES`); only its low 8 bits are used.
    sub_mode : int, optional
        AUTO sub-mode (:data:`AUTO_SUB_MODES`), 0 for none; only its low 8 bits are used.

    Returns
    -------
    int
        ``main_mode << 16 | sub_mode << 24`` (the inverse of :func:`decode_px4_custom_mode`).
    """
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 ``HEARTBEAT.custom_mode`` (bits 16–23 and 24–31)."""
    c = int(custom_mode)
    return (c >> 16) & 0xFF, (c >> 24) & 0xFF


def mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """A PX4 mode's name as PX4's tools write it.

    Parameters
    ----------
    main_mode, sub_mode : int
        PX4 main mode and AUTO sub-mode; the sub-mode is ignored unless the main mode is AUTO.

    Returns
    -------
    str
        ``"OFFBOARD"``, ``"POSCTL"``, ``"AUTO.LAND"`` ...; an unknown main mode reads
        ``"UNKNOWN(main.sub)"``, an unknown AUTO sub-mode ``"AUTO.UNKNOWN<sub>"``.
    """
    main, sub = int(main_mode), int(sub_mode)
    name = MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN({main}.{sub})"
    if main == MAIN_MODE_AUTO:
        return f"AUTO.{AUTO_SUB_MODES.get(sub, f'UNKNOWN{sub}')}"
    return name


def custom_mode_name(custom_mode: int) -> str:
    """:func:`mode_name` of a ``HEARTBEAT.custom_mode``."""
    return mode_name(*decode_px4_custom_mode(custom_mode))


# ---------------------------------------------------------------------------------------------
# Frames: map ENU / body FLU against PX4's local NED / body FRD
# ---------------------------------------------------------------------------------------------

#: Rotation taking NED coordinates to ENU coordinates (a symmetric permutation with a sign: its own inverse).
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Rotation taking FLU body coordinates to FRD body coordinates (its own inverse).
R_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def _vec3(v: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.size != 3:
        raise ValueError(f"{name} must have 3 elements (x, y, z), got shape {a.shape}")
    return a.reshape(3)


def ned_enu(v: Sequence[float] | np.ndarray) -> np.ndarray:
    """A vector between PX4's local NED and ``map`` ENU, either way (the map is its own inverse).

    Parameters
    ----------
    v : array_like, shape (3,)
        A position (m), velocity (m/s) or acceleration (m/s²) in one frame.

    Returns
    -------
    numpy.ndarray, shape (3,)
        The same vector in the other frame: ``(x, y, z) → (y, x, −z)``.
    """
    if type(v) is tuple and len(v) == 3:
        x, y, z = v
        if type(x) is float and type(y) is float and type(z) is float:  # as np.asarray would give them
            return np.array([y, x, -z])
    x, y, z = _vec3(v, "v").tolist()  # Python floats: the same values, without NumPy's scalar indexing
    return np.array([y, x, -z])


#: ``ned_enu`` read from NED to ENU.
ned_to_enu = ned_enu
#: ``ned_enu`` read from ENU to NED.
enu_to_ned = ned_enu


def ned_to_map(p_ned: Sequence[float] | np.ndarray, z_offset_m: float) -> np.ndarray:
    """A position from PX4's local NED to ``map``.

    Parameters
    ----------
    p_ned : array_like, shape (3,)
        Position in PX4's local frame (m, NED).
    z_offset_m : float
        Height of PX4's origin above ``map``'s (m): ``map`` z = ENU z − ``z_offset_m``.

    Returns
    -------
    numpy.ndarray, shape (3,)
        Position in ``map`` (m, ENU).
    """
    p = ned_enu(_vec3(p_ned, "p_ned"))
    p[2] -= float(z_offset_m)
    return p


def map_to_ned(p_map: Sequence[float] | np.ndarray, z_offset_m: float) -> np.ndarray:
    """A position from ``map`` (m, ENU) to PX4's local NED (m); the inverse of :func:`ned_to_map`."""
    p = _vec3(p_map, "p_map").copy()
    p[2] += float(z_offset_m)
    return ned_enu(p)


def wrap_angle(angle_rad: float) -> float:
    """An angle (rad) wrapped to (−π, π]."""
    a = math.fmod(float(angle_rad) + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_ned_enu(yaw_rad: float) -> float:
    """A heading between NED (from north, clockwise) and ENU (from east, counter-clockwise), either way.

    Parameters
    ----------
    yaw_rad : float
        Heading in one convention (rad).

    Returns
    -------
    float
        ``π/2 − yaw_rad`` wrapped to (−π, π] (rad); the map is its own inverse.
    """
    return wrap_angle(math.pi / 2.0 - float(yaw_rad))


#: ``yaw_ned_enu`` read from ENU to NED.
yaw_enu_to_ned = yaw_ned_enu
#: ``yaw_ned_enu`` read from NED to ENU.
yaw_ned_to_enu = yaw_ned_enu


def quat_ned_frd_to_enu_flu(q_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """Attitude of the FRD body in NED (PX4) → attitude of the FLU body in ENU (``map``).

    Parameters
    ----------
    q_wxyz : array_like, shape (4,)
        Unit quaternion ``wxyz`` (normalised first).

    Returns
    -------
    numpy.ndarray, shape (4,)
        ``wxyz`` with w ≥ 0 of ``R_enu_flu = R_ENU_NED · R_ned_frd · R_FRD_FLU``.
    """
    return _swap_frames_quat(q_wxyz)


def quat_enu_flu_to_ned_frd(q_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """Attitude of the FLU body in ENU (``map``) → attitude of the FRD body in NED (PX4), ``wxyz``, shape (4,).

    The inverse of :func:`quat_ned_frd_to_enu_flu` (``R_ned_frd = R_ENU_NEDᵀ · R_enu_flu · R_FRD_FLUᵀ``).
    """
    return _swap_frames_quat(q_wxyz)


def _swap_frames_quat(q_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """``matrix_to_quat_wxyz(R_ENU_NED · quat_wxyz_to_matrix(q_wxyz) · R_FRD_FLU)``, the same floats, faster.

    Both attitude conversions are this product (``R_ENU_NED`` and ``R_FRD_FLU`` are symmetric). The two
    rotations only permute and negate entries, so the product's entries are the rotation's own, signed, and
    a zero is +0.0 (a matrix product adds the zero terms to +0.0): ``v + 0.0`` does that. The rotation
    matrix and Shepperd's method are :mod:`sewerdrone.geometry`'s operations, in the same order, on Python
    floats (each a float64 operation as NumPy's scalars do it); the norms are ``sqrt(q·q)`` as
    ``numpy.linalg.norm`` computes them. tests/sewerdrone/test_px4.py compares the bits with the matrix
    path. About 8× faster (~7 µs): the simulator's telemetry converts its attitude 50 times a second.
    """
    q = np.asarray(q_wxyz, dtype=float).reshape(-1)
    if q.shape != (4,):
        raise ValueError(f"wxyz must have 4 elements, got shape {q.shape}")
    n = math.sqrt(q.dot(q))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"wxyz must be a non-zero finite quaternion, got {q.tolist()}")
    w, x, y, z = q.tolist()
    w, x, y, z = w / n, x / n, y / n, z / n  # q / n
    # quat_wxyz_to_matrix's entries m_ij
    m00 = 1 - 2 * (y * y + z * z)
    m01 = 2 * (x * y - w * z)
    m02 = 2 * (x * z + w * y)
    m10 = 2 * (x * y + w * z)
    m11 = 1 - 2 * (x * x + z * z)
    m12 = 2 * (y * z - w * x)
    m20 = 2 * (x * z - w * y)
    m21 = 2 * (y * z + w * x)
    m22 = 1 - 2 * (x * x + y * y)
    # R = R_ENU_NED · m · R_FRD_FLU: rows 0 and 1 swapped, row 2 negated, columns 1 and 2 negated
    r00, r01, r02 = m10 + 0.0, -m11 + 0.0, -m12 + 0.0
    r10, r11, r12 = m00 + 0.0, -m01 + 0.0, -m02 + 0.0
    r20, r21, r22 = -m20 + 0.0, m21 + 0.0, m22 + 0.0
    # matrix_to_quat_wxyz (Shepperd's method)
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        out = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        out = [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        out = [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        out = [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    qa = np.array(out)
    qa /= math.sqrt(qa.dot(qa))
    return -qa if qa[0] < 0 else qa


# ---------------------------------------------------------------------------------------------
# Parameters: integers bytewise in the float field
# ---------------------------------------------------------------------------------------------

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
#: MAV_PARAM_TYPE_UINT8 … INT32: the integer types PX4 encodes bytewise.
_INT_PARAM_TYPES = (1, 2, 3, 4, 5, 6)


def encode_int_bytewise(value: int) -> float:
    """An int32 parameter as PX4 wants it in PARAM_SET / sends it in PARAM_VALUE: its bits in the float.

    Parameters
    ----------
    value : int
        In [−2³¹, 2³¹ − 1].

    Returns
    -------
    float
        The float32 whose bits are ``value``'s (little-endian two's complement).

    Raises
    ------
    ValueError
        Naming ``value`` when it is outside int32, or when its bits are a signalling NaN that this
        Python's float cannot carry (ints 0x7F800001–0x7FBFFFFF and 0xFF800001–0xFFBFFFFF, i.e. 2139095041 …
        2143289343 and −8388607 … −4194305: CPython before 3.14 quiets such a NaN, so another int would be sent).
    """
    v = int(value)
    if not -(2**31) <= v < 2**31:
        raise ValueError(f"value must be an int32 (in [-2**31, 2**31 - 1]), got {value!r}")
    f = struct.unpack("<f", struct.pack("<i", v))[0]
    if struct.unpack("<i", struct.pack("<f", f))[0] != v:
        raise ValueError(f"value {v} cannot be sent bytewise from this Python (its bits are a signalling NaN)")
    return f


def decode_int_bytewise(value: float) -> int:
    """The int32 whose bits a PARAM_VALUE's float carries (the inverse of :func:`encode_int_bytewise`)."""
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


def decode_param_value(value: float, param_type: int) -> float:
    """A PARAM_VALUE's number, integer types decoded from their bytewise encoding.

    A peer that sends integers as plain floats is understood too: an integral float is taken as it is.
    (So an int whose bits form an integral float, such as 2³⁰ → 2.0, is read as that float; PX4's
    integer parameters are far smaller.)

    Parameters
    ----------
    value : float
        ``PARAM_VALUE.param_value``.
    param_type : int
        ``PARAM_VALUE.param_type`` (MAV_PARAM_TYPE; 1–6 are the integer types).

    Returns
    -------
    float
        The parameter's value.
    """
    v = float(value)
    if param_type in _INT_PARAM_TYPES and not (math.isfinite(v) and v == round(v)):
        return float(decode_int_bytewise(v))
    return v


# ---------------------------------------------------------------------------------------------
# pymavlink
# ---------------------------------------------------------------------------------------------


def import_mavutil(dialect: str | None = None) -> Any:
    """pymavlink's ``mavutil`` with MAVLink 2 selected (PX4 speaks it).

    ``MAVLINK20`` is set in the environment before pymavlink is imported (pymavlink picks MAVLink 2 when the
    variable exists, whatever its value). With ``dialect`` (``"common"``), that dialect is selected too; it
    is process-wide (``mavutil.set_dialect``). Without it, pymavlink's default stays.
    """
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    if dialect is not None:
        mavutil.set_dialect(dialect)
    return mavutil
