"""The descent controller: from the newest plan and shaft fit to a position setpoint for the autopilot.

Rules (issue 5, thesis §4.3):

* Lateral setpoint: the plan's nearest accepted free-area centre below the drone (``steer_on_centres``;
  else the path's waypoint ``lookahead_m`` below the drone, which starts at the drone and so follows
  it part of the way wherever a gust has pushed it), blended towards the free area's centre seen by the
  shaft localizer (``shaft_weight``, the correction clipped to ``max_shaft_correction_m``), and led by
  ``lateral_lead_gain`` × the lateral error (clipped to ``max_lead_m``) to stiffen the autopilot's soft
  position loop against gusts in the shaft.
* Vertical: full descent speed within ``lateral_tolerance_m`` of the lateral target, slower farther
  off, none beyond ``lateral_stop_m`` (align first); the allowed speed also shrinks near the floor
  and near obstacles.
* Never descend blind: no plan, a failed plan or a stale one (no new plan — a new capture stamp —
  for ``plan_timeout_s`` of ``now_s``, which may be any monotonic clock) is a hold at the height where the
  hold began, laterally on the shaft's free centre while the shaft fit is fresh (``hold_on_shaft``), else
  where the hold began; after ``climb_out_after_s`` of holding, climb back out along the flown path
  (latched until :meth:`DescentController.reset`).
* ``done`` when the plan says AT_BOTTOM: hover there.
* Heading: once the shaft localizer has confirmed a ladder (``face_ladder``), the drone turns so that a
  body axis points at it, by the smaller of the turns that do (at most 45°; the footprint is square). The
  footprint reaches 128.9 mm along a body axis and 161.3 mm across its diagonals, so facing the ladder
  squarely gains up to 32 mm on its side and on the far wall, where a tight shaft has least room. It
  descends only within ``yaw_tolerance_rad`` of that heading (the turn happens where the drone is); an
  autopilot that has not turned within ``yaw_turn_timeout_s`` keeps its heading for the rest of the descent.

Positions are in the autopilot's ``map``. A :class:`ShaftFusion` runs inside: hold points and the
flown path are stored drift-corrected (relative to the shaft's axis), so a hold or the climb out
stays where it was meant to be in the shaft even while the autopilot's estimate drifts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.descent.planner import DescentResult
from onboard.descent.shaft import ShaftFit, ShaftFusion
from sewerdrone.geometry import yaw_from_quat_wxyz
from onboard.ladder import LadderTrack
from sewerdrone import messages

__all__ = ["ControllerParams", "DescentController", "DescentSetpoint"]


@dataclass(frozen=True)
class ControllerParams:
    """Tunables of :class:`DescentController` (metres, seconds)."""

    max_descent_speed_m_s: float = 0.3
    min_descent_speed_m_s: float = 0.05
    lookahead_m: float = 0.3
    lateral_tolerance_m: float = 0.05
    lateral_stop_m: float = 0.12
    bottom_height_m: float = 0.9
    slow_zone_m: float = 1.0
    clearance_slow_m: float = 0.06
    plan_timeout_s: float = 0.5
    shaft_timeout_s: float = 0.5
    climb_out_after_s: float = 5.0
    shaft_weight: float = 0.5
    max_shaft_correction_m: float = 0.05
    ladder_inset_default_m: float = 0.1
    breadcrumb_dz_m: float = 0.1
    lateral_lead_gain: float = 2.0
    max_lead_m: float = 0.1
    face_ladder: bool = True
    steer_on_centres: bool = True
    hold_on_shaft: bool = True
    yaw_tolerance_rad: float = math.radians(10.0)
    yaw_update_rad: float = math.radians(3.0)
    yaw_turn_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("max_descent_speed_m_s", "lookahead_m", "lateral_tolerance_m", "plan_timeout_s",
                     "shaft_timeout_s", "climb_out_after_s", "slow_zone_m", "breadcrumb_dz_m", "yaw_turn_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if not (0 <= self.min_descent_speed_m_s <= self.max_descent_speed_m_s):
            raise ValueError("min_descent_speed_m_s must be in [0, max_descent_speed_m_s]")
        if self.lateral_stop_m <= self.lateral_tolerance_m:
            raise ValueError("lateral_stop_m must be larger than lateral_tolerance_m")
        if self.lateral_lead_gain < 0 or self.max_lead_m < 0:
            raise ValueError("lateral_lead_gain and max_lead_m must be ≥ 0")
        if not (0.0 <= self.shaft_weight <= 1.0):
            raise ValueError(f"shaft_weight must be in [0, 1], got {self.shaft_weight}")
        for name in ("yaw_tolerance_rad", "yaw_update_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= math.pi / 4):
                raise ValueError(f"{name} must be in (0, π/4], got {v}")


@dataclass(frozen=True)
class DescentSetpoint:
    """What the autopilot should do now.

    Attributes
    ----------
    position_m : (3,) float
        Position setpoint in ``map``.
    yaw_rad : float
    max_descent_speed_m_s : float
        Upper bound on the descent speed (0 = do not descend).
    hold : bool
        Holding (no usable plan).
    done : bool
        At the bottom: hover (AT_BOTTOM).
    climb_out : bool
        Climbing back out along the flown path (after a hold timeout).
    reason : str
    """

    position_m: np.ndarray
    yaw_rad: float
    max_descent_speed_m_s: float
    hold: bool
    done: bool
    climb_out: bool
    reason: str


@dataclass(frozen=True)
class _Plan:
    ok: bool
    reason: str
    stamp_s: float
    waypoints: np.ndarray
    at_bottom: bool
    floor_distance_m: float | None
    min_clearance_m: float | None
    centre_xy: np.ndarray | None = None  # the nearest accepted free-area centre below (map x, y)


def _normalise_plan(plan) -> _Plan | None:
    if plan is None:
        return None
    if isinstance(plan, DescentResult):
        stamp = plan.stamp_ns
    elif isinstance(plan, messages.DescentPlan):
        stamp = plan.header.stamp_ns
    else:
        raise ValueError(f"plan must be a DescentResult or messages.DescentPlan, got {type(plan).__name__}")
    accepted = [iv for iv in plan.intervals if iv.accepted]
    clear = [iv.clearance_m for iv in accepted]
    centre = None
    for iv in (iv for iv in accepted if iv.point_m is not None):  # (in depth order: the first is the nearest)
        c = np.asarray(iv.point_m, dtype=float).reshape(-1)
        if c.shape == (3,) and np.all(np.isfinite(c[:2])):
            centre = c[:2].copy()
            break
    wp = np.asarray(plan.waypoints_m, dtype=float).reshape(-1, 3)
    return _Plan(bool(plan.ok), plan.reason, stamp / 1e9, wp, bool(plan.at_bottom), plan.floor_distance_m,
                 min(clear) if clear else None, centre)


def _shaft_stamp_s(shaft) -> float:
    if isinstance(shaft, ShaftFit):
        return shaft.stamp_ns / 1e9
    return shaft.header.stamp_ns / 1e9


def _shaft_axis_xy(shaft, pos_xy: np.ndarray) -> np.ndarray:
    """The shaft's axis in ``map`` x, y as fitted with the pose at the frame's time (so the drone's
    motion since the frame does not move it); ``pos_xy + offset`` when the fit has no finite axis."""
    axis = np.asarray(shaft.axis_xy_m, dtype=float).reshape(-1)
    if axis.shape == (2,) and np.all(np.isfinite(axis)):
        return axis
    return np.asarray(pos_xy, dtype=float) + np.asarray(shaft.offset_m, dtype=float)


class DescentController:
    """Stateful: holds, the flown path and the drift filter live here. One owner calls :meth:`update`."""

    def __init__(self, params: ControllerParams | None = None) -> None:
        self.params = params or ControllerParams()
        self.reset()

    def reset(self) -> None:
        """Forget holds, the climb-out latch, the flown path and the drift estimate."""
        self._fusion = ShaftFusion()
        self._crumbs: list[np.ndarray] = []  # drift-corrected positions, top to bottom
        self._hold_since: float | None = None
        self._hold_point: np.ndarray | None = None  # drift-corrected
        self._climbing = False
        self._yaw: float | None = None
        self._plan_stamp: float | None = None
        self._plan_seen = -math.inf
        self._shaft_stamp: float | None = None
        self._shaft_seen = -math.inf
        self._ladder_stamp: float | None = None
        self._ladder = LadderTrack()  # confirmed by sightings, then kept through frames that miss it
        self._turn_since: float | None = None  # turning to face the ladder since (None: not turning)
        self._face = self.params.face_ladder  # off for the rest of the descent after a turn timed out

    @property
    def flown_path_m(self) -> np.ndarray:
        """The drift-corrected breadcrumbs of the descent (M, 3), top to bottom."""
        return np.asarray(self._crumbs).reshape(-1, 3)

    def update(self, plan, shaft, vehicle_state: messages.VehicleState, now_s: float) -> DescentSetpoint:
        """One control step.

        Parameters
        ----------
        plan : DescentResult or messages.DescentPlan or None
            The newest plan (its stamp is the depth frame's capture time).
        shaft : ShaftFit or messages.ShaftEstimate or None
            The newest shaft fit.
        vehicle_state : messages.VehicleState
            The autopilot's state (``map``).
        now_s : float
            Current time in seconds on any monotonic clock (staleness is judged by when a plan with
            a new stamp arrives, not by comparing clocks).
        """
        p = self.params
        if not isinstance(vehicle_state, messages.VehicleState):
            raise ValueError(f"vehicle_state must be a messages.VehicleState, got {type(vehicle_state).__name__}")
        pos = np.asarray(vehicle_state.position_m, dtype=float)
        if self._yaw is None:
            self._yaw = yaw_from_quat_wxyz(vehicle_state.orientation_wxyz)
        yaw = self._yaw

        shaft_fresh, drift = self._fuse(pos, shaft, now_s)
        if shaft_fresh:
            self._see_ladder(shaft)
        yaw = self._face_ladder(yaw)
        corrected = pos - drift
        if not self._crumbs or corrected[2] < self._crumbs[-1][2] - p.breadcrumb_dz_m:
            self._crumbs.append(corrected.copy())

        if self._climbing:
            return self._climb(corrected, drift, yaw)

        pl = self._note_plan(plan, now_s)
        why = ""
        if pl is None:
            why = "no descent plan yet"
        elif not pl.ok:
            why = f"plan failed: {pl.reason}"
        elif now_s - self._plan_seen > p.plan_timeout_s:
            why = f"plan is stale: no new plan for {now_s - self._plan_seen:.2f} s (limit {p.plan_timeout_s:.2f} s)"
        elif len(pl.waypoints) == 0:
            why = "plan has no waypoints"
        if why:
            return self._hold(corrected, drift, yaw, now_s, why, shaft if shaft_fresh else None)

        if pl.at_bottom:
            self._hold_since = None
            self._hold_point = corrected.copy() if self._hold_point is None else self._hold_point
            hp = self._hold_point + drift
            hp[:2] = self._lead(hp[:2], pos[:2])
            return DescentSetpoint(hp, yaw, 0.0, False, True, False, f"at bottom: {pl.reason}")
        self._hold_since = None
        self._hold_point = None

        target, target_xy, note = self._lateral(pl, shaft if shaft_fresh else None, pos)
        lat_err = float(np.linalg.norm(target_xy - pos[:2]))

        # Vertical: slower near the floor, near obstacles and off the path; none when far off it.
        v = p.max_descent_speed_m_s
        factors = []
        if pl.floor_distance_m is not None:
            f = (pl.floor_distance_m - p.bottom_height_m) / p.slow_zone_m
            factors.append(("floor", f))
        if pl.min_clearance_m is not None:
            factors.append(("clearance", pl.min_clearance_m / p.clearance_slow_m))
        for _, f in factors:
            v = min(v, max(p.min_descent_speed_m_s, p.max_descent_speed_m_s * min(1.0, f)))
        sp_xy = self._lead(target_xy, pos[:2])
        if lat_err >= p.lateral_stop_m:
            return DescentSetpoint(np.array([sp_xy[0], sp_xy[1], pos[2]]), yaw, 0.0, False, False, False,
                                   f"aligning: {lat_err * 100:.1f} cm from the path{note}")
        now_yaw = yaw_from_quat_wxyz(vehicle_state.orientation_wxyz)
        yaw_err = abs(math.remainder(yaw - now_yaw, 2 * math.pi))
        if yaw_err > p.yaw_tolerance_rad and self._face:
            self._turn_since = now_s if self._turn_since is None else self._turn_since
            if now_s - self._turn_since <= p.yaw_turn_timeout_s:
                return DescentSetpoint(np.array([sp_xy[0], sp_xy[1], pos[2]]), yaw, 0.0, False, False, False,
                                       f"turning to face the ladder: {math.degrees(yaw_err):.0f}° to go{note}")
            self._face, self._yaw, yaw = False, now_yaw, now_yaw  # the autopilot does not turn: keep its heading
            note += f", not turned to the ladder within {p.yaw_turn_timeout_s:.0f} s: heading kept"
        self._turn_since = None
        if lat_err > p.lateral_tolerance_m:
            # gusts push the drone about: descend slower the farther it is off the path
            v *= (p.lateral_stop_m - lat_err) / (p.lateral_stop_m - p.lateral_tolerance_m)
        z_sp = min(float(target[2]), pos[2])
        return DescentSetpoint(np.array([sp_xy[0], sp_xy[1], z_sp]), yaw, float(v), False, False, False,
                               f"descending at ≤ {v:.2f} m/s{note}")

    def _lateral(self, pl: "_Plan", shaft, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """The lateral target: the plan's nearest accepted centre (``steer_on_centres``; else its waypoint
        ``lookahead_m`` below the drone), blended towards the shaft's free centre (``shaft`` fresh, else
        None). Returns (the waypoint ``lookahead_m`` below the drone or the last one, target xy, note)."""
        p = self.params
        wp = pl.waypoints
        below = np.nonzero(wp[:, 2] <= pos[2] - p.lookahead_m)[0]
        target = wp[below[0]] if len(below) else wp[-1]
        target_xy = pl.centre_xy.copy() if p.steer_on_centres and pl.centre_xy is not None else target[:2].copy()
        note = ""
        if shaft is not None and p.shaft_weight > 0:
            shaft_xy = self._shaft_safe_center(shaft, pos[:2])
            corr = p.shaft_weight * (shaft_xy - target_xy)
            n = float(np.linalg.norm(corr))
            if n > p.max_shaft_correction_m:
                corr *= p.max_shaft_correction_m / n
            target_xy += corr
            note = f", shaft correction {n * 100:.1f} cm"
        return target, target_xy, note

    def lateral_target(self, plan, shaft, position_m, now_s: float) -> np.ndarray | None:
        """The descent's lateral target (x, y in ``map``) at ``position_m`` from the newest plan and shaft
        fit, as :meth:`update` steers the descent (the free centre below, blended with the shaft's): for
        whoever steers the drone in the shaft otherwise (the climb). None without a fresh, good plan."""
        p = self.params
        pos = np.asarray(position_m, dtype=float).reshape(3)
        pl = self._note_plan(plan, now_s)
        if pl is None or not pl.ok or now_s - self._plan_seen > p.plan_timeout_s or len(pl.waypoints) == 0:
            return None
        return self._lateral(pl, shaft if self._shaft_fresh(shaft, now_s) else None, pos)[1]

    def _note_plan(self, plan, now_s: float) -> "_Plan | None":
        """The plan normalised; a new capture stamp is noted as seen at ``now_s`` (staleness by arrival)."""
        pl = _normalise_plan(plan)
        if pl is not None and pl.stamp_s != self._plan_stamp:
            self._plan_stamp, self._plan_seen = pl.stamp_s, now_s
        return pl

    def _shaft_fresh(self, shaft, now_s: float) -> bool:
        """A good shaft fit whose capture stamp arrived within ``shaft_timeout_s`` of ``now_s``."""
        if shaft is None:
            return False
        st = _shaft_stamp_s(shaft)
        if st != self._shaft_stamp:
            self._shaft_stamp, self._shaft_seen = st, now_s
        return bool(shaft.ok) and now_s - self._shaft_seen <= self.params.shaft_timeout_s

    def climb_out(self, vehicle_state: messages.VehicleState, now_s: float, shaft=None) -> DescentSetpoint:
        """Climb back out along the flown path from now on (latched; e.g. after AT_BOTTOM or ABORT)."""
        pos = np.asarray(vehicle_state.position_m, dtype=float)
        if self._yaw is None:
            self._yaw = yaw_from_quat_wxyz(vehicle_state.orientation_wxyz)
        _, drift = self._fuse(pos, shaft, now_s)
        if not self._crumbs:
            self._crumbs.append(pos - drift)
        self._climbing = True
        return self._climb(pos - drift, drift, self._yaw)

    def _see_ladder(self, shaft) -> None:
        """Feed a fresh shaft fit's ladder sighting to the track, once per frame."""
        stamp = _shaft_stamp_s(shaft)
        if stamp != self._ladder_stamp:
            self._ladder_stamp = stamp
            self._ladder.update(getattr(shaft, "ladder_bearing_rad", None), getattr(shaft, "ladder_inset_m", None))

    def _face_ladder(self, yaw: float) -> float:
        """The heading to hold: ``yaw`` turned (by at most 45°) so that a body axis points at the confirmed
        ladder; changed only when the ladder's bearing estimate has moved by ``yaw_update_rad``."""
        lb = self._ladder.bearing_rad
        if not self._face or lb is None:
            return yaw
        quarter = math.pi / 2
        want = math.remainder(lb + quarter * round(math.remainder(yaw - lb, 2 * math.pi) / quarter), 2 * math.pi)
        if abs(math.remainder(want - yaw, 2 * math.pi)) > self.params.yaw_update_rad:
            self._yaw = yaw = want
        return yaw

    def _shaft_safe_center(self, shaft, pos_xy: np.ndarray) -> np.ndarray:
        """The free area's centre by the shaft fit: its axis moved away from the ladder by half the
        ladder's inset. The ladder counts once confirmed by repeated sightings and is then kept through
        frames that miss it (:class:`onboard.ladder.LadderTrack`)."""
        self._see_ladder(shaft)
        return self._ladder.free_centre(_shaft_axis_xy(shaft, pos_xy), self.params.ladder_inset_default_m)

    def _lead(self, target_xy: np.ndarray, pos_xy: np.ndarray) -> np.ndarray:
        """Lateral setpoint leading the target by ``lateral_lead_gain`` × the error (clamped): the
        autopilot's position loop is soft against gusts in the shaft; this stiffens it."""
        lead = self.params.lateral_lead_gain * (np.asarray(target_xy, dtype=float) - pos_xy)
        n = float(np.linalg.norm(lead))
        if n > self.params.max_lead_m:
            lead *= self.params.max_lead_m / n
        return np.asarray(target_xy, dtype=float) + lead

    def _fuse(self, pos: np.ndarray, shaft, now_s: float) -> tuple[bool, np.ndarray]:
        """Feed the drift filter; returns (shaft is fresh, drift (3,) with z = 0).

        Staleness by arrival: ``now_s`` may be any monotonic clock while stamps are capture times on
        the epoch clock (the node rejects frames that are already old when they arrive).
        """
        fresh = self._shaft_fresh(shaft, now_s)
        fused = self._fusion.update(now_s, pos[:2], shaft if fresh else None)
        return fresh, np.append(fused.drift_xy_m, 0.0)

    def _hold(self, corrected, drift, yaw, now_s, why, shaft=None) -> DescentSetpoint:
        """Hover at the height where the hold began; laterally on the shaft's free centre while the ToF
        still fits the shaft (``shaft``: fresh; a tight shaft fails the plan's clearance, not the fit), so
        that the hover follows the shaft and not the estimate's drift; else on the drift-corrected point."""
        p = self.params
        if self._hold_since is None:
            self._hold_since = now_s
            self._hold_point = corrected.copy()
        held = now_s - self._hold_since
        if held > p.climb_out_after_s:
            self._climbing = True
            return self._climb(corrected, drift, yaw, f"held {held:.1f} s ({why}): climbing out")
        hp = self._hold_point + drift
        pos_xy = corrected[:2] + drift[:2]
        if shaft is not None and p.hold_on_shaft:
            hp[:2] = self._shaft_safe_center(shaft, pos_xy)
        hp[:2] = self._lead(hp[:2], pos_xy)
        return DescentSetpoint(hp, yaw, 0.0, True, False, False, f"hold: {why}")

    def _climb(self, corrected, drift, yaw, why: str = "climbing out") -> DescentSetpoint:
        # the deepest breadcrumb at least lookahead_m above the drone: retrace the flown path upwards
        ahead = [c for c in self._crumbs if c[2] >= corrected[2] + self.params.lookahead_m]
        target = (ahead[-1] if ahead else self._crumbs[0]) + drift
        target[:2] = self._lead(target[:2], corrected[:2] + drift[:2])
        return DescentSetpoint(target, yaw, 0.0, True, False, True, why if ahead else "climbed out to the entry point")
