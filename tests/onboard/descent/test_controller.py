"""The descent controller: holds on stale/failed plans, climbs out, slows near the floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.descent import ControllerParams, DescentController, plan_descent
from evaluation.scenes import ShaftScene
from sewerdrone import messages


def _state(pos, t_s=0.0):
    return messages.VehicleState(
        header=messages.Header(stamp_ns=int(t_s * 1e9)),
        position_m=tuple(float(c) for c in pos),
        velocity_m_s=(0.0, 0.0, 0.0),
        orientation_wxyz=(1.0, 0.0, 0.0, 0.0),
        armed=True,
        mode="OFFBOARD",
        landed=False,
        connected=True,
        heartbeat_age_s=0.0,
        battery_pct=90.0,
    )


def _plan(ok=True, t_s=0.0, waypoints=((0, 0, -1.0), (0, 0, -1.1), (0, 0, -1.2), (0, 0, -1.3), (0, 0, -1.4)),
          floor=None, at_bottom=False, reason="ok"):
    return messages.DescentPlan(
        header=messages.Header(stamp_ns=int(t_s * 1e9)),
        ok=ok,
        reason=reason,
        waypoints_m=tuple(tuple(float(c) for c in w) for w in waypoints) if ok else (),
        intervals=(),
        drone_position_m=(0.0, 0.0, -1.0),
        invalid_fraction=0.1,
        floor_distance_m=floor,
        at_bottom=at_bottom,
    )


def test_descends_along_a_fresh_plan():
    c = DescentController()
    sp = c.update(_plan(t_s=10.0), None, _state((0, 0, -1.0)), 10.1)
    assert not sp.hold and not sp.done and not sp.climb_out
    assert sp.position_m[2] < -1.0 and sp.max_descent_speed_m_s > 0


def test_holds_on_stale_and_failed_plans_and_climbs_out_after_timeout():
    p = ControllerParams(plan_timeout_s=0.5, climb_out_after_s=3.0, lateral_lead_gain=0.0)
    c = DescentController(p)
    # descend a little first so there is a flown path to retrace
    for k in range(6):
        z = -1.0 - 0.12 * k
        c.update(_plan(t_s=k, waypoints=((0, 0, z), (0, 0, z - 0.4))), None, _state((0.0, 0.0, z)), k + 0.05)
    z = -1.6
    stale = c.update(_plan(t_s=5.0), None, _state((0.01, 0.0, z)), 6.0)
    assert stale.hold and stale.max_descent_speed_m_s == 0 and "stale" in stale.reason
    np.testing.assert_allclose(stale.position_m, (0.01, 0.0, z))
    failed = c.update(_plan(ok=False, t_s=6.5, reason="no valid centre"), None, _state((0.02, 0.0, z)), 6.6)
    assert failed.hold and "no valid centre" in failed.reason
    np.testing.assert_allclose(failed.position_m, (0.01, 0.0, z))  # the hold point does not creep
    none = c.update(None, None, _state((0.0, 0.0, z)), 8.0)
    assert none.hold and not none.climb_out
    out = c.update(None, None, _state((0.0, 0.0, z)), 9.5)
    assert out.climb_out and out.position_m[2] > z
    # latched: even a good plan does not resume the descent
    again = c.update(_plan(t_s=9.6), None, _state((0.0, 0.0, z + 0.2)), 9.7)
    assert again.climb_out and again.position_m[2] > z + 0.2
    # at the top of the flown path
    top = c.update(None, None, _state((0.0, 0.0, -0.9)), 12.0)
    assert top.climb_out and "entry point" in top.reason
    c.reset()
    assert not c.update(_plan(t_s=20.0), None, _state((0, 0, -1.0)), 20.05).climb_out


def test_slows_near_the_floor():
    c = DescentController()
    far = c.update(_plan(t_s=1.0, floor=3.0), None, _state((0, 0, -1.0)), 1.05)
    near = c.update(_plan(t_s=2.0, floor=1.2), None, _state((0, 0, -1.0)), 2.05)
    assert far.max_descent_speed_m_s == pytest.approx(ControllerParams().max_descent_speed_m_s)
    assert 0 < near.max_descent_speed_m_s < 0.5 * far.max_descent_speed_m_s


def test_at_bottom_is_done_and_hovers():
    c = DescentController()
    sp = c.update(_plan(t_s=1.0, floor=0.8, at_bottom=True, waypoints=((0.0, 0.0, -5.2),)), None,
                  _state((0.0, 0.0, -5.2)), 1.05)
    assert sp.done and sp.max_descent_speed_m_s == 0
    np.testing.assert_allclose(sp.position_m, (0.0, 0.0, -5.2))


def test_aligns_before_descending():
    c = DescentController(ControllerParams(lateral_lead_gain=0.0))
    wps = ((0.0, 0.0, -1.0), (0.15, 0.0, -1.1), (0.15, 0.0, -1.4), (0.15, 0.0, -1.8))
    sp = c.update(_plan(t_s=1.0, waypoints=wps), None, _state((0, 0, -1.0)), 1.05)
    assert sp.max_descent_speed_m_s == 0 and sp.position_m[2] == pytest.approx(-1.0)
    assert sp.position_m[0] == pytest.approx(0.15) and "aligning" in sp.reason
    # 8 cm off: descending, but slower than on the path
    near = c.update(_plan(t_s=2.0, waypoints=wps), None, _state((0.07, 0, -1.0)), 2.05)
    on = c.update(_plan(t_s=3.0, waypoints=wps), None, _state((0.15, 0, -1.0)), 3.05)
    assert 0 < near.max_descent_speed_m_s < on.max_descent_speed_m_s


def test_shaft_fit_corrects_the_lateral_target(info, render):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=0.0)
    depth, T = render(scene, (0.0, 0.0, -1.5))
    plan = plan_descent(depth, info, T, stamp_ns=int(1e9))
    from onboard.descent import estimate_shaft

    shaft = estimate_shaft(depth, info, T, stamp_ns=int(1e9))
    c = DescentController(ControllerParams(shaft_weight=1.0, max_shaft_correction_m=0.2, lateral_lead_gain=0.0))
    import dataclasses

    for k in range(6):  # the ladder counts once seen in a few frames (a single false sighting must not move the target)
        st = int((1 + k * 0.07) * 1e9)
        sp = c.update(dataclasses.replace(plan, stamp_ns=st), dataclasses.replace(shaft, stamp_ns=st), _state((0.0, 0.0, -1.5), 1.0), 1.05 + k * 0.07)
    # with full weight the lateral target is the shaft's free-area centre (axis moved off the ladder)
    np.testing.assert_allclose(sp.position_m[:2], shaft.safe_center_xy_m, atol=1e-9)
    assert sp.position_m[0] == pytest.approx(-0.05, abs=0.015)


def test_lateral_setpoint_leads_the_error_clamped():
    c = DescentController(ControllerParams(lateral_lead_gain=1.5, max_lead_m=0.1))
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    sp = c.update(_plan(t_s=1.0, waypoints=wps), None, _state((0.02, 0.0, -1.0)), 1.05)
    assert sp.position_m[0] == pytest.approx(-0.03)  # 0 + 1.5 × (0 − 0.02)
    sp = c.update(_plan(t_s=2.0, waypoints=wps), None, _state((0.1, 0.0, -1.0)), 2.05)
    assert sp.position_m[0] == pytest.approx(-0.1)  # clamped


def test_bad_arguments_raise():
    c = DescentController()
    with pytest.raises(ValueError, match="vehicle_state"):
        c.update(None, None, {"position_m": (0, 0, 0)}, 0.0)
    with pytest.raises(ValueError, match="plan"):
        c.update("plan", None, _state((0, 0, 0)), 0.0)
    with pytest.raises(ValueError, match="shaft_weight"):
        ControllerParams(shaft_weight=2.0)


def _shaft_msg(t_s, axis, offset, bearing=None, inset=None):
    return messages.ShaftEstimate(
        header=messages.Header(stamp_ns=int(t_s * 1e9)), ok=True, reason="ok", axis_xy_m=tuple(axis),
        offset_m=tuple(offset), radius_m=0.35, inlier_fraction=0.9, ladder_bearing_rad=bearing, ladder_inset_m=inset,
    )


def test_shaft_centre_keeps_the_ladder_a_frame_does_not_see():
    c = DescentController(ControllerParams(shaft_weight=1.0, max_shaft_correction_m=0.2, lateral_lead_gain=0.0))
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    first = c.update(_plan(t_s=0.5, waypoints=wps), _shaft_msg(0.5, (0.0, 0.0), (0.0, 0.0), bearing=0.0), _state((0, 0, -1.0)), 0.55)
    assert first.position_m[0] == pytest.approx(0.0), "one sighting does not confirm a ladder"
    for k in range(1, 5):
        t = 0.5 + 0.1 * k
        seen = c.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=0.0), _state((0, 0, -1.0)), t + 0.05)
    # confirmed; ladder on +x, 0.1 m default inset: the free centre is 5 cm towards −x
    assert seen.position_m[0] == pytest.approx(-0.05) and seen.position_m[1] == pytest.approx(0.0)
    missed = c.update(_plan(t_s=2.0, waypoints=wps), _shaft_msg(2.0, (0.0, 0.0), (0.0, 0.0), bearing=None), _state((0, 0, -1.0)), 2.05)
    assert missed.position_m[0] == pytest.approx(-0.05), "the ladder is still there when a frame misses it"
    # a new bearing moves the remembered one smoothly (circular average), not by a jump
    turned = c.update(_plan(t_s=3.0, waypoints=wps), _shaft_msg(3.0, (0.0, 0.0), (0.0, 0.0), bearing=np.pi / 2), _state((0, 0, -1.0)), 3.05)
    assert -0.05 < turned.position_m[0] < -0.04 and -0.02 < turned.position_m[1] < 0.0
    c.reset()
    fresh = c.update(_plan(t_s=4.0, waypoints=wps), _shaft_msg(4.0, (0.0, 0.0), (0.0, 0.0), bearing=None), _state((0, 0, -1.0)), 4.05)
    assert fresh.position_m[0] == pytest.approx(0.0), "reset forgets the ladder"


def test_shaft_centre_is_the_fits_frame_time_axis_not_the_offset_from_where_the_drone_is_now():
    c = DescentController(ControllerParams(shaft_weight=1.0, max_shaft_correction_m=0.2, lateral_lead_gain=0.0))
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    # the frame was taken with the drone at x = 0.03 (offset −0.03 to the axis at 0); it has moved to 0.08 since
    sp = c.update(_plan(t_s=1.0, waypoints=wps), _shaft_msg(1.0, (0.0, 0.0), (-0.03, 0.0)), _state((0.08, 0.0, -1.0)), 1.05)
    assert sp.position_m[0] == pytest.approx(0.0, abs=1e-9)
    # without a finite axis the offset from the present position is what there is
    c2 = DescentController(ControllerParams(shaft_weight=1.0, max_shaft_correction_m=0.2, lateral_lead_gain=0.0))
    sp2 = c2.update(_plan(t_s=1.0, waypoints=wps), _shaft_msg(1.0, (float("nan"), float("nan")), (-0.03, 0.0)), _state((0.08, 0.0, -1.0)), 1.05)
    assert sp2.position_m[0] == pytest.approx(0.05)


def test_a_false_ladder_in_a_few_frames_does_not_move_the_target():
    c = DescentController(ControllerParams(shaft_weight=1.0, max_shaft_correction_m=0.2, lateral_lead_gain=0.0))
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    for k in range(60):  # two stray sightings among 60 frames of a shaft without a ladder
        t = 1.0 + k / 15
        b = 1.0 if k in (10, 11) else None
        sp = c.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=b), _state((0, 0, -1.0)), t + 0.02)
        assert sp.position_m[:2] == pytest.approx((0.0, 0.0), abs=1e-12), f"frame {k}"


def test_lateral_target_is_the_descents_target_without_the_lead_and_none_when_the_plan_is_stale():
    wps = ((0.03, -0.02, -1.0), (0.04, -0.02, -1.4), (0.05, -0.02, -1.8))
    c = DescentController(ControllerParams(lateral_lead_gain=0.0))
    sp = c.update(_plan(t_s=1.0, waypoints=wps), None, _state((0.0, 0.0, -1.0)), 1.05)
    c2 = DescentController()
    xy = c2.lateral_target(_plan(t_s=1.0, waypoints=wps), None, (0.0, 0.0, -1.0), 1.05)
    np.testing.assert_allclose(xy, sp.position_m[:2], atol=1e-12)  # the same target the descent steers on
    np.testing.assert_allclose(xy, (0.04, -0.02))  # the waypoint lookahead_m below the drone
    # the drone climbing: the plan below is still the free area's centre where it is
    np.testing.assert_allclose(c2.lateral_target(_plan(t_s=1.1, waypoints=wps), None, (0.0, 0.0, -0.5), 1.15), (0.03, -0.02))
    # no new plan for longer than plan_timeout_s: no target (the caller falls back)
    assert c2.lateral_target(_plan(t_s=1.1, waypoints=wps), None, (0.0, 0.0, -1.0), 1.15 + 0.6) is None
    assert c2.lateral_target(_plan(ok=False, t_s=3.0), None, (0.0, 0.0, -1.0), 3.05) is None
    assert c2.lateral_target(None, None, (0.0, 0.0, -1.0), 3.1) is None


def _quat_yaw(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _state_yaw(pos, yaw, t_s=0.0):
    import dataclasses

    return dataclasses.replace(_state(pos, t_s), orientation_wxyz=_quat_yaw(yaw))


def _centre(point, lo=0.5, hi=0.7):
    return messages.IntervalCenter(lo, hi, (100.0, 80.0), 20.0, 0.1, True, "", tuple(float(c) for c in point))


def test_faces_a_confirmed_ladder_squarely_by_the_smaller_turn_and_descends_only_once_turned():
    c = DescentController(ControllerParams(lateral_lead_gain=0.0))
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    yaw0 = 0.2
    b = math.radians(61.5)  # a body axis at 61.5° or at 61.5° − 90° = −28.5° faces it: the nearer turn is to −28.5°
    sp = None
    for k in range(6):
        t = 1.0 + 0.1 * k
        sp = c.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=b), _state_yaw((0, 0, -1.0), yaw0), t + 0.05)
    assert sp.yaw_rad == pytest.approx(b - math.pi / 2)
    assert sp.max_descent_speed_m_s == 0 and "turning" in sp.reason
    assert sp.position_m[2] == pytest.approx(-1.0)
    # turned (within the tolerance): descends again, and the heading is kept when the bearing jitters a little
    t = 2.0
    sp = c.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=b + 0.01),
                  _state_yaw((0, 0, -1.0), b - math.pi / 2 + 0.05), t + 0.05)
    assert sp.max_descent_speed_m_s > 0 and sp.yaw_rad == pytest.approx(b - math.pi / 2)
    # off: the heading is left as it was
    c2 = DescentController(ControllerParams(face_ladder=False, lateral_lead_gain=0.0))
    for k in range(6):
        t = 1.0 + 0.1 * k
        sp2 = c2.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=b), _state_yaw((0, 0, -1.0), yaw0), t + 0.05)
    assert sp2.yaw_rad == pytest.approx(yaw0) and sp2.max_descent_speed_m_s > 0


def test_steers_on_the_nearest_accepted_centre_not_on_the_path_that_starts_at_the_drone():
    import dataclasses

    # pushed 6 cm off: the path runs from the drone to the centre below; its waypoint 0.3 m down is half-way
    wps = ((0.06, 0.0, -1.0), (0.045, 0.0, -1.1), (0.03, 0.0, -1.2), (0.015, 0.0, -1.3), (0.0, 0.0, -1.4))
    plan = dataclasses.replace(_plan(t_s=1.0, waypoints=wps), intervals=(_centre((0.0, 0.0, -1.6)), _centre((0.01, 0.0, -2.2), 0.7, 1.3)))
    on = DescentController(ControllerParams(lateral_lead_gain=0.0)).update(plan, None, _state((0.06, 0.0, -1.0)), 1.05)
    assert on.position_m[0] == pytest.approx(0.0)
    path = DescentController(ControllerParams(lateral_lead_gain=0.0, steer_on_centres=False)).update(plan, None, _state((0.06, 0.0, -1.0)), 1.05)
    assert path.position_m[0] == pytest.approx(0.015)


def test_a_failed_plan_holds_on_the_shafts_free_centre_while_the_tof_still_fits_the_shaft():
    p = ControllerParams(lateral_lead_gain=0.0)
    c = DescentController(p)
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    for k in range(6):  # confirm a ladder on +x (inset 0.15 m: the free centre 7.5 cm towards −x)
        t = 1.0 + 0.1 * k
        c.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=0.0, inset=0.15), _state((-0.07, 0, -1.0)), t + 0.05)
    # the plan fails (a tight shaft: no free area after dilating); a gust has pushed the drone 4 cm towards the wall
    t = 2.0
    sp = c.update(_plan(ok=False, t_s=t, reason="no free area"), _shaft_msg(t, (0.0, 0.0), (0.04, 0.0), bearing=0.0, inset=0.15),
                  _state((-0.04, 0.0, -1.05)), t + 0.05)
    assert sp.hold and sp.max_descent_speed_m_s == 0
    assert sp.position_m[0] == pytest.approx(-0.075, abs=1e-6) and sp.position_m[2] == pytest.approx(-1.05)
    # without the shaft (or with hold_on_shaft off) the hold stays where it began
    c2 = DescentController(ControllerParams(lateral_lead_gain=0.0, hold_on_shaft=False))
    sp2 = c2.update(_plan(ok=False, t_s=t, reason="no free area"), _shaft_msg(t, (0.0, 0.0), (0.04, 0.0), bearing=0.0, inset=0.15),
                    _state((-0.04, 0.0, -1.05)), t + 0.05)
    assert sp2.hold and sp2.position_m[0] == pytest.approx(-0.04)


def test_an_autopilot_that_does_not_turn_keeps_its_heading_after_the_timeout():
    c = DescentController(ControllerParams(lateral_lead_gain=0.0, yaw_turn_timeout_s=2.0))
    wps = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.4), (0.0, 0.0, -1.8))
    b = 0.6
    for k in range(40):  # 4 s of frames; the vehicle stays at yaw 0
        t = 1.0 + 0.1 * k
        sp = c.update(_plan(t_s=t, waypoints=wps), _shaft_msg(t, (0.0, 0.0), (0.0, 0.0), bearing=b), _state_yaw((0, 0, -1.0), 0.0), t + 0.05)
        if k == 10:
            assert sp.max_descent_speed_m_s == 0 and sp.yaw_rad == pytest.approx(b)
    assert sp.max_descent_speed_m_s > 0 and sp.yaw_rad == pytest.approx(0.0)
