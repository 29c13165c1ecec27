"""The climb guided by the top ToF camera: the descent node plans on its frames during the climb, the
mission's climb steers on the free centre above, and falls back to the flown path with its reason when the
top frames stop or show no free area."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evaluation.metrics import ladder_safe_zone_center
from evaluation.scenes import ShaftScene
from onboard.descent.node import DescentNode
from onboard.mission import MissionSettings
from onboard.mission.ascent import CAUSE_NO_FREE_AREA, CAUSE_STALE, AscentGuide, ascent_target_xy
from sewerdrone import messages
from sewerdrone.cameras import top_tof_camera_info
from sewerdrone.geometry import T_map_base
from sewerdrone.link import InMemoryLink
from sewerdrone.messages import Header, IntervalCenter, Keys, MissionState, MissionStateName as S, key
from tests.onboard.test_mission import FakeDetection, make

DRONE = "d1"


def _plan(stamp_ns: int, points, ok: bool = True, reason: str = "") -> messages.DescentPlan:
    ivs = tuple(IntervalCenter(0.5, 1.0, (112.0, 86.0), 10.0, 0.1, True, "", tuple(float(c) for c in p), 0.5) for p in points)
    return messages.DescentPlan(Header(stamp_ns, "map"), ok, reason or ("ok" if ok else "no free area"), (), ivs if ok else (),
                                (0.0, 0.0, 0.0), 0.6)


class TopNode:
    """Stands in for the descent node's top ToF output: a new plan (centre at ``xy`` above the drone) each
    time it is asked, until ``stop()`` (frames stale) or ``block()`` (failed plans: no free area)."""

    def __init__(self, bridge, xy) -> None:
        self.bridge, self.xy = bridge, np.asarray(xy, dtype=float)
        self.stamp = 0
        self.mode = "ok"
        self.asked = 0

    def latest_ascent_plan(self):
        self.asked += 1
        if self.mode == "stopped":
            return _plan(self.stamp, [(*self.xy, self.bridge.pos[2] + 0.6)])
        self.stamp += 1
        if self.mode == "blocked":
            return _plan(self.stamp, [], ok=False, reason="no valid centre in any depth interval: [0.50–0.60 m] no free area left")
        return _plan(self.stamp, [(*self.xy, self.bridge.pos[2] + 0.6), (*self.xy, self.bridge.pos[2] + 1.2)])


def test_target_is_the_mean_of_the_accepted_centres_near_above():
    p = _plan(1, [(0.1, 0.0, -2.5), (0.3, 0.0, -2.0), (5.0, 5.0, 0.5)])
    np.testing.assert_allclose(ascent_target_xy(p, -3.0), (0.2, 0.0))
    assert ascent_target_xy(_plan(2, [], ok=False), -3.0) is None
    np.testing.assert_allclose(ascent_target_xy(_plan(3, [(1.0, 1.0, 2.0)]), -3.0), (1.0, 1.0))  # none near: nearest


@pytest.mark.parametrize("mode, cause, words", [("stopped", CAUSE_STALE, "frames stale"), ("blocked", CAUSE_NO_FREE_AREA, "no free area")])
def test_guide_falls_back_once_with_its_reason(mode, cause, words):
    class B:
        pos = np.array([0.0, 0.0, -4.0])

    node = TopNode(B, (0.05, -0.02))
    calls = []
    g = AscentGuide(MissionSettings(), lambda: node, lambda c, r: calls.append((c, r)))
    for k in range(10):
        xy = g.target(B.pos, 0.05 * k, 0.0)
        assert xy is not None
    np.testing.assert_allclose(xy, (0.05, -0.02))
    node.mode = mode
    t = 0.5
    while t < 0.5 + MissionSettings().tof_stale_s - 0.05:  # a gap shorter than tof_stale_s: still guided
        assert g.target(B.pos, t, 0.0) is not None
        t += 0.05
    out = [g.target(B.pos, t + 0.05 * k, 0.0) for k in range(20)]
    assert out[-1] is None and g.fell_back
    assert len(calls) == 1 and calls[0][0] == cause and words in calls[0][1] and "flown path" in calls[0][1]
    g.reset()
    node.mode = "ok"
    assert g.target(B.pos, 10.0, 0.0) is not None  # a new climb starts guided again


def test_near_the_rim_the_last_good_centre_is_kept():
    class B:
        pos = np.array([0.0, 0.0, -0.7])

    node = TopNode(B, (0.1, 0.0))
    calls = []
    g = AscentGuide(MissionSettings(), lambda: node, lambda c, r: calls.append((c, r)))
    assert g.target(B.pos, 0.0, 0.0) is not None
    node.mode = "blocked"  # the rim within the camera's minimum range
    assert all(g.target(B.pos, 0.05 * k, 0.0) is not None for k in range(1, 80))
    assert not calls


def test_no_top_camera_is_the_flown_path_without_a_failsafe():
    calls = []
    g = AscentGuide(MissionSettings(), lambda: None, lambda c, r: calls.append((c, r)))
    assert all(g.target(np.zeros(3), 0.1 * k, 0.0) is None for k in range(50)) and not calls


def _climb(h, node, *, stop_at_z=None):
    """Fly to the bottom (the fallback descent, straight down the goal's axis), then the climb."""
    h.run_until(S.SEARCH)
    assert h.target().accepted
    h.run_until(S.ALIGN)
    assert h.cmd("start_descent").accepted
    h.run_until(S.ASCEND)
    xs = []
    for _ in range(2000):
        if h.mission.state != S.ASCEND:
            break
        if stop_at_z is not None and h.bridge.pos[2] > stop_at_z:
            node.mode = "stopped"
        h.tick()
        if h.bridge.pos[2] < -0.3:
            xs.append(h.bridge.pos[:2].copy())
    return np.array(xs)


GUIDED = MissionSettings(align_dwell_s=0.5, bottom_dwell_s=1.0, climb_by_top_tof=True)


def test_the_top_camera_guides_the_climb_by_default():
    """By default the mission holds an ascent guide (the top camera); opted out, the bottom camera alone."""
    assert MissionSettings().climb_by_top_tof is True
    assert make(detection=FakeDetection()).mission.fly.ascent is not None
    assert make(MissionSettings(climb_by_top_tof=False), detection=FakeDetection()).mission.fly.ascent is None


def test_the_climb_steers_on_the_free_centre_above():
    h = make(GUIDED, detection=FakeDetection(goal=(3.0, 1.0, 0.0)))
    node = TopNode(h.bridge, (3.08, 1.0))  # the free centre above: 8 cm off the flown path (ladder side away)
    h.mission.descent = node
    assert h.cmd("takeoff").accepted
    xs = _climb(h, node)
    assert h.mission.state == S.RETURN
    assert node.asked > 20
    assert float(np.abs(xs[len(xs) // 2 :, 0] - 3.08).max()) < 0.02  # on the free centre, not the flown x = 3.0
    assert not any(i.cause in (CAUSE_STALE, CAUSE_NO_FREE_AREA) for i in h.mission.incidents)


def test_the_climb_falls_back_to_the_flown_path_when_top_frames_stop():
    h = make(GUIDED, detection=FakeDetection(goal=(3.0, 1.0, 0.0)))
    node = TopNode(h.bridge, (3.08, 1.0))
    h.mission.descent = node
    assert h.cmd("takeoff").accepted
    xs = _climb(h, node, stop_at_z=-2.5)
    assert h.mission.state == S.RETURN  # climbed out all the same
    inc = [i for i in h.mission.incidents if i.cause == CAUSE_STALE]
    assert len(inc) == 1 and inc[0].state == "ASCEND" and "frames stale" in inc[0].reason
    assert any(e.event == "failsafe" and "top ToF frames stale" in e.message for e in h.logs)
    assert float(np.abs(xs[-1, 0] - 3.0)) < 0.02  # back on the flown path after the fallback


def test_descent_node_plans_on_the_top_camera_only_during_the_climb():
    info = top_tof_camera_info()
    link = InMemoryLink()
    other = link.peer()
    topic = key(DRONE, Keys.TOF_TOP_DEPTH)
    node = DescentNode(link, DRONE, threaded=False).start()
    asks: dict = {}
    other.watch_liveliness(key(DRONE, Keys.TOF_TOP_WANTED) + "/**", lambda k, alive: asks.__setitem__(k, alive))
    try:
        node.process_pending()
        assert not node.top_subscribed and not link.has_subscribers(topic) and not any(asks.values())
        other.publish(key(DRONE, Keys.MISSION_STATE), MissionState(Header(1, "map"), S.ASCEND, S.AT_BOTTOM, "climb", None, 0))
        node.process_pending()
        assert node.top_subscribed and link.has_subscribers(topic)
        assert any(asks.values())  # the node asks the camera to run (a liveliness token)
        scene = ShaftScene(axis_xy_m=(0.4, 0.2), depth_m=6.0, ladder_bearing_rad=1.0)
        goal = ladder_safe_zone_center(scene)
        pos = (float(goal[0]) - 0.05, float(goal[1]) + 0.04, -3.0)
        stamp = messages.now_ns()
        st = messages.VehicleState(Header(stamp - 10_000_000), pos, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), True, "OFFBOARD",
                                   False, True, 0.0, 80.0)
        other.publish(key(DRONE, Keys.VEHICLE_STATE), st)
        other.publish(key(DRONE, Keys.VEHICLE_STATE), dataclasses.replace(st, header=Header(stamp + 10_000_000)))
        other.publish(key(DRONE, Keys.TOF_TOP_INFO), info)
        from sim.cameras import TofRenderer

        T = T_map_base(pos, (1.0, 0.0, 0.0, 0.0)) @ info.T_base_optical_matrix()
        depth = TofRenderer(scene.world, info, seed=5).render(T)
        got = []
        other.subscribe(key(DRONE, Keys.ASCENT_PLAN), lambda k, m: got.append(m))
        other.publish(topic, messages.image_from_array(depth, stamp_ns=stamp, camera="tof_top", frame_id="tof_top_optical"))
        node.process_pending()
        plan = node.latest_ascent_plan()
        assert plan.ok, plan.reason
        assert got and got[-1].header.stamp_ns == stamp and got[-1].ok  # published on ascent/plan
        xy = ascent_target_xy(plan, pos[2])
        assert float(np.hypot(*(xy - goal))) < 0.03  # the free centre above: the ladder's safe zone
        other.publish(key(DRONE, Keys.MISSION_STATE), MissionState(Header(2, "map"), S.RETURN, S.ASCEND, "out", None, 0))
        node.process_pending()
        assert not node.top_subscribed and not link.has_subscribers(topic) and not any(asks.values())
    finally:
        node.close()


def test_the_top_cameras_offset_is_measured_against_the_bottom_target_above_the_bottom():
    class B:
        pos = np.array([1.0, 2.0, -4.0])

    node = TopNode(B, (1.03, 1.99))  # the top camera's centre, 3 cm off by its mount error
    g = AscentGuide(MissionSettings(), lambda: node, lambda c, r: None)
    below = np.array([1.0, 2.0])  # the bottom camera's target (what the descent flew on)
    from onboard.mission.ascent import CAL_FRAMES, CAL_SKIP_M

    # at the climb's start the bottom camera sees mostly the floor: not compared, the bottom target steers
    near = [g.target(B.pos, 0.05 * k, 0.0, np.array([1.02, 2.03])) for k in range(20)]
    assert all(o is None for o in near) and g.offset_xy is None
    B.pos = np.array([1.0, 2.0, -4.0 + CAL_SKIP_M + 0.1])
    out = [g.target(B.pos, 1.0 + 0.05 * k, 0.0, below) for k in range(CAL_FRAMES + 5)]
    assert all(o is None for o in out[: CAL_FRAMES - 1])  # calibrating: the bottom target steers meanwhile
    np.testing.assert_allclose(g.offset_xy, (0.03, -0.01), atol=1e-9)
    np.testing.assert_allclose(out[-1], below, atol=1e-6)
    node.xy = np.array([1.08, 1.99])  # higher up the free centre moves (ladder): followed, offset kept
    for k in range(40):
        xy = g.target(B.pos, 2.0 + 0.05 * k, 0.0, None)
    np.testing.assert_allclose(xy, (1.05, 2.0), atol=1e-3)


def test_within_a_metre_of_the_street_the_bottom_target_steers_and_the_top_keeps_its_last_centre_without_one():
    from onboard.mission.ascent import CAL_FRAMES, RIM_M

    class B:
        pos = np.array([1.0, 2.0, -3.0])

    node = TopNode(B, (1.0, 2.0))
    g = AscentGuide(MissionSettings(), lambda: node, lambda c, r: None)
    below = np.array([1.0, 2.0])
    assert g.target(B.pos, 0.0, 0.0, below) is None  # the climb starts at -3 m
    B.pos = np.array([1.0, 2.0, -1.9])  # more than CAL_SKIP_M above the climb's start: calibrates
    for k in range(CAL_FRAMES + 2):
        xy = g.target(B.pos, 0.05 + 0.05 * k, 0.0, below)
    assert xy is not None  # guided below the rim zone
    B.pos = np.array([1.0, 2.0, -RIM_M + 0.2])
    assert g.target(B.pos, 1.0, 0.0, below) is None  # at the rim: the bottom camera's target steers
    node.mode = "stopped"
    got = g.target(B.pos, 1.5, 0.0, None)  # no bottom target: the top's last centre is kept
    np.testing.assert_allclose(got, (1.0, 2.0), atol=1e-6)
    assert not g.fell_back
