"""Every evaluated mission ends in one outcome class.

* ``success``: reached the target depth (AT_BOTTOM), climbed out (the body back above the street),
  landed within ``LANDING_TOLERANCE_M`` of the take-off point, no contact of the footprint with
  wall, ladder or street (hard landings included), and the operator did not give up;
* ``contact``: any contact (whatever happened after);
* ``operator gave up``: the operator's clicks were all rejected (then they landed it);
* ``timeout``: the mission was cut off at ``max_time_s`` neither landed nor safely hovering;
* ``error``: the harness or the product raised;
* ``aborted safely``: anything else without contact that ended landed or hovering in the open
  (an ABORT, a failsafe, a landing away from the take-off point, the floor never reached).
"""

from __future__ import annotations

import math
from enum import Enum

__all__ = ["LANDING_TOLERANCE_M", "Outcome", "classify"]

#: a successful mission lands this close (m, horizontally) to where it took off
LANDING_TOLERANCE_M = 0.5


class Outcome(str, Enum):
    SUCCESS = "success"
    ABORTED_SAFELY = "aborted safely"
    OPERATOR_GAVE_UP = "operator gave up"
    CONTACT = "contact"
    TIMEOUT = "timeout"
    ERROR = "error"


def classify(
    *, error: str = "", contacts: int = 0, contact_surfaces: tuple[str, ...] = (), gave_up: bool = False,
    reached_bottom: bool = False, climbed_out: bool = False, landed: bool = False, landing_offset_m: float = math.nan,
    timed_out: bool = False, safe_hover: bool = False, final_state: str = "", mission_reason: str = "",
) -> tuple[Outcome, str]:
    """The outcome class and a one-line reason (see the module docstring for the order)."""
    if error:
        return Outcome.ERROR, f"error: {error}"
    if contacts:
        return Outcome.CONTACT, f"{contacts} contact(s): " + ", ".join(sorted(set(contact_surfaces)))
    if gave_up:
        return Outcome.OPERATOR_GAVE_UP, "operator gave up: every click rejected"
    ok_landing = landed and math.isfinite(landing_offset_m) and landing_offset_m <= LANDING_TOLERANCE_M
    if reached_bottom and climbed_out and ok_landing:
        return Outcome.SUCCESS, "ok"
    if timed_out and not (landed or safe_hover):
        return Outcome.TIMEOUT, f"cut off in {final_state}: {mission_reason}"
    if not reached_bottom:
        why = f"did not reach the floor; ended in {final_state}: {mission_reason}"
    elif not climbed_out:
        why = f"did not climb out; ended in {final_state}: {mission_reason}"
    elif not landed:
        why = f"did not land; ended in {final_state}: {mission_reason}"
    else:
        why = f"landed {landing_offset_m:.2f} m from the take-off point (> {LANDING_TOLERANCE_M} m)"
    if not (landed or safe_hover):
        return Outcome.TIMEOUT, why
    return Outcome.ABORTED_SAFELY, why
