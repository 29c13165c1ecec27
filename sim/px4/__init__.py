"""The parts of the simulator's PX4 stand-in, :class:`sim.autopilot.SimAutopilot`, which owns one of each.

* :mod:`~sim.px4.conventions`: PX4's custom modes and the ENU/FLU ↔ NED/FRD conversions (:mod:`sewerdrone.px4`'s,
  the one definition shared with the bridge), the modes the stand-in flies, pymavlink set up for MAVLink 2.
* :mod:`~sim.px4.clock`: the simulated clock every part reads.
* :mod:`~sim.px4.link`: the MAVLink endpoint: the UDP connection, sending, COMMAND_ACK (and PX4's
  duplicate ack of a mode change), STATUSTEXT in chunks, the receive loop.
* :mod:`~sim.px4.params`: the parameter table (PARAM_REQUEST_READ/_LIST, PARAM_SET → PARAM_VALUE,
  integers bytewise), the MPC_XY_* gains passed to the vehicle.
* :mod:`~sim.px4.estimator`: the estimator's readiness and EKF2's external-vision fusion of ODOMETRY.
* :mod:`~sim.px4.offboard`: the SET_POSITION_TARGET_LOCAL_NED stream and its health.
* :mod:`~sim.px4.land_detector`: landed or not, on the true contact with a confirmation time.
* :mod:`~sim.px4.commander`: arming, modes, failsafes and the STATUSTEXT reasons of every refusal.
* :mod:`~sim.px4.navigator`: what each mode flies: the setpoints given to the vehicle's controller.
* :mod:`~sim.px4.telemetry`: the streamed and requested messages (HEARTBEAT, LOCAL_POSITION_NED, ...).
* :mod:`~sim.px4.settings`: :class:`AutopilotParams` (behaviour PX4 does not expose as parameters) and
  the :class:`AutopilotStatus` snapshot.

The position controller itself (PX4's ``mc_pos_control``) is the vehicle's:
:class:`sim.multicopter.control.PositionController`.
"""
