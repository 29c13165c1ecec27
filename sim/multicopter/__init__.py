"""The parts of the simulated quadrotor that :class:`sim.vehicle.Quadrotor` is made of.

* :mod:`~sim.multicopter.params`: the vehicle's parameters (:class:`VehicleParams`) and the states it
  reports (:class:`TrueState`, :class:`ReportedState`).
* :mod:`~sim.multicopter.control`: the PX4-like cascaded position controller (``mc_pos_control``:
  position P → velocity PID → acceleration, with PX4's velocity, acceleration and tilt limits).
* :mod:`~sim.multicopter.drift`: the visual odometry's drift and the estimator's error built on it.
* :mod:`~sim.multicopter.battery`: the pack's state of charge, voltage and current.
* :mod:`~sim.multicopter.attitude`: the body's attitude from the thrust direction and the heading.

:class:`sim.vehicle.Quadrotor` owns one of each and integrates the rigid-body dynamics, the air
disturbance and the ground contact itself.
"""
