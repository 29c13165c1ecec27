"""Phase 2: the descent through the shaft (thesis §4.3) and shaft-relative localization.

``plan_descent`` (depth intervals, accumulated masks, free-area centres, a path), ``estimate_shaft``
(the wall's circle, the drone's offset from the axis, the ladder's bearing), ``ShaftFusion``,
``DescentController`` and the ``DescentNode`` that runs them on every ToF frame.
"""

from onboard.descent.node import DescentNode, DescentNodeParams
from onboard.descent.planner import DescentParams, DescentResult, IntervalResult, plan_ascent, plan_descent
from onboard.descent.controller import ControllerParams, DescentController, DescentSetpoint
from onboard.descent.shaft import FusedLateral, ShaftFit, ShaftFusion, ShaftParams, SlabFit, estimate_shaft

__all__ = [
    "ControllerParams",
    "DescentController",
    "DescentNode",
    "DescentNodeParams",
    "DescentSetpoint",
    "DescentParams",
    "DescentResult",
    "FusedLateral",
    "IntervalResult",
    "ShaftFit",
    "ShaftFusion",
    "ShaftParams",
    "SlabFit",
    "estimate_shaft",
    "plan_ascent",
    "plan_descent",
]
