"""PX4's conventions on the wire for the PX4 stand-in: custom modes, frames, and pymavlink set up for MAVLink 2.

They are :mod:`sewerdrone.px4`'s (the one definition, shared with the onboard bridge), under the names the
stand-in uses. ``map`` (ENU, body FLU) ↔ PX4 local NED (body FRD) is converted by them only
(:func:`ned_enu`, :func:`yaw_ned_enu`, :func:`quat_enu_flu_to_ned_frd`). What is the stand-in's own is
:data:`MODE_NAMES`: the modes it flies.
"""

from __future__ import annotations

from typing import Any

from sewerdrone import px4
from sewerdrone.px4 import (
    decode_px4_custom_mode,
    mode_name as px4_mode_name,
    ned_enu,
    px4_custom_mode,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    yaw_ned_enu,
)

# no __all__ here: sim.autopilot re-exports the public names (its __all__ lists them)

#: PX4 main modes: name → number (``custom_mode`` bits 16–23).
PX4_MAIN = px4.MAIN_MODE_NUMBERS
#: PX4 AUTO sub-modes: name → number (``custom_mode`` bits 24–31).
PX4_SUB_AUTO = px4.AUTO_SUB_MODE_NUMBERS

MANUAL, ALTCTL, POSCTL = px4.MAIN_MODE_MANUAL, px4.MAIN_MODE_ALTCTL, px4.MAIN_MODE_POSCTL
AUTO, OFFBOARD = px4.MAIN_MODE_AUTO, px4.MAIN_MODE_OFFBOARD
SUB_TAKEOFF, SUB_LOITER = px4.SUB_MODE_AUTO_TAKEOFF, px4.SUB_MODE_AUTO_LOITER
SUB_RTL, SUB_LAND = px4.SUB_MODE_AUTO_RTL, px4.SUB_MODE_AUTO_LAND

#: The modes the stand-in flies, ``(main, sub)`` → name (any other is refused by the commander).
MODE_NAMES = {
    mode: px4_mode_name(*mode)
    for mode in (
        (MANUAL, 0), (ALTCTL, 0), (POSCTL, 0), (AUTO, SUB_TAKEOFF), (AUTO, SUB_LOITER), (AUTO, SUB_RTL),
        (AUTO, SUB_LAND), (OFFBOARD, 0),
    )
}


def mavlink_module() -> Any:
    """pymavlink's ``mavutil`` set up for MAVLink 2 with the ``common`` dialect."""
    return px4.import_mavutil("common")
