"""PX4 and MAVLink numbers the bridge speaks: flight modes, MAVLink enums, and the bytewise encoding of
integer parameters.

PX4's own conventions (mode numbers and names, ``custom_mode``, the bytewise encoding, loading pymavlink
for MAVLink 2) are :mod:`sewerdrone.px4`'s, shared with the simulator's PX4 stand-in; they are re-exported
here under the names the bridge uses. The MAVLink enums below are the ones the bridge sends.
"""

from __future__ import annotations

from sewerdrone.px4 import (
    AUTO_SUB_MODES as PX4_AUTO_SUB_MODES,
    MAIN_MODE_AUTO as PX4_MAIN_MODE_AUTO,
    MAIN_MODE_OFFBOARD as PX4_MAIN_MODE_OFFBOARD,
    MAIN_MODES as PX4_MAIN_MODES,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    SUB_MODE_AUTO_LOITER as PX4_AUTO_SUB_MODE_LOITER,
    custom_mode_name as px4_mode_name,
    decode_param_value,
    encode_int_bytewise,
    import_mavutil,
    px4_custom_mode,
)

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
# POSITION_TARGET_TYPEMASK bits
IGNORE_POS = 1 | 2 | 4
IGNORE_VEL = 8 | 16 | 32
IGNORE_ACC = 64 | 128 | 256
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048

