"""The parts of the onboard MAVLink bridge (:class:`onboard.mavlink_bridge.MavlinkBridge` owns one of each).

- :mod:`onboard.bridge.frames`: ``map`` ENU/FLU against PX4's NED/FRD (:mod:`sewerdrone.px4`'s conversions, as tuples).
- :mod:`onboard.bridge.px4`: MAVLink numbers; PX4 flight modes and integer parameters' bytewise encoding (from :mod:`sewerdrone.px4`).
- :mod:`onboard.bridge.settings`: :class:`BridgeSettings` and the records the bridge reports.
- :mod:`onboard.bridge.link`: the connection, the receive/transmit loops (or lockstep pump), the GCS heartbeat.
- :mod:`onboard.bridge.telemetry`: heartbeat, position, attitude, battery, STATUSTEXT parsed into a VehicleState.
- :mod:`onboard.bridge.params`: parameters read/set/read back, the set-up on connect and its undoing on close.
- :mod:`onboard.bridge.commands`: COMMAND_LONG/ACK: arm, disarm, OFFBOARD, Hold, land.
- :mod:`onboard.bridge.setpoints`: the setpoint stream (jerk-limited position goals, velocities).
- :mod:`onboard.bridge.odometry`: visual odometry forwarded as ODOMETRY, TIMESYNC answered.

No pymavlink message leaves these modules and :mod:`onboard.mavlink_bridge`.
"""
