"""The descent node over the in-memory link: frames in, plans, shaft estimates and health out."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.descent.node import DescentNode, DescentNodeParams
from evaluation.scenes import ShaftScene
from sewerdrone import messages
from sewerdrone.link import InMemoryLink, wait_for
from sewerdrone.messages import Keys, key

DRONE = "d1"


def _state(pos, stamp_ns):
    return messages.VehicleState(
        header=messages.Header(stamp_ns=stamp_ns),
        position_m=tuple(float(c) for c in pos),
        velocity_m_s=(0.0, 0.0, 0.0),
        orientation_wxyz=(1.0, 0.0, 0.0, 0.0),
        armed=True, mode="OFFBOARD", landed=False, connected=True, heartbeat_age_s=0.0, battery_pct=80.0,
    )


@pytest.fixture()
def bus():
    node_link = InMemoryLink()
    other = node_link.peer()
    got: dict[str, list] = {"plan": [], "shaft": [], "health": []}
    other.subscribe(key(DRONE, Keys.DESCENT_PLAN), lambda k, m: got["plan"].append(m))
    other.subscribe(key(DRONE, Keys.SHAFT_ESTIMATE), lambda k, m: got["shaft"].append(m))
    other.subscribe(key(DRONE, Keys.HEALTH + "/descent"), lambda k, m: got["health"].append(m))
    node = DescentNode(node_link, DRONE, params=DescentNodeParams(health_period_s=0.05)).start()
    yield node, other, got
    node.close()
    other.close()


def test_plans_and_shaft_estimates_for_each_frame(bus, info, render):
    node, other, got = bus
    scene = ShaftScene(axis_xy_m=(0.3, 0.1), depth_m=6.0, ladder_bearing_rad=0.0)
    pos = (0.33, 0.08, -1.5)
    other.publish(key(DRONE, Keys.TOF_INFO), info)
    for k in range(3):
        stamp = messages.now_ns()
        other.publish(key(DRONE, Keys.VEHICLE_STATE), _state(pos, stamp - 10_000_000))
        other.publish(key(DRONE, Keys.VEHICLE_STATE), _state(pos, stamp + 10_000_000))
        depth, _ = render(scene, pos, seed=k)
        other.publish(key(DRONE, Keys.TOF_DEPTH), messages.image_from_array(depth, stamp_ns=stamp, camera="tof"))
        assert wait_for(lambda: len(got["plan"]) >= k + 1, 10.0)
    assert wait_for(lambda: len(got["shaft"]) >= 1, 10.0)
    plan = node.latest_plan()
    assert plan.ok, plan.reason
    assert plan.header.frame_id == "map" and len(plan.waypoints_m) > 1
    shaft = node.latest_shaft()
    assert shaft.ok, shaft.reason
    # 16UC1 rounds to millimetres: still within 2 cm
    assert np.linalg.norm(np.array(shaft.offset_m) - (np.array([0.3, 0.1]) - pos[:2])) < 0.02
    result, fit = node.latest_result()
    assert result is not None and result.free_masks is not None and fit is not None
    assert wait_for(lambda: any(h.ok for h in got["health"]), 10.0)
    assert got["health"][-1].node == "descent"


def test_missing_pose_or_info_gives_failed_plans_with_reasons(bus, info, render):
    node, other, got = bus
    depth, _ = render(ShaftScene(), (0.0, 0.0, -1.0))
    img = messages.image_from_array(depth, stamp_ns=messages.now_ns(), camera="tof")
    other.publish(key(DRONE, Keys.TOF_DEPTH), img)
    assert wait_for(lambda: len(got["plan"]) >= 1, 10.0)
    assert not got["plan"][-1].ok and "camera info" in got["plan"][-1].reason
    other.publish(key(DRONE, Keys.TOF_INFO), info)
    other.publish(key(DRONE, Keys.TOF_DEPTH), img)
    assert wait_for(lambda: len(got["plan"]) >= 2, 10.0)
    assert not got["plan"][-1].ok and "vehicle pose" in got["plan"][-1].reason
    assert not got["shaft"][-1].ok
    # a frame of the wrong size: a reason, and the node goes on
    small = messages.image_from_array(np.ones((10, 10), np.float32), stamp_ns=messages.now_ns(), camera="tof")
    other.publish(key(DRONE, Keys.TOF_DEPTH), small)
    assert wait_for(lambda: len(got["plan"]) >= 3, 10.0)
    assert "bad frame" in got["plan"][-1].reason
    assert wait_for(lambda: got["health"] and not got["health"][-1].ok, 10.0)


def test_old_frames_are_stale(bus, info, render):
    node, other, got = bus
    pos = (0.0, 0.0, -1.0)
    stamp = messages.now_ns() - 2_000_000_000
    other.publish(key(DRONE, Keys.TOF_INFO), info)
    other.publish(key(DRONE, Keys.VEHICLE_STATE), _state(pos, stamp))
    depth, _ = render(ShaftScene(), pos)
    other.publish(key(DRONE, Keys.TOF_DEPTH), messages.image_from_array(depth, stamp_ns=stamp, camera="tof"))
    assert wait_for(lambda: len(got["plan"]) >= 1, 10.0)
    assert not got["plan"][-1].ok and "stale" in got["plan"][-1].reason


def _mission(state: str) -> messages.MissionState:
    return messages.MissionState(messages.Header(messages.now_ns()), messages.MissionStateName(state),
                                 messages.MissionStateName.APPROACH, "test")


@pytest.mark.parametrize("state, opening", [("ALIGN", True), ("DESCEND", True), ("DESCEND", False)])
def test_over_the_opening_the_axis_comes_from_its_edge(bus, info, render, state, opening):
    """From 2 m above the street the slabs find no wall: the node's sighting comes from the opening's
    edge (first in ALIGN, as the fallback elsewhere), unless that estimator is switched off."""
    node, other, got = bus
    if not opening:
        node.params = DescentNodeParams(opening=None)
    other.publish(key(DRONE, Keys.MISSION_STATE), _mission(state))
    assert wait_for(lambda: node._mission_state == state, 5.0)
    scene = ShaftScene(axis_xy_m=(0.3, 0.1), radius_nodes=((0.0, 0.3),), depth_m=6.0, ladder_bearing_rad=0.0)
    pos = (0.36, 0.05, 2.0)
    other.publish(key(DRONE, Keys.TOF_INFO), info)
    stamp = messages.now_ns()
    other.publish(key(DRONE, Keys.VEHICLE_STATE), _state(pos, stamp - 10_000_000))
    other.publish(key(DRONE, Keys.VEHICLE_STATE), _state(pos, stamp + 10_000_000))
    depth, _ = render(scene, pos, seed=3)
    other.publish(key(DRONE, Keys.TOF_DEPTH), messages.image_from_array(depth, stamp_ns=stamp, camera="tof"))
    assert wait_for(lambda: len(got["shaft"]) >= 1, 10.0)
    shaft = node.latest_shaft()
    if not opening:
        assert not shaft.ok and "slab" in shaft.reason
        return
    assert shaft.ok, shaft.reason
    assert shaft.reason.startswith("opening:")
    np.testing.assert_allclose(shaft.axis_xy_m, (0.3, 0.1), atol=0.01)
