"""The onboard mission state machine: take off, find a manhole, fly over it, descend, come back, land.

::

    IDLE → ARMING → TAKEOFF → SEARCH → AWAIT_TARGET → APPROACH → ALIGN → DESCEND → AT_BOTTOM
         → ASCEND → RETURN → LAND → LANDED
    HOLD   from any airborne state (hover where it is; ``resume`` goes back)
    ABORT  from any airborne state: climb out of the shaft along the flown path (laterally on the
           shaft's centre as the ToF camera sees it, when it does), then RETURN and LAND
    FAILSAFE  the autopilot's heartbeat is lost (hover setpoints keep streaming; HOLD when it is back)

Every transition is published as :class:`~sewerdrone.messages.MissionState` on ``Keys.MISSION_STATE``
(and again at 2 Hz) and as a :class:`~sewerdrone.messages.LogEvent` on ``Keys.LOG``, always with a
reason. Operator commands arrive on the ``Keys.COMMAND`` queryable and are answered with a
:class:`~sewerdrone.messages.CommandAck`; target selections on ``Keys.TARGET`` with a
:class:`~sewerdrone.messages.TargetReply`.

:meth:`Mission.tick` does one step; the onboard process calls it at 20 Hz with ``time.monotonic()``,
tests call it with their own clock. Queryable handlers (on the link's threads) only validate and record a
transition under the lock; everything that blocks (arming, mode changes, landing) runs on one worker
thread, never on the link's threads and never in :meth:`tick`.

Failsafes (:func:`onboard.mission.failsafe.check_failsafes`, a pure monitor; the table fault → detection →
reaction is docs/failsafes.md):
autopilot heartbeat lost → FAILSAFE (back: ABORT inside the shaft, HOLD outside); ground station's
liveliness lost → HOLD, ABORT after ``gs_loss_abort_s`` (inside the shaft: ABORT at once); depth frames
stale or all invalid in DESCEND → HOLD, resumed when they are back, ABORT after ``tof_stale_abort_s``
(at the bottom: ASCEND; in the climb: blind along the drift-corrected flown path); tracking camera black
or silent, or the detector silent, in SEARCH … ALIGN → HOLD, resumed when back, ABORT after
``tracking_loss_abort_s``; battery below the reserve computed from depth and distance
(:func:`onboard.mission.failsafe.battery_reserve`), geofence (distance, altitude, depth) or the shaft localizer
disagreeing with the autopilot's drift (bound or rate) → ABORT.

Inside the shaft the climb (ASCEND, ABORT) steers like the descent: the lateral setpoint (the shaft's free
centre seen by the ToF camera) goes straight to the autopilot with a lead, and the climb slows with the
lateral error and stops beyond ``shaft_lateral_stop_m``.

The parts (each its own module):

- :mod:`~onboard.mission.states`: the states, the transition table (:data:`TRANSITIONS`; any other
  transition is refused) and the operator commands each state accepts (:func:`decide_command`).
- :mod:`~onboard.mission.failsafe`: the pure failsafe monitor (inputs → reaction, cause and reason).
- :mod:`~onboard.mission.jobs`: the vehicle-job runner (arm, land on a worker thread).
- :mod:`~onboard.mission.adapters`: the link adapters (queryables, subscriptions, liveliness, outbox).
- :mod:`~onboard.mission.steering` and :mod:`~onboard.mission.shaft`: routes, shaft-relative steering,
  the flown path; the shaft's free centre as the ToF sees it.
- :mod:`~onboard.mission.flight`: each state's work per tick; :mod:`~onboard.mission.core`: the
  :class:`Mission` that ties them together.
"""

from onboard.mission.core import NODE, Bridge, Incident, Mission
from onboard.mission.failsafe import Cause, Reaction
from onboard.mission.settings import MissionSettings
from onboard.mission.states import AIRBORNE, INTERRUPTIBLE, TARGET_STATES, TRANSITIONS

__all__ = [
    "AIRBORNE", "INTERRUPTIBLE", "NODE", "TARGET_STATES", "TRANSITIONS", "Bridge", "Cause", "Incident", "Mission",
    "MissionSettings", "Reaction",
]
