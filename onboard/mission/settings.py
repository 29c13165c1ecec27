"""The mission's tunables (:class:`MissionSettings`), validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sewerdrone.errors import SettingsError
from sewerdrone.settings import check_range


@dataclass(frozen=True)
class MissionSettings:
    """Tunables of the mission (metres, seconds, m/s; positions in ``map``).

    ``auto_descend`` starts the descent once aligned without the operator's ``start_descent``;
    ``auto_ascend`` leaves the bottom after ``bottom_dwell_s`` (else ``resume`` does).
    ``fixed_goal_xy`` flies to that goal when SEARCH is reached (no detection needed).
    ``fallback_depth_m`` is how far below the street the descent goes when there is no descent node
    (straight down the target's vertical axis). Inside the shaft routes fly at most
    ``shaft_speed_m_s`` and, with a fresh ShaftEstimate, laterally on the free area's centre (the axis
    moved away from a seen ladder by half the inset the ToF measures, ``ladder_offset_m`` when it reports
    none). ``descent_lead_s`` bounds how far below the drone the
    descent setpoint may be (speed × lead). ``street_z_m``: the street's ``map`` z, which altitudes
    refer to (None: the take-off height; 0 against an external PX4 whose ground lies below the
    virtual street, with the bridge's ``map_z_offset_m``). ``vio_correction_m``: at the bottom and in the
    climb, a VIO drift (the goal minus the shaft's axis as the ToF sees it) of at least this much is
    corrected as an odometry reset, at most every ``vio_correction_interval_s`` (0: never). Never the
    wrong shaft: a target farther than ``max_goal_track_m`` from every confirmed manhole is refused (a click
    that finds no manhole, on the ground farther than ``look_standoff_m`` + 0.5 m, moves the drone at
    take-off altitude to ``look_standoff_m`` short of the spot, where a small far manhole becomes one the
    detector can see: 0 never moves), and
    over the goal a ToF camera that finds no opening (no good descent plan) for ``no_opening_s`` sends the
    mission back to AWAIT_TARGET with the reason, asking the operator again (and the descent never starts
    without a good plan). ALIGN corrects the goal from the ToF camera's sightings of the shaft's axis
    (:func:`onboard.descent.opening.estimate_opening` from above the street) and, after
    ``align_sightings`` of them, comes down to ``align_height_m`` above the street over it (a tilt error of
    the camera moves the sighting by the height times the angle); at or above ``takeoff_altitude_m`` it
    stays at the approach altitude. The sightings taken on the way down are a parallax measurement of
    that tilt: once their heights span ``align_tilt_span_m``, the goal is the line through them (axis
    against height) read at the street, where the tilt moves nothing; a line steeper than
    ``align_max_tilt_rad`` is not believed (the filtered goal stays).
    """

    takeoff_altitude_m: float = 2.0
    cruise_speed_m_s: float = 0.8
    climb_speed_m_s: float = 0.5
    descent_speed_m_s: float = 0.3
    descent_lead_s: float = 1.0
    shaft_speed_m_s: float = 0.3
    ladder_offset_m: float = 0.05
    shaft_smoothing: float = 0.3
    arrive_tolerance_m: float = 0.15
    align_tolerance_m: float = 0.08
    align_dwell_s: float = 2.0
    align_height_m: float = 0.8
    align_sightings: int = 3
    align_tilt_span_m: float = 0.6
    align_max_tilt_rad: float = math.radians(5.0)
    settle_speed_m_s: float = 0.15
    bottom_dwell_s: float = 5.0
    auto_descend: bool = False
    auto_ascend: bool = True
    fixed_goal_xy: tuple[float, float] | None = None
    street_z_m: float | None = None
    fallback_depth_m: float = 3.5
    geofence_radius_m: float = 30.0
    max_target_distance_m: float = 8.0
    look_standoff_m: float = 2.5
    shaft_correction_gain: float = 0.2
    max_shaft_correction_m: float = 0.4
    track_update_max_m: float = 0.5
    path_spacing_m: float = 0.1
    takeoff_timeout_s: float = 30.0
    arm_retry_s: float = 10.0
    tof_stale_s: float = 1.0
    tof_stale_abort_s: float = 3.0
    gs_loss_abort_s: float = 30.0
    battery_reserve_pct: float = 10.0
    min_takeoff_battery_pct: float = 30.0  # the reserve floor plus a whole inspection (~3 min) and margin
    battery_hover_life_s: float = 1200.0
    battery_margin: float = 1.5
    battery_margin_s: float = 30.0
    land_speed_m_s: float = 0.5
    max_altitude_m: float = 6.0
    max_depth_m: float = 12.0
    drift_bound_m: float = 0.5
    drift_rate_bound_m_s: float = 0.08
    tracking_stale_s: float = 2.0
    detection_stale_s: float = 5.0
    tracking_loss_abort_s: float = 10.0
    shaft_lead_gain: float = 2.0
    shaft_max_lead_m: float = 0.1
    shaft_lateral_tolerance_m: float = 0.05
    shaft_lateral_stop_m: float = 0.12
    max_goal_track_m: float = 0.5
    no_opening_s: float = 3.0
    vio_correction_m: float = 0.05
    # the climb guided by the top ToF camera too (onboard.mission.ascent): its free centre above pulls the
    # bottom camera's target (below). On by default: field profile seeds 0–5 climbed 15.1–21.8 mm RMS
    # against the descent's 14.8–25.0 mm, within +2.4 mm of it, no contact. Off: the bottom camera alone
    climb_by_top_tof: bool = True
    # with it: the top camera's free centre above pulls the bottom camera's target by this weight, at
    # most this far (the descent's own blend of its plan with the shaft fit); no bottom target: the top's
    climb_top_weight: float = 0.5
    climb_top_max_correction_m: float = 0.05
    vio_correction_interval_s: float = 2.0
    state_rate_hz: float = 2.0
    health_rate_hz: float = 1.0

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("takeoff_altitude_m", 0.5, 20.0),
            ("cruise_speed_m_s", 0.05, 5.0),
            ("climb_speed_m_s", 0.05, 3.0),
            ("descent_speed_m_s", 0.05, 2.0),
            ("descent_lead_s", 0.1, 5.0),
            ("shaft_speed_m_s", 0.05, 2.0),
            ("ladder_offset_m", 0.0, 0.3),
            ("shaft_smoothing", 0.01, 1.0),
            ("arrive_tolerance_m", 0.01, 2.0),
            ("align_tolerance_m", 0.01, 1.0),
            ("align_dwell_s", 0.0, 60.0),
            ("align_height_m", 0.5, 20.0),
            ("align_sightings", 0, 1000),
            ("align_tilt_span_m", 0.05, 20.0),
            ("align_max_tilt_rad", 0.0, 0.5),
            ("settle_speed_m_s", 0.01, 2.0),
            ("bottom_dwell_s", 0.0, 600.0),
            ("fallback_depth_m", 0.0, 50.0),
            ("geofence_radius_m", 1.0, 1000.0),
            ("max_target_distance_m", 0.5, 1000.0),
            ("look_standoff_m", 0.0, 100.0),
            ("shaft_correction_gain", 0.0, 1.0),
            ("max_shaft_correction_m", 0.0, 2.0),
            ("track_update_max_m", 0.0, 5.0),
            ("path_spacing_m", 0.01, 1.0),
            ("takeoff_timeout_s", 1.0, 600.0),
            ("arm_retry_s", 0.0, 120.0),
            ("tof_stale_s", 0.1, 60.0),
            ("tof_stale_abort_s", 0.0, 600.0),
            ("gs_loss_abort_s", 0.0, 3600.0),
            ("battery_reserve_pct", 0.0, 100.0),
            ("min_takeoff_battery_pct", 0.0, 100.0),
            ("battery_hover_life_s", 10.0, 36000.0),
            ("battery_margin", 1.0, 10.0),
            ("battery_margin_s", 0.0, 3600.0),
            ("land_speed_m_s", 0.05, 5.0),
            ("max_altitude_m", 0.5, 500.0),
            ("max_depth_m", 0.5, 100.0),
            ("drift_bound_m", 0.05, 10.0),
            ("drift_rate_bound_m_s", 0.005, 5.0),
            ("tracking_stale_s", 0.1, 60.0),
            ("detection_stale_s", 0.1, 120.0),
            ("tracking_loss_abort_s", 0.0, 600.0),
            ("shaft_lead_gain", 0.0, 10.0),
            ("shaft_max_lead_m", 0.0, 0.5),
            ("shaft_lateral_tolerance_m", 0.005, 1.0),
            ("shaft_lateral_stop_m", 0.01, 2.0),
            ("climb_top_weight", 0.0, 1.0),
            ("climb_top_max_correction_m", 0.0, 0.5),
            ("max_goal_track_m", 0.05, 10.0),
            ("no_opening_s", 0.5, 60.0),
            ("vio_correction_m", 0.0, 1.0),
            ("vio_correction_interval_s", 0.1, 600.0),
            ("state_rate_hz", 0.1, 50.0),
            ("health_rate_hz", 0.1, 50.0),
        ):
            check_range(f"mission.{name}", getattr(self, name), lo, hi)
        for name in ("auto_descend", "auto_ascend"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"mission.{name}", f"must be true or false, got {getattr(self, name)!r}")
        if self.shaft_lateral_stop_m <= self.shaft_lateral_tolerance_m:
            raise SettingsError("mission.shaft_lateral_stop_m", f"must be larger than shaft_lateral_tolerance_m ({self.shaft_lateral_tolerance_m}), got {self.shaft_lateral_stop_m}")
        if self.max_altitude_m <= self.takeoff_altitude_m:
            raise SettingsError("mission.max_altitude_m", f"must be above takeoff_altitude_m ({self.takeoff_altitude_m}), got {self.max_altitude_m}")
        if self.street_z_m is not None:
            check_range("mission.street_z_m", self.street_z_m, -100.0, 100.0)
        g = self.fixed_goal_xy
        if g is not None and (
            len(g) != 2 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in g)
        ):
            raise SettingsError("mission.fixed_goal_xy", f"must be two finite numbers (x, y in map, m), got {g!r}")
