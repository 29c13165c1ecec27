"""Settings of the PX4 stand-in that PX4 does not expose as parameters, and a snapshot of its state."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim.px4.telemetry import STREAMS_DEFAULT_HZ

__all__ = ["AutopilotParams", "AutopilotStatus"]


@dataclass(frozen=True)
class AutopilotParams:
    """Behaviour of the simulated autopilot that PX4 does not expose as parameters.

    ``estimator_init_s``: seconds after boot before the position estimate is valid (arming refused).
    ``offboard_stream_min_s`` / ``offboard_stream_max_gap_s``: OFFBOARD (and arming in OFFBOARD) need
    setpoints for at least this long with no gap above this (PX4: > 2 Hz for about a second).
    ``land_detect_s``: how long the ground contact must last to count as landed.
    ``duplicate_mode_ack`` / ``duplicate_ack_delay_s``: acknowledge an accepted mode change once more,
    this long after the first ack (as PX4 does).
    ``home_amsl_m``: the AMSL altitude of home, for NAV_TAKEOFF's param7.
    ``max_messages_per_update``: MAVLink messages handled per update at most.
    ``stream_hz``: telemetry rates by message name (overrides the defaults).
    ``send_hil_state``: also send HIL_STATE_QUATERNION of the *true* state at 50 Hz, as PX4's SIH does
    (position as lat/lon/alt around ``home_lat_deg``/``home_lon_deg``/``home_amsl_m``).
    """

    estimator_init_s: float = 3.0
    offboard_stream_min_s: float = 1.0
    offboard_stream_max_gap_s: float = 0.5
    land_detect_s: float = 0.3
    duplicate_mode_ack: bool = True
    duplicate_ack_delay_s: float = 0.05
    home_amsl_m: float = 0.0
    max_messages_per_update: int = 500
    stream_hz: dict[str, float] = field(default_factory=dict)
    send_hil_state: bool = False
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594

    def __post_init__(self) -> None:
        for name in ("estimator_init_s", "offboard_stream_min_s", "land_detect_s", "duplicate_ack_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"AutopilotParams.{name} must be a finite number ≥ 0, got {v!r}")
        if not (0 < self.offboard_stream_max_gap_s <= 10):
            raise ValueError(f"AutopilotParams.offboard_stream_max_gap_s must be within (0, 10], got {self.offboard_stream_max_gap_s}")
        for k, v in self.stream_hz.items():
            if k not in STREAMS_DEFAULT_HZ:
                raise ValueError(f"AutopilotParams.stream_hz: unknown stream {k!r}; allowed: {sorted(STREAMS_DEFAULT_HZ)}")
            if not (isinstance(v, (int, float)) and 0 <= v <= 500):
                raise ValueError(f"AutopilotParams.stream_hz[{k!r}] must be within [0, 500] Hz, got {v!r}")


@dataclass(frozen=True)
class AutopilotStatus:
    """A snapshot of the autopilot's state (for the runner, tests and logs)."""

    time_s: float
    armed: bool
    main_mode: int
    sub_mode: int
    mode: str
    user_mode: str
    failsafe: bool
    failsafe_reason: str
    landed: bool
    estimator_valid: bool
    offboard_stream_ok: bool
    gcs_seen: bool
    peer_seen: bool
    messages_in: int
    messages_out: int
