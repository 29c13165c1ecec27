"""PX4 and MAVLink numbers the bridge speaks: flight modes (px4_custom_mode.h), MAVLink enums, and the
bytewise encoding of integer parameters.

Pure data and functions; loading pymavlink (MAVLink 2) is :func:`import_mavutil`.
"""

from __future__ import annotations

import math
import os
import struct
from typing import Any

PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    9: "SIMPLE",
    10: "TERMINATION",
}
PX4_AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
}
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO = 4
PX4_AUTO_SUB_MODE_LOITER = 3
#: COM_OBL_RC_ACT values (PX4 ≥ 1.14): 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm.
COM_OBL_RC_ACT_HOLD = 5
COM_OBL_RC_ACT_NAMES = {0: "position", 1: "altitude", 2: "manual", 3: "return", 4: "land", 5: "hold", 6: "terminate", 7: "disarm"}

# MAVLink enums (common.xml)
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_LANDED_STATE_ON_GROUND = 1
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_LAND = 21
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
MAV_FRAME_LOCAL_NED = 1
MAV_ESTIMATOR_TYPE_VIO = 3
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
# POSITION_TARGET_TYPEMASK bits
IGNORE_POS = 1 | 2 | 4
IGNORE_VEL = 8 | 16 | 32
IGNORE_ACC = 64 | 128 | 256
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """``HEARTBEAT.custom_mode`` of a PX4 main/sub mode (main in bits 16–23, sub in bits 24–31)."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_mode_name(custom_mode: int) -> str:
    """A PX4 mode's name from ``HEARTBEAT.custom_mode``: "OFFBOARD", "AUTO.LAND", "POSCTL", ...

    Unknown modes read ``"UNKNOWN(main.sub)"``.
    """
    cm = int(custom_mode)
    main = (cm >> 16) & 0xFF
    sub = (cm >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN({main}.{sub})"
    if main == PX4_MAIN_MODE_AUTO:
        sub_name = PX4_AUTO_SUB_MODES.get(sub, f"UNKNOWN{sub}")
        return f"AUTO.{sub_name}"
    return name


def decode_param_value(value: float, param_type: int) -> float:
    """A PARAM_VALUE's number: PX4 sends integer parameters *bytewise* (the int32's bits in the float);
    a peer that sends them as plain floats is understood too (an integral float is taken as it is)."""
    v = float(value)
    if param_type in (1, 2, 3, 4, 5, 6) and not (math.isfinite(v) and v == round(v)):
        return float(struct.unpack("<i", struct.pack("<f", v))[0])
    return v


def encode_int_bytewise(value: int) -> float:
    """An int32 parameter as PX4 wants it in PARAM_SET: its bits in the float (inverse of :func:`decode_param_value`)."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def import_mavutil() -> Any:
    """pymavlink's ``mavutil``, with MAVLink 2 selected (PX4 speaks it; set before pymavlink picks its dialect)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil
